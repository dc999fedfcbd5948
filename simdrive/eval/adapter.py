"""From rollouts of simdrive's world to EPDMS frames (`simdrive.metrics.adapter` converts the types)."""

from __future__ import annotations

import numpy as np

from simdrive import metrics
from simdrive.metrics.adapter import (
    cached_map_from_world,
    ego_from_states,
    history_before,
    objects_from_frames,
    red_from_signal_states,
)
from simdrive.types import EgoStates, MapGeometry, Rollout, Route


def frame_inputs(rollout: Rollout, history: EgoStates, world_map: MapGeometry, route: Route,
                 planned_final_pose: np.ndarray | None = None, comfort_feed: str = "navsim") -> metrics.FrameInputs:
    """One EPDMS frame: the rollout's states (fed to comfort as `comfort_feed` says), the objects at the same
    steps, NAVSIM's 2 Hz past taken from `history` (the snapshot's ego history, whose last state is the
    rollout's first) and NAVSIM's PDM centerline from the lane the frame starts in. The rollout's signal states
    give TLC its red connectors (`red`, None without traffic lights)."""
    red = None
    if world_map.stop_lines and rollout.signal_states:
        red = red_from_signal_states(world_map, rollout.signal_states)
    return metrics.FrameInputs(
        ego=ego_from_states(rollout.ego, feed=comfort_feed),
        objects=objects_from_frames(rollout.objects),
        map=cached_map_from_world(world_map, route, rollout.ego.pose[0]),
        red=red,
        history=history_before(history),
        planned_final_pose=planned_final_pose,
    )
