"""NAVSIM's constant-velocity baseline: keep the current speed, straight ahead."""

from __future__ import annotations

import numpy as np
from simdrive.agents.base import Agent, Observation

from simdrive.types import PLAN_DT, PLAN_POSES, Trajectory

SPEED_COLUMN = 3  # ego_history column of the longitudinal speed


class ConstantVelocityAgent(Agent):
    name = "constant_velocity"
    inputs = frozenset({"ego_history"})

    def plan(self, observation: Observation) -> Trajectory:
        speed = float(observation["ego_history"][-1, SPEED_COLUMN])
        times = PLAN_DT * np.arange(1, PLAN_POSES + 1)
        return Trajectory(np.stack([speed * times, np.zeros(PLAN_POSES), np.zeros(PLAN_POSES)], axis=1))
