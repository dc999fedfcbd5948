"""Adapter from simdrive's world model (``simdrive.types``) to the metric inputs.

Duck-typed: it reads the attributes of ``simdrive.types`` objects and imports nothing but numpy,
shapely and this package, so ``simdrive.metrics`` stays independent of the simulator.

- ``ego_from_states(states)``: an ``EgoStates``-like record (``pose`` (T, 3) rear axle x, y, heading;
  ``velocity``, ``acceleration`` (T, 2) longitudinal / lateral; ``yaw_rate`` (T,)) -> :class:`EgoStates`.
  The yaw acceleration (used only by nuPlan's centre shift of the comfort accelerations) is taken from
  a ``yaw_acceleration`` attribute when present, else the central difference of the yaw rate.
- ``objects_from_frames(frames)``: one ``ObjectStates`` per step (ids, types, center, heading, length,
  width, velocity) -> :class:`Objects` with a validity mask over the union of ids.
- ``map_from_world(map_geometry, route)``: lanes (all of them, connectors included), intersections, the
  drivable area, the route centerline, and the signalled connectors (lanes named by stop lines).
- ``red_from_signal_states(map_geometry, signal_states_per_step)``: (T, K) red mask of those connectors.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .inputs import DT, EgoStates, MapGeometry, Objects

_TYPE_NAMES = {0: "vehicle", 1: "static"}
HISTORY_STATES = 14  # NAVSIM prepends t = -1.4 .. -0.1 s to the simulated states for history comfort
_MAPS: dict = {}


def ego_from_states(states, dt: float = DT, **dimensions) -> EgoStates:
    pose = np.asarray(states.pose, dtype=np.float64)
    velocity = np.asarray(states.velocity, dtype=np.float64)
    acceleration = np.asarray(states.acceleration, dtype=np.float64)
    yaw_rate = np.asarray(states.yaw_rate, dtype=np.float64)
    yaw_acc = getattr(states, "yaw_acceleration", None)
    if yaw_acc is None:
        yaw_acc = np.gradient(yaw_rate, dt) if len(yaw_rate) > 1 else np.zeros_like(yaw_rate)
    return EgoStates(
        x=pose[:, 0],
        y=pose[:, 1],
        heading=pose[:, 2],
        v_lon=velocity[:, 0],
        v_lat=velocity[:, 1],
        a_lon=acceleration[:, 0],
        a_lat=acceleration[:, 1],
        yaw_rate=yaw_rate,
        yaw_acc=yaw_acc,
        **dimensions,
    )


def _type_name(value) -> str:
    if isinstance(value, str):
        return value.lower()
    return _TYPE_NAMES.get(int(value), f"unknown:{value}")


def objects_from_frames(frames: Sequence) -> Objects:
    """Stack per-step object records into (T, N) arrays over the union of ids (first-seen order)."""
    n_steps = len(frames)
    order: dict = {}
    types: dict = {}
    for frame in frames:
        for ident, kind in zip(np.asarray(frame.ids).tolist(), np.asarray(frame.types).tolist(), strict=True):
            if ident not in order:
                order[ident] = len(order)
                types[ident] = _type_name(kind)
    n = len(order)
    if n == 0:
        return Objects.empty(n_steps)
    arrays = {k: np.zeros((n_steps, n)) for k in ("x", "y", "heading", "vx", "vy")}
    arrays["length"] = np.ones((n_steps, n))
    arrays["width"] = np.ones((n_steps, n))
    valid = np.zeros((n_steps, n), dtype=bool)
    for t, frame in enumerate(frames):
        if len(frame.ids) == 0:
            continue
        cols = np.array([order[i] for i in np.asarray(frame.ids).tolist()])
        center = np.asarray(frame.center, dtype=np.float64)
        velocity = np.asarray(frame.velocity, dtype=np.float64)
        arrays["x"][t, cols], arrays["y"][t, cols] = center[:, 0], center[:, 1]
        arrays["heading"][t, cols] = frame.heading
        arrays["length"][t, cols] = frame.length
        arrays["width"][t, cols] = frame.width
        arrays["vx"][t, cols], arrays["vy"][t, cols] = velocity[:, 0], velocity[:, 1]
        valid[t, cols] = True
    ids = [str(i) for i in order]
    return Objects(**arrays, valid=valid, ids=ids, types=[types[i] for i in order])


def connector_lanes(map_geometry) -> list:
    """Lanes named as connectors by the map's stop lines, in stop-line order, without repeats."""
    by_id = {lane.id: lane for lane in map_geometry.lanes}
    out, seen = [], set()
    for stop_line in getattr(map_geometry, "stop_lines", ()):
        for lane_id in stop_line.connector_ids:
            if lane_id in by_id and lane_id not in seen:
                seen.add(lane_id)
                out.append((by_id[lane_id], stop_line.signal_id))
    return out


def map_from_world(map_geometry, route) -> MapGeometry:
    """Metric map from simdrive MapGeometry and Route (on-route: a lane flagged on_route or on the route)."""
    route_ids = set(getattr(route, "lane_ids", ()))
    lanes = list(map_geometry.lanes)
    on_route = [bool(lane.on_route) or lane.id in route_ids for lane in lanes]
    connectors = connector_lanes(map_geometry)
    drivable = map_geometry.drivable_area
    return MapGeometry(
        lanes=[lane.polygon for lane in lanes],
        centerlines=[lane.centerline for lane in lanes],
        lane_on_route=on_route,
        route_centerline=route.centerline,
        intersections=list(map_geometry.intersections),
        drivable_area=None if drivable is None else [drivable],
        connectors=[lane.polygon for lane, _ in connectors],
        connector_on_route=[bool(lane.on_route) or lane.id in route_ids for lane, _ in connectors],
    )


def cached_map_from_world(map_geometry, route) -> MapGeometry:
    """`map_from_world`, built once per process for each map object and route: maps are immutable and
    shared, and a route is fixed by its lanes (copies of a world carry equal routes)."""
    key = (id(map_geometry), tuple(route.lane_ids))
    cached = _MAPS.get(key)
    if cached is None or cached[0] is not map_geometry:  # the map is held, so its id is never reused
        cached = (map_geometry, map_from_world(map_geometry, route))
        _MAPS[key] = cached
    return cached[1]


def history_before(states):
    """The last `HISTORY_STATES` states before the current (last) one of an ego history, or None."""
    count = len(states)
    past = states[max(0, count - 1 - HISTORY_STATES):count - 1]
    return ego_from_states(past, name="history") if len(past) else None


def red_from_signal_states(map_geometry, signal_states_per_step: Sequence) -> np.ndarray:
    """(T, K) True where connector k's signal is 'red' at step t; ``signal_states_per_step`` holds one
    sequence of (signal id, state) pairs per step (the MapGeometry.signal_states of each step)."""
    connectors = connector_lanes(map_geometry)
    red = np.zeros((len(signal_states_per_step), len(connectors)), dtype=bool)
    for t, states in enumerate(signal_states_per_step):
        state = dict(states)
        for k, (_, signal_id) in enumerate(connectors):
            red[t, k] = state.get(signal_id) == "red"
    return red
