"""From rollouts of simdrive's world to EPDMS frames (`simdrive.metrics.adapter` converts the types)."""

from __future__ import annotations

import numpy as np

from simdrive import metrics
from simdrive.metrics.adapter import ego_from_states, map_from_world, objects_from_frames
from simdrive.types import EgoStates, MapGeometry, Rollout, Route

HISTORY_COMFORT_STATES = 14  # NAVSIM prepends t = -1.4 .. -0.1 s for history comfort

_MAPS: dict[tuple[int, tuple[str, ...]], tuple[MapGeometry, metrics.MapGeometry]] = {}


def metric_map(world_map: MapGeometry, route: Route) -> metrics.MapGeometry:
    """The metric map of a map and a route, built once per process: maps are immutable and shared, and a
    route is fixed by its lanes (copies of a world carry equal routes)."""
    key = (id(world_map), route.lane_ids)
    cached = _MAPS.get(key)
    if cached is None or cached[0] is not world_map:  # the map is held, so its id is never reused
        cached = (world_map, map_from_world(world_map, route))
        _MAPS[key] = cached
    return cached[1]


def frame_inputs(rollout: Rollout, history: EgoStates, world_map: MapGeometry, route: Route,
                 planned_final_pose: np.ndarray | None = None) -> metrics.FrameInputs:
    """One EPDMS frame: the rollout's states, the objects at the same steps, and the 1.4 s of history before
    them (`history` is the snapshot's ego history, whose last state is the rollout's first)."""
    past = history[max(0, len(history) - 1 - HISTORY_COMFORT_STATES):len(history) - 1]
    return metrics.FrameInputs(
        ego=ego_from_states(rollout.ego),
        objects=objects_from_frames(rollout.objects),
        map=metric_map(world_map, route),
        history=ego_from_states(past, name="history") if len(past) else None,
        planned_final_pose=planned_final_pose,
    )
