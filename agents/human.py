"""The human reference driver as an agent: it replays the logged human plan from the current step.

Privileged: it reads `snapshot.human_future`, the IDM + MOBIL driver's recorded next 4 s (NAVSIM's
human agent returns the log the same way).
"""

from __future__ import annotations

from simdrive.agents.base import Agent, Observation

from simdrive.types import Trajectory


class HumanAgent(Agent):
    name = "human"
    inputs = frozenset()
    privileged = True

    def plan(self, observation: Observation) -> Trajectory:
        future = observation["snapshot"].human_future
        if future is None:
            raise ValueError("the human agent needs the scene's human log (snapshot.human_future is None)")
        return future
