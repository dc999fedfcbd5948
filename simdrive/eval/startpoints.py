"""Stage-two start points (NAVSIM's pseudo-simulation), chosen around the human's state.

Around the human's pose at t = 4 s (3.5 s for the `prev` partner): lateral offsets every 0.5 m up to
+-2 m and longitudinal offsets every 5 m within +-30 m, measured along the route (the human's road).
A start takes the human's speed and acceleration and the heading of the lane under it; it is kept if
that heading is within 20 deg of the human's and the placed ego breaks none of NC, DAC, DDC, TLC: no
overlap with any object, inside the drivable area, in an on-route lane or an intersection, in no red
connector. As in NAVSIM, stage two pairs each start `now_i` (at 4 s) with `prev_i` (at 3.5 s), the same
offset around the human at the earlier time, so that the pair's two-frame comfort can be scored: only
offsets valid at both times are kept, at most `max` pairs, chosen with the scene's own generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from simdrive import frames
from simdrive.eval.settings import EvalSettings
from simdrive.types import EgoStates, MapGeometry, ObjectStates, Route


@dataclass(frozen=True)
class StartPoint:
    pose: tuple[float, float, float]  # rear axle x, y, heading (world)
    speed: float
    acceleration: float
    offset: tuple[float, float]  # (longitudinal, lateral) from the human [m]


def _lane_heading(world_map: MapGeometry, point: np.ndarray, reference_heading: float) -> float | None:
    """Heading of the lane under `point` closest to `reference_heading` (None off every lane)."""
    best = None
    geometry = shapely.points(point)
    for lane in world_map.lanes:
        if not lane.polygon.contains(geometry):
            continue
        index = int(np.argmin(np.sum((lane.centerline - point) ** 2, axis=1)))
        heading = float(lane.direction[index])
        if best is None or abs(frames.wrap_angle(heading - reference_heading)) < abs(
                frames.wrap_angle(best - reference_heading)):
            best = heading
    return best


def _on_route(world_map: MapGeometry, point: np.ndarray) -> bool:
    geometry = shapely.points(point)
    return any(lane.on_route and lane.polygon.contains(geometry) for lane in world_map.lanes) or any(
        area.contains(geometry) for area in world_map.intersections)


def red_connectors(world_map: MapGeometry) -> list[shapely.Polygon]:
    """Polygons of the connector lanes whose signal is red in `world_map.signal_states` (TLC's red lanes)."""
    states = dict(world_map.signal_states)
    red_ids = {lane_id for stop in world_map.stop_lines if states.get(stop.signal_id) == "red"
               for lane_id in stop.connector_ids}
    return [lane.polygon for lane in world_map.lanes if lane.id in red_ids]


def start_points(human: EgoStates, objects: ObjectStates, world_map: MapGeometry, route: Route,
                 settings: EvalSettings) -> list[StartPoint]:
    """Every valid start point around the human's last state in `human`, in offset order."""
    pose = human.pose[-1]
    speed, acceleration = float(human.speed[-1]), float(human.acceleration[-1, 0])
    arc, line = route.arc_length, route.centerline
    s_human = float(route.project(pose[:2]))
    base = np.array([np.interp(s_human, arc, line[:, k]) for k in (0, 1)])
    ahead = np.array([np.interp(s_human + 1.0, arc, line[:, k]) for k in (0, 1)]) - base
    lateral_human = float(frames.to_local(pose[:2], [*base, np.arctan2(ahead[1], ahead[0])])[1])
    object_boxes = shapely.polygons(objects.corners()) if len(objects) else np.array([])
    red = red_connectors(world_map)
    tolerance = np.deg2rad(settings.heading_tolerance_deg)
    steps = np.arange(-settings.longitudinal_reach, settings.longitudinal_reach + 1e-9, settings.longitudinal_step)
    candidates = []
    for ds in steps:
        s = s_human + ds
        if not 0.0 <= s <= arc[-1]:
            continue
        here = np.array([np.interp(s, arc, line[:, k]) for k in (0, 1)])
        tangent = np.array([np.interp(min(s + 1.0, arc[-1]), arc, line[:, k]) for k in (0, 1)]) - here
        if np.allclose(tangent, 0.0):
            continue
        road_heading = float(np.arctan2(tangent[1], tangent[0]))
        for dr in settings.lateral_offsets:
            point = frames.to_world(np.array([0.0, lateral_human + dr]), [*here, road_heading])
            heading = _lane_heading(world_map, point, float(pose[2]))
            if heading is None or abs(frames.wrap_angle(heading - pose[2])) > tolerance:
                continue
            corners = frames.box_corners(frames.center_from_rear_axle(point, heading), heading, frames.EGO_LENGTH,
                                         frames.EGO_WIDTH)
            if not shapely.contains_xy(world_map.drivable_area, corners).all():
                continue
            center = frames.center_from_rear_axle(point, heading)
            if not _on_route(world_map, center):
                continue
            box = shapely.Polygon(corners)
            if len(object_boxes) and shapely.intersects(box, object_boxes).any():
                continue
            if red and shapely.intersects(box, np.array(red, dtype=object)).any():
                continue
            candidates.append(StartPoint((float(point[0]), float(point[1]), heading), speed, acceleration,
                                         (float(ds), float(dr))))
    return candidates


def paired_start_points(now: list[StartPoint], prev: list[StartPoint], limit: int,
                        rng: np.random.Generator) -> tuple[list[StartPoint], list[StartPoint]]:
    """The (now_i, prev_i) pairs of equal offset, at most `limit` of them chosen with `rng`, in offset order."""
    earlier = {start.offset: start for start in prev}
    pairs = [(start, earlier[start.offset]) for start in now if start.offset in earlier]
    if len(pairs) > limit:
        pairs = [pairs[i] for i in np.sort(rng.choice(len(pairs), size=limit, replace=False))]
    return [a for a, _ in pairs], [b for _, b in pairs]
