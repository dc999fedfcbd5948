"""The fast traffic engine: highway-env's IDM + MOBIL with the same trajectories, bit for bit, without n^2 scans.

Stock highway-env (1.12.1) spends most of a frame in linear scans: every `Road.neighbour_vehicles` call
projects every vehicle onto a lane, `Road.step` tests all pairs for collisions, every vehicle's
`on_state_update` measures its distance to every lane, and `RegulatedRoad.enforce_road_rules` predicts
both trajectories again for every pair. This engine keeps highway-env's objects and decision code and
changes where the numbers come from:

- Per frame (`FastRoad.act`), a `_FrameIndex` projects all vehicles and objects onto a lane once, the first
  time the lane is asked about, with vectorised numpy that performs the same floating-point operations as the
  lane's own `local_coordinates` (`np.vecdot` calls the same BLAS dot as `np.dot` on a 2-vector); the
  vehicles `on_lane(margin=1)` are kept sorted by (longitudinal, list order) and front/rear are found by
  bisection, ties broken as stock's scan breaks them (front: last in list order; rear: first). The same
  coordinates serve `lane_distance_to`, steering, `after_end` and `is_reachable_from`.
- `FastRoad.step` moves the `FastIDMVehicle`s in one vectorised bicycle-model step (elementwise the same
  operations as `Vehicle.step`), defers their closest-lane search to one vectorised pass over all lanes
  (same per-lane distance, same first-minimum `argmin`; straight and circular lanes stacked; the ego joins
  it), then runs a broad phase (all pairs of a road's items up to `ALL_PAIRS_ITEMS`, sweep and prune beyond)
  and a conservative separating-axis rejection (pairs apart by more than 1e-6 m beyond their relative motion,
  for which stock's test provably does nothing) before calling highway-env's own `handle_collisions` on the
  remaining pairs, in stock's pair order.
- `FastRegulatedRoad.enforce_road_rules` predicts each vehicle's constant-speed trajectory once (no deep
  copies), prunes pairs whose predicted paths never come within a vehicle length, and runs stock's exact
  per-time test and priority rule on the rest, in stock's pair order.
- `FastIDMVehicle` replaces scalar `np.clip` with comparisons and `np.sqrt` of a float with `math.sqrt`
  (both correctly rounded: the same value), `np.power(x, 2)` with `x * x` (numpy's own fast path gives the
  same bits), reads lane coordinates, directions and velocities from the frame index, memoises `np.power`
  and the projected speed differences for the frame, and finds lane changers into its target lane from a
  per-target index; otherwise it is `IDMVehicle` line for line.
- `FastRoad.act` lets the `FastIDMVehicle`s decide their lanes (`follow_road`, `change_lane_policy`, MOBIL)
  one by one in list order, other vehicles (the ego) acting in their places, and then computes everyone's
  steering and IDM acceleration in one vectorised pass (`batch_controls`): nothing a vehicle reads while it
  decides depends on another vehicle's action. Scalar `np.dot`, `np.arcsin`, `np.tan`, `np.arctan` and
  `np.power` are not replaced by plain-float or `math` versions: on this numpy (AVX-512 SVML loops, BLAS
  dot with FMA) those differ in the last bit; numpy's loops on contiguous arrays give the same bits as on
  0-d arrays (tested).

The array passes (`batch_controls`, `_step_kinematics`, `update_lanes`, `handle_collisions`, `prime_motion`,
`prime_views`) take the vehicles of many roads at once, which `simdrive.world.batch` uses to step many worlds as one;
a road alone is a batch of one.

Vectorised numpy gives each element the value the scalar call gives (same ufunc loops, same BLAS dot);
tests/test_fast_traffic.py checks this for every lane of every family, and end to end.

No floating-point operation changes order, so states are bit-identical to stock (tests/test_fast_traffic.py
checks every shipped family x 20 seeds x 200 steps). The ego may be any `Vehicle` subclass (simdrive's
`EgoVehicle` is a plain `IDMVehicle` subclass): the road serves its neighbour queries like anyone's.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from operator import attrgetter

import numpy as np
from highway_env import utils
from highway_env.road.lane import AbstractLane, CircularLane, SineLane, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, RoadObject

BROAD_PHASE_SLACK = 1e-6  # [m] added to every broad-phase bound: pruning is conservative, never exact
ALL_PAIRS_ITEMS = 64  # roads with more vehicles and objects than this find close pairs by sweep and prune
_DIRECTION = RoadObject.direction  # the stock properties, which `_FrameIndex.motion_arrays` computes in bulk
_VELOCITIES = (RoadObject.velocity, Vehicle.velocity)


def _clip(x, low, high):
    """`np.clip` of a scalar, as a comparison: the same value (NaN passes through, as in numpy)."""
    if x < low:
        return low
    if x > high:
        return high
    return x


def _not_zero_scalar(x, eps: float = 1e-2):
    """`utils.not_zero`, the same comparisons."""
    if abs(x) > eps:
        return x
    elif x >= 0:
        return eps
    else:
        return -eps


def lane_coordinates(lane: AbstractLane, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(longitudinal, lateral) of many points on one lane, bit-identical to `lane.local_coordinates` per point.

    The same operations in the same order: `np.vecdot` over rows calls the dot that `np.dot` calls on two
    2-vectors, `np.linalg.norm` of a 2-vector is `sqrt(x.dot(x))`, and the ufuncs are the ones the scalar
    code calls. Unknown lane classes fall back to the lane's own method, point by point.
    """
    kind = type(lane)
    if kind is StraightLane or kind is SineLane:
        delta = points - lane.start
        s = np.vecdot(delta, lane.direction)
        r = np.vecdot(delta, lane.direction_lateral)
        if kind is SineLane:
            r = r - lane.amplitude * np.sin(lane.pulsation * s + lane.phase)
        return s, r
    if kind is CircularLane:
        delta = points - lane.center
        phi = np.arctan2(delta[:, 1], delta[:, 0])
        phi = lane.start_phase + (((phi - lane.start_phase) + np.pi) % (2 * np.pi) - np.pi)
        radius = np.sqrt(np.vecdot(delta, delta))
        s = lane.direction * (phi - lane.start_phase) * lane.radius
        r = lane.direction * (lane.radius - radius)
        return s, r
    pairs = [lane.local_coordinates(p) for p in points]
    return (np.array([p[0] for p in pairs], dtype=float).reshape(-1),
            np.array([p[1] for p in pairs], dtype=float).reshape(-1))


def _heading_at(lane: AbstractLane, s: np.ndarray) -> np.ndarray:
    kind = type(lane)
    if kind is StraightLane:
        return np.full_like(s, lane.heading)
    if kind is SineLane:
        return lane.heading + np.arctan(lane.amplitude * lane.pulsation * np.cos(lane.pulsation * s + lane.phase))
    if kind is CircularLane:
        phi = lane.direction * s / lane.radius + lane.start_phase
        return phi + np.pi / 2 * lane.direction
    return np.array([lane.heading_at(v) for v in s.tolist()], dtype=float).reshape(-1)


def lane_distances_with_heading(lane: AbstractLane, points: np.ndarray, headings: np.ndarray) -> np.ndarray:
    """`lane.distance_with_heading(p, h)` for many (p, h), with the same operations."""
    if type(lane) not in (StraightLane, SineLane, CircularLane):
        return np.array([lane.distance_with_heading(p, h) for p, h in zip(points, headings.tolist(), strict=True)],
                        dtype=float).reshape(-1)
    s, r = lane_coordinates(lane, points)
    angle = np.abs(((headings - _heading_at(lane, s)) + np.pi) % (2 * np.pi) - np.pi)
    return np.abs(r) + np.maximum(s - lane.length, 0) + np.maximum(0 - s, 0) + 1.0 * angle


def straight_lane_distances(points, headings, starts, directions, laterals, lane_headings, lengths) -> np.ndarray:
    """`lane.distance_with_heading(p, h)` for many straight lanes (rows) and points (columns) in one pass:
    `lane_distances_with_heading`'s operations, elementwise (`np.vecdot` over the last axis is the same dot)."""
    delta = points[None, :, :] - starts[:, None, :]
    s = np.vecdot(delta, directions[:, None, :])
    r = np.vecdot(delta, laterals[:, None, :])
    angle = np.abs(((headings[None, :] - lane_headings[:, None]) + np.pi) % (2 * np.pi) - np.pi)
    return np.abs(r) + np.maximum(s - lengths[:, None], 0) + np.maximum(0 - s, 0) + 1.0 * angle


def circular_lane_distances(points, headings, centers, radii, start_phases, directions, lengths) -> np.ndarray:
    """`lane.distance_with_heading(p, h)` for many circular lanes (rows) and points (columns): the operations of
    `lane_coordinates` and `_heading_at` for a circular lane, elementwise."""
    delta = points[None, :, :] - centers[:, None, :]
    phi = np.arctan2(delta[:, :, 1], delta[:, :, 0])
    start, direction, radius = start_phases[:, None], directions[:, None], radii[:, None]
    phi = start + (((phi - start) + np.pi) % (2 * np.pi) - np.pi)
    distance = np.sqrt(np.vecdot(delta, delta))
    s = direction * (phi - start) * radius
    r = direction * (radius - distance)
    lane_heading = (direction * s / radius + start) + np.pi / 2 * direction
    angle = np.abs(((headings[None, :] - lane_heading) + np.pi) % (2 * np.pi) - np.pi)
    return np.abs(r) + np.maximum(s - lengths[:, None], 0) + np.maximum(0 - s, 0) + 1.0 * angle


def on_lane_mask(lane: AbstractLane, s: np.ndarray, r: np.ndarray, margin: float = 1) -> np.ndarray:
    """`lane.on_lane(position, s, r, margin)` for many points."""
    if type(lane) in (StraightLane, SineLane, CircularLane):
        return ((np.abs(r) <= lane.width / 2 + margin) & (-lane.VEHICLE_LENGTH <= s)
                & (s < lane.length + lane.VEHICLE_LENGTH))
    flags = [bool(lane.on_lane(None, a, b, margin=margin)) for a, b in zip(s.tolist(), r.tolist(), strict=True)]
    return np.array(flags, dtype=bool).reshape(-1)


class _LaneView:
    """Everyone's coordinates on one lane, and those on it sorted by (longitudinal, list order)."""

    __slots__ = ("s", "r", "sorted_s", "sorted_k")

    def __init__(self, lane: AbstractLane, points: np.ndarray, eligible: np.ndarray):
        s, r = lane_coordinates(lane, points)
        on = on_lane_mask(lane, s, r) & eligible
        ks = np.flatnonzero(on)
        s_on = s[ks]
        order = np.lexsort((ks, s_on))
        self.s = s.tolist()
        self.r = r.tolist()
        self.sorted_s = s_on[order].tolist()
        self.sorted_k = ks[order].tolist()

    @classmethod
    def of_many(cls, lane: AbstractLane, frames: list[_FrameIndex]) -> list[_LaneView]:
        """The view of `lane` (or of a lane equal to it in every parameter) in each frame, in one pass over all the
        frames' items: elementwise the same coordinates, and within each frame the same order."""
        sizes = [len(frame.points) for frame in frames]
        points = np.concatenate([frame.points for frame in frames])
        s, r = lane_coordinates(lane, points)
        on = on_lane_mask(lane, s, r) & np.concatenate([frame.eligible for frame in frames])
        owner = np.repeat(np.arange(len(frames)), sizes)
        starts = np.cumsum([0] + sizes[:-1])
        ks = np.flatnonzero(on)
        local = ks - starts[owner[ks]]
        s_on = s[ks]
        order = np.lexsort((local, s_on, owner[ks]))
        counts = np.bincount(owner[ks], minlength=len(frames)).tolist()
        s_all, r_all = s.tolist(), r.tolist()
        sorted_s, sorted_k = s_on[order].tolist(), local[order].tolist()
        views, at, on_at = [], 0, 0
        for size, count in zip(sizes, counts, strict=True):
            view = cls.__new__(cls)
            view.s, view.r = s_all[at:at + size], r_all[at:at + size]
            view.sorted_s, view.sorted_k = sorted_s[on_at:on_at + count], sorted_k[on_at:on_at + count]
            views.append(view)
            at += size
            on_at += count
        return views


def prime_views(frames: list[_FrameIndex]) -> None:
    """The views every frame will ask for first (each `FastIDMVehicle`'s current and target lane), for lanes that
    are equal across frames computed in one pass (`_LaneView.of_many`); others are computed when asked, as ever."""
    wanted: dict = {}
    for frame in frames:
        road = frame.road
        table, get_lane = road.lane_table(), road.network.get_lane
        vehicles = [v for v in road.vehicles if type(v) is FastIDMVehicle]
        for index in {v.lane_index for v in vehicles} | {v.target_lane_index for v in vehicles}:
            row = table.rows.get(index)
            if row is not None:
                wanted.setdefault((table.key, row), []).append((frame, get_lane(index)))
    for pairs in wanted.values():
        for (frame, lane), view in zip(pairs, _LaneView.of_many(pairs[0][1], [f for f, _ in pairs]), strict=True):
            frame.views[id(lane)] = view


class _FrameIndex:
    """One frame's view of the road: the positions of `road.vehicles + road.objects` while nobody moves."""

    def __init__(self, road: Road):
        self.road = road
        self.items = road.vehicles + road.objects
        self.slot = {id(item): k for k, item in enumerate(self.items)}
        self.points = np.array([item.position for item in self.items], dtype=float).reshape(-1, 2)
        self.eligible = np.array([not isinstance(item, Landmark) for item in self.items], dtype=bool).reshape(-1)
        self.views: dict[int, _LaneView] = {}
        self.motion: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # id -> (direction, velocity), as stock's
        self._motion_arrays: tuple[np.ndarray, np.ndarray] | None = None
        self.motion_rows: tuple | None = None  # (directions, velocities, first row) shared with a batch's frames
        self.powers: dict = {}  # (base, exponent) -> np.power(base, exponent)
        self.dvs: dict[tuple[int, int], float] = {}  # (ego slot, front slot) -> projected speed difference
        # Lane changers (target lane other than the current lane) by target lane, in list order, for the
        # "someone else is changing into my lane" check; kept current as vehicles decide (`retarget`).
        self.targets: dict = {}
        for k, vehicle in enumerate(road.vehicles):
            target = getattr(vehicle, "target_lane_index", None)
            if target is not None and target != vehicle.lane_index:
                self.targets.setdefault(target, []).append(k)

    def view(self, lane: AbstractLane) -> _LaneView:
        view = self.views.get(id(lane))
        if view is None:
            view = self.views[id(lane)] = _LaneView(lane, self.points, self.eligible)
        return view

    def coordinates(self, lane: AbstractLane, item) -> tuple[float, float]:
        k = self.slot.get(id(item))
        if k is None or self.items[k] is not item:
            return lane.local_coordinates(item.position)
        view = self.view(lane)
        return view.s[k], view.r[k]

    def direction_velocity(self, item) -> tuple[np.ndarray, np.ndarray]:
        """`item.direction` and `item.velocity` (speed and heading do not change while vehicles decide)."""
        pair = self.motion.get(id(item))
        if pair is None:
            direction = item.direction
            velocity = item.velocity
            pair = self.motion[id(item)] = (direction, velocity)
        return pair

    def retarget(self, k: int, old, new) -> None:
        if old == new:
            return
        lane_index = self.items[k].lane_index
        if old is not None and old != lane_index:
            self.targets[old].remove(k)
        if new is not None and new != lane_index:
            bucket = self.targets.setdefault(new, [])
            bucket.append(k)
            bucket.sort()

    def front(self, me: int, lane: AbstractLane) -> int:
        """The slot of `neighbours(items[me], lane)[0]`, or -1: the same search, front side only."""
        view = self.view(lane)
        values, keys = view.sorted_s, view.sorted_k
        n = len(values)
        j = bisect_left(values, view.s[me])
        while j < n:
            value = values[j]
            end = j
            while end + 1 < n and values[end + 1] == value:
                end += 1
            for t in range(end, j - 1, -1):
                if keys[t] != me:
                    return keys[t]
            j = end + 1
        return -1

    def slot_of(self, item) -> int:
        """The item's slot in this frame, or -1 where it is not one of the frame's items."""
        k = self.slot.get(id(item), -1)
        if k >= 0 and self.items[k] is not item:
            return -1
        return k

    def power(self, base, exponent):
        """`np.power(base, exponent)` of two scalars, memoised for the frame (a pure function of its inputs)."""
        key = (base, exponent)
        value = self.powers.get(key)
        if value is None:
            value = self.powers[key] = np.power(base, exponent)
        return value

    def dv(self, k_ego: int, k_front: int) -> float:
        """`np.dot(ego.velocity - front.velocity, ego.direction)` for the items at two slots, memoised."""
        key = (k_ego, k_front)
        value = self.dvs.get(key)
        if value is None:
            directions, velocities = self.motion_arrays()
            value = self.dvs[key] = float(np.dot(velocities[k_ego] - velocities[k_front], directions[k_ego]))
        return value

    def motion_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(directions, velocities) of all items, rows as `item.direction` and `item.velocity` give them."""
        if self._motion_arrays is None:
            self._motion_arrays = _motion_of(self.items)
        return self._motion_arrays

    def neighbours(self, vehicle, lane: AbstractLane):
        """Stock `neighbour_vehicles` on one lane: front has the smallest s >= s_ego (the last in list order
        among equals), rear the largest s < s_ego (the first among equals); the vehicle itself is skipped."""
        view = self.view(lane)
        me = self.slot.get(id(vehicle))
        if me is not None and self.items[me] is not vehicle:
            me = None
        s = view.s[me] if me is not None else lane.local_coordinates(vehicle.position)[0]
        values, keys = view.sorted_s, view.sorted_k
        n = len(values)
        front = rear = None
        p = j = bisect_left(values, s)
        while j < n and front is None:
            end = j
            while end + 1 < n and values[end + 1] == values[j]:
                end += 1
            for t in range(end, j - 1, -1):
                if keys[t] != me:
                    front = self.items[keys[t]]
                    break
            j = end + 1
        j = p - 1
        while j >= 0 and rear is None:
            start = j
            while start - 1 >= 0 and values[start - 1] == values[j]:
                start -= 1
            for t in range(start, j + 1):
                if keys[t] != me:
                    rear = self.items[keys[t]]
                    break
            j = start - 1
        return front, rear


def _motion_of(items: list) -> tuple[np.ndarray, np.ndarray]:
    """(directions, velocities) of items, rows as `item.direction` and `item.velocity` give them."""
    headings = np.array([item.heading for item in items], dtype=float).reshape(-1)
    speeds = np.array([item.speed for item in items], dtype=float).reshape(-1)
    directions = np.stack([np.cos(headings), np.sin(headings)], axis=1)
    velocities = speeds[:, None] * directions
    for k, item in enumerate(items):  # any class with its own direction or velocity keeps it
        kind = type(item)
        if kind.direction is not _DIRECTION or kind.velocity not in _VELOCITIES:
            directions[k], velocities[k] = item.direction, item.velocity
    return directions, velocities


def _frame(road) -> _FrameIndex | None:
    return getattr(road, "_frame", None)


def lane_distance(a, b, lane: AbstractLane | None = None) -> float:
    """`a.lane_distance_to(b, lane)`, from the frame's coordinates where the road has a frame open."""
    if not b:
        return np.nan
    lane = lane or a.lane
    frame = _frame(a.road)
    if frame is None:
        return lane.local_coordinates(b.position)[0] - lane.local_coordinates(a.position)[0]
    return frame.coordinates(lane, b)[0] - frame.coordinates(lane, a)[0]


def sweep_pairs(points: np.ndarray, reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All pairs (i, j), i < j, whose boxes of half-size reach[i] + reach[j] overlap: sweep and prune on x."""
    n = len(points)
    if n < 2:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    order = np.argsort(points[:, 0], kind="stable")
    xs, ys, rs = points[order, 0], points[order, 1], reach[order]
    hi = np.searchsorted(xs, xs + rs + rs.max(), side="right")
    counts = np.maximum(hi - np.arange(1, n + 1), 0)
    a = np.repeat(np.arange(n), counts)
    b = a + 1 + (np.arange(len(a)) - np.repeat(np.cumsum(counts) - counts, counts))
    bound = rs[a] + rs[b]
    keep = (xs[b] - xs[a] <= bound) & (np.abs(ys[b] - ys[a]) <= bound)
    i, j = order[a[keep]], order[b[keep]]
    return np.minimum(i, j), np.maximum(i, j)


def separated(points, headings, lengths, widths, velocities, dt, i, j) -> np.ndarray:
    """Pairs whose rectangles are apart along one of their four axes by more than the relative motion in dt.

    For such a pair `are_polygons_intersecting` finds a separating axis even after sweeping i's interval by
    the relative displacement, so both `intersecting` and `will_intersect` are False and `handle_collisions`
    changes nothing. The gap must exceed BROAD_PHASE_SLACK, far above the rounding of either computation.
    The four axes (i's length and width axes, then j's) are rows of one (4, pairs) computation.
    """
    c, s = np.cos(headings), np.sin(headings)
    centre_gap = points[j] - points[i]
    motion = (velocities[i] - velocities[j]) * dt
    ci, si, cj, sj = c[i], s[i], c[j], s[j]
    nx = np.stack((ci, -si, cj, -sj))  # axis normals, one row per axis
    ny = np.stack((si, ci, sj, cj))

    def half(k_c, k_s, k):
        along = np.abs(k_c * nx + k_s * ny)
        across = np.abs(-k_s * nx + k_c * ny)
        return lengths[k] / 2 * along + widths[k] / 2 * across

    centre = centre_gap[:, 0] * nx + centre_gap[:, 1] * ny  # B's centre minus A's, on each axis
    projection = motion[:, 0] * nx + motion[:, 1] * ny
    extent = half(ci, si, i) + half(cj, sj, j)
    gap = np.where(centre >= 0, centre - extent - np.maximum(projection, 0),
                   -centre - extent + np.minimum(projection, 0))
    return (gap > BROAD_PHASE_SLACK).any(axis=0)


class FastRoadMixin:
    """The fast parts of `Road`: a frame index during `act`, batched lanes and a collision broad phase in `step`."""

    _frame: _FrameIndex | None = None
    _pending: list | None = None

    def act(self) -> None:
        """Everyone's `act`, in list order; `FastIDMVehicle`s decide their lanes in that order (`follow_road`,
        `change_lane_policy`: the only parts anyone else reads, through `target_lane_index`) and get their
        steering and acceleration afterwards, all at once (`batch_controls`): nothing a vehicle reads while
        deciding (positions, speeds, headings, target lanes) depends on another vehicle's action."""
        batch_controls([self.decide()])

    def decide(self, frame: _FrameIndex | None = None) -> tuple[_FrameIndex, list[int]]:
        """The first half of `act`: everyone else acts, the `FastIDMVehicle`s decide their lanes; returns the frame
        and the slots of those whose controls `batch_controls` computes (for many roads at once in a batch)."""
        self._frame = frame = frame or _FrameIndex(self)
        batched = not self.neighbour_vehicles_connected_lanes
        batch = []
        try:
            for k, vehicle in enumerate(self.vehicles):
                old = getattr(vehicle, "target_lane_index", None)
                if batched and type(vehicle) is FastIDMVehicle and vehicle.road is self:
                    if vehicle.crashed:
                        continue
                    vehicle.follow_road()
                    if vehicle.enable_lane_change:
                        vehicle.change_lane_policy()
                    batch.append(k)
                else:
                    vehicle.act()
                frame.retarget(k, old, getattr(vehicle, "target_lane_index", None))
        finally:
            self._frame = None
        return frame, batch

    def neighbour_vehicles(self, vehicle, lane_index=None):
        if self.neighbour_vehicles_connected_lanes:
            return Road.neighbour_vehicles(self, vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        frame = self._frame or _FrameIndex(self)
        return frame.neighbours(vehicle, self.network.get_lane(lane_index))

    # -- step ------------------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        self.before_moves(dt)
        batch = self.move(dt)
        if batch:
            _step_kinematics(batch, dt)
        self.settle([self], [batch], dt)

    def before_moves(self, dt: float) -> None:
        """What the road does before anyone moves (the regulated road enforces its rules)."""

    def move(self, dt: float) -> list:
        """Everyone moves but the `FastIDMVehicle`s without a pending impact, which are returned to be moved all at
        once (`_step_kinematics`); the lane updates are deferred (`_pending`) until `settle`."""
        self._pending = [] if not self.record_history else None
        batch = []
        for vehicle in self.vehicles:
            if type(vehicle) is FastIDMVehicle and vehicle.impact is None and self._pending is not None:
                batch.append(vehicle)
            else:
                vehicle.step(dt)
        return batch

    @staticmethod
    def settle(roads: list, batches: list[list], dt: float) -> None:
        """After `move` and the batch's kinematics on each road: everyone's closest lane, then the collisions."""
        pending = []
        for road, batch in zip(roads, batches, strict=True):
            moved, road._pending = road._pending, None
            if moved is not None:
                moved.extend(batch)
            pending.append(moved or [])
        update_lanes(roads, pending)
        handle_collisions(roads, dt)

    def lane_table(self) -> LaneTable:
        table = getattr(self, "_lanes_cache", None)
        if table is None or table.network is not self.network:
            table = self._lanes_cache = LaneTable.of(self.network)
        return table


class LaneTable:
    """A network's lanes in graph order, their parameters stacked by kind for distance passes, and a key that is
    equal for networks whose lanes are equal in every parameter a lane distance reads (copies of one road): the
    vehicles of such networks find their closest lanes in one pass."""

    def __init__(self, network, indexes: list, lanes: list):
        self.network, self.indexes, self.lanes = network, indexes, lanes
        self.rows = {index: k for k, index in enumerate(indexes)}
        kinds = [type(lane) for lane in lanes]
        self.straight = np.array([k for k, kind in enumerate(kinds) if kind is StraightLane], dtype=np.intp)
        self.circular = np.array([k for k, kind in enumerate(kinds) if kind is CircularLane], dtype=np.intp)
        self.other = [k for k, kind in enumerate(kinds) if kind not in (StraightLane, CircularLane)]
        straight = [lanes[k] for k in self.straight]
        self.straight_parameters = (
            np.array([lane.start for lane in straight], dtype=float).reshape(-1, 2),
            np.array([lane.direction for lane in straight], dtype=float).reshape(-1, 2),
            np.array([lane.direction_lateral for lane in straight], dtype=float).reshape(-1, 2),
            np.array([lane.heading for lane in straight], dtype=float),
            np.array([lane.length for lane in straight], dtype=float))
        circular = [lanes[k] for k in self.circular]
        self.circular_parameters = (
            np.array([lane.center for lane in circular], dtype=float).reshape(-1, 2),
            np.array([lane.radius for lane in circular], dtype=float),
            np.array([lane.start_phase for lane in circular], dtype=float),
            np.array([lane.direction for lane in circular], dtype=float),
            np.array([lane.length for lane in circular], dtype=float))
        others = tuple(_lane_parameters(lanes[k]) for k in self.other)
        # a lane class this module does not know makes the table its own group (a copy's sentinel is a new object)
        self.key = (tuple(indexes), tuple(kind.__name__ for kind in kinds),
                    *(a.tobytes() for a in self.straight_parameters + self.circular_parameters),
                    others if all(p is not None for p in others) else object())

    @classmethod
    def of(cls, network) -> LaneTable:
        indexes, lanes = [], []
        for _from, to_dict in network.graph.items():
            for _to, lanes_ in to_dict.items():
                for _id, lane in enumerate(lanes_):
                    indexes.append((_from, _to, _id))
                    lanes.append(lane)
        return cls(network, indexes, lanes)

    def distances(self, points: np.ndarray, headings: np.ndarray) -> np.ndarray:
        """(lanes, points): `lane.distance_with_heading(p, h)` of every lane of the table and every point."""
        distances = np.empty((len(self.lanes), len(points)), dtype=float)
        if len(self.straight):
            distances[self.straight] = straight_lane_distances(points, headings, *self.straight_parameters)
        if len(self.circular):
            distances[self.circular] = circular_lane_distances(points, headings, *self.circular_parameters)
        for k in self.other:
            distances[k] = lane_distances_with_heading(self.lanes[k], points, headings)
        return distances


def _lane_parameters(lane) -> tuple | None:
    """What a sine lane's distance reads, or None for a lane class this module does not know."""
    if type(lane) is SineLane:
        return (lane.start.tobytes(), lane.direction.tobytes(), lane.direction_lateral.tobytes(), lane.heading,
                lane.length, lane.amplitude, lane.pulsation, lane.phase)
    return None


def update_lanes(roads: list, pending: list[list]) -> None:
    """Each pending vehicle's `on_state_update` (closest lane with heading), for the vehicles of many roads at
    once: one distance pass per group of roads with equal lane tables."""
    groups: dict = {}
    for road, vehicles in zip(roads, pending, strict=True):
        if vehicles:
            table = road.lane_table()
            groups.setdefault(table.key, []).append((table, vehicles))
    for members in groups.values():
        vehicles = [v for _, group in members for v in group]
        points = np.array([v.position for v in vehicles], dtype=float).reshape(-1, 2)
        headings = np.array([v.heading for v in vehicles], dtype=float).reshape(-1)
        best = np.argmin(members[0][0].distances(points, headings), axis=0).tolist()
        at = 0
        for table, group in members:
            indexes, lanes = table.indexes, table.lanes
            for vehicle, k in zip(group, best[at:at + len(group)], strict=True):
                vehicle.lane_index = indexes[k]
                vehicle.lane = lanes[k]
            at += len(group)


_PAIRS: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}


def _candidate_pairs(items: int, vehicles: int) -> tuple[np.ndarray, np.ndarray]:
    """Every pair (i < j) of a road's `vehicles + objects` with i a vehicle (objects never meet objects)."""
    pairs = _PAIRS.get((items, vehicles))
    if pairs is None:
        i, j = np.triu_indices(items, 1)
        keep = i < vehicles
        pairs = _PAIRS[(items, vehicles)] = (i[keep], j[keep])
    return pairs


def handle_collisions(roads: list, dt: float) -> None:
    """Stock's all-pairs `handle_collisions` on each road, on the pairs a conservative broad phase keeps, in stock's
    order, for the items of many roads at once (pairs only within a road).

    Stock's own pre-check skips a pair when |p_j - p_i| > (d_i + d_j) / 2 + v_i dt; every pair within that
    distance lies within the boxes of half-size R_i + R_j, R = d / 2 + max(v dt, 0) + slack: those pairs, and any
    others kept, go on to the separating-axis rejection (`separated`), the rest do nothing in stock.
    """
    everything, spans = [], []
    for road in roads:
        items = road.vehicles + road.objects
        spans.append((len(everything), len(items), len(road.vehicles)))
        everything += items
    if len(everything) < 2:
        return
    points = np.array([item.position for item in everything], dtype=float).reshape(-1, 2)
    diagonal = np.array([item.diagonal for item in everything], dtype=float)
    speed = np.array([item.speed for item in everything], dtype=float)
    reach = diagonal / 2 + np.maximum(speed * dt, 0.0) + BROAD_PHASE_SLACK
    firsts, seconds = [], []
    for at, items, vehicles in spans:
        if items < 2:
            continue
        if items > ALL_PAIRS_ITEMS:  # a crowded road: sweep and prune
            i, j = sweep_pairs(points[at:at + items], reach[at:at + items])
            keep = i < vehicles
            i, j = i[keep], j[keep]
        else:
            i, j = _candidate_pairs(items, vehicles)
        firsts.append(i + at)
        seconds.append(j + at)
    if not firsts:
        return
    i, j = np.concatenate(firsts), np.concatenate(seconds)
    bound = reach[i] + reach[j]
    keep = (np.abs(points[j, 0] - points[i, 0]) <= bound) & (np.abs(points[j, 1] - points[i, 1]) <= bound)
    i, j = i[keep], j[keep]
    if not len(i):
        return
    headings = np.array([item.heading for item in everything], dtype=float)
    lengths = np.array([item.LENGTH for item in everything], dtype=float)
    widths = np.array([item.WIDTH for item in everything], dtype=float)
    velocities = speed[:, None] * np.stack([np.cos(headings), np.sin(headings)], axis=1)
    keep = ~separated(points, headings, lengths, widths, velocities, dt, i, j)
    i, j = i[keep], j[keep]
    order = np.lexsort((j, i))  # vehicles j > i in list order, then objects: stock's loop order (roads in turn)
    for a, b in zip(i[order].tolist(), j[order].tolist(), strict=True):
        everything[a].handle_collisions(everything[b], dt)


def _step_kinematics(vehicles: list, dt: float) -> None:
    """`IDMVehicle.step` (timer, `clip_actions`, `Vehicle.step`'s bicycle model) for many vehicles at once.

    Only for vehicles without a pending impact; the same elementwise operations as the scalar code, and
    numpy's tan/arctan/cos/sin give an array's elements the values they give each scalar (tested). The lane
    update (`on_state_update`) is left to the caller.
    """
    steering, acceleration = [], []
    for v in vehicles:
        v.timer += dt
        v.clip_actions()
        steering.append(v.action["steering"])
        acceleration.append(v.action["acceleration"])
    steer = np.array(steering, dtype=float)
    accel = np.array(acceleration, dtype=float)
    speed = np.array([v.speed for v in vehicles], dtype=float)
    heading = np.array([v.heading for v in vehicles], dtype=float)
    half_length = np.array([v.LENGTH / 2 for v in vehicles], dtype=float)
    beta = np.arctan(1 / 2 * np.tan(steer))
    course = heading + beta
    vx, vy = speed * np.cos(course), speed * np.sin(course)
    new_heading = (heading + speed * np.sin(beta) / half_length * dt).tolist()
    new_speed = (speed + accel * dt).tolist()
    dx, dy = (vx * dt).tolist(), (vy * dt).tolist()
    for k, v in enumerate(vehicles):
        position = v.position
        position[0] += dx[k]
        position[1] += dy[k]
        v.heading = new_heading[k]
        v.speed = new_speed[k]


def _not_zero(x: np.ndarray, eps: float = 1e-2) -> np.ndarray:
    """`utils.not_zero` elementwise (NaN, neither > eps nor >= 0, gives -eps as there)."""
    return np.where(np.abs(x) > eps, x, np.where(x >= 0, eps, -eps))


_CONTROL_PARAMETERS = attrgetter("speed", "heading", "LENGTH", "MAX_STEERING_ANGLE", "KP_LATERAL", "KP_HEADING",
                                 "TAU_PURSUIT", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DELTA", "ACC_MAX",
                                 "DISTANCE_WANTED", "TIME_WANTED")


def prime_motion(frames: list[_FrameIndex]) -> None:
    """Every frame's `motion_arrays` in one pass over all their items (rows of one pair of arrays, which
    `batch_controls` then indexes across frames): elementwise the same values as each frame's own."""
    items = [item for frame in frames for item in frame.items]
    directions, velocities = _motion_of(items)
    at = 0
    for frame in frames:
        n = len(frame.items)
        frame._motion_arrays = (directions[at:at + n], velocities[at:at + n])
        frame.motion_rows = (directions, velocities, at)
        at += n


def _motion_rows(frames: list[_FrameIndex]) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(directions, velocities, each frame's first row) of the frames' items as one pair of arrays."""
    first = frames[0].motion_rows
    if first is not None and all(frame.motion_rows is not None and frame.motion_rows[0] is first[0]
                                 for frame in frames):  # primed together (`prime_motion`)
        return first[0], first[1], [frame.motion_rows[2] for frame in frames]
    arrays = [frame.motion_arrays() for frame in frames]
    if len(arrays) == 1:
        return arrays[0][0], arrays[0][1], [0]
    offsets = np.cumsum([0] + [len(d) for d, _ in arrays[:-1]]).tolist()
    return np.concatenate([d for d, _ in arrays]), np.concatenate([v for _, v in arrays]), offsets


def batch_controls(groups: list[tuple[_FrameIndex, list[int]]]) -> None:
    """The second half of `FastIDMVehicle.act` (steering, then IDM on the current and target lanes) for the
    vehicles at the slots of each frame (not crashed, lanes decided), for all frames at once.

    Elementwise the same operations in the same order as `ControlledVehicle.steering_control` and
    `IDMVehicle.acceleration` (numpy's arcsin/tan/arctan/power give a contiguous array's elements the values
    they give each scalar; `np.vecdot` is `np.dot`'s dot; `np.power(x, 2)` is `x * x`; Python's `max(x, 0)`
    is `0 if 0 > x else x` and `min(a, b)` is `b if b < a else a`); the neighbours are stock's
    (`_FrameIndex.front`).
    """
    groups = [(frame, slots) for frame, slots in groups if slots]
    if not groups:
        return
    _, _, offsets = rows_of = _motion_rows([frame for frame, _ in groups])
    vehicles = [frame.items[k] for frame, slots in groups for k in slots]
    n = len(vehicles)
    (speed, heading, length, max_steering, kp_lateral, kp_heading, tau_pursuit, comfort_max, comfort_min, delta,
     acc_max, distance_wanted, time_wanted) = np.array([_CONTROL_PARAMETERS(v) for v in vehicles],
                                                       dtype=float).reshape(n, -1).T.copy()
    lateral, lateral_s, target_speed, future_lanes = [], [], [], []
    rows, egos, fronts, gaps_d = [], [], [], []  # rows with a front vehicle: (row, ego row, front row, distance)
    second = []  # the vehicle (by number) of each target-lane row: rows n, n + 1, ...
    i = 0
    for (frame, slots), at in zip(groups, offsets, strict=True):
        get_lane, view_of, front_of, items = frame.road.network.get_lane, frame.view, frame.front, frame.items
        for k in slots:
            v = items[k]
            target_lane_index = v.target_lane_index
            target_lane = get_lane(target_lane_index)
            future_lanes.append(target_lane)
            view = view_of(target_lane)
            lateral.append(view.r[k])
            lateral_s.append(view.s[k])
            lane = v.lane
            ego_target_speed = getattr(v, "target_speed", 0)
            if lane and lane.speed_limit is not None:
                ego_target_speed = _clip(ego_target_speed, 0, lane.speed_limit)
            target_speed.append(ego_target_speed)
            lane_index = v.lane_index
            f = front_of(k, get_lane(lane_index))
            if f >= 0:
                s = view_of(lane).s
                rows.append(i)
                egos.append(at + k)
                fronts.append(at + f)
                gaps_d.append(s[f] - s[k])
            if lane_index != target_lane_index:
                f = front_of(k, target_lane)
                if f >= 0:
                    s = view_of(lane).s
                    rows.append(n + len(second))
                    egos.append(at + k)
                    fronts.append(at + f)
                    gaps_d.append(s[f] - s[k])
                second.append(i)
            i += 1
    # -- steering_control(target_lane_index), then act's clip --------------------------------------
    future_s = np.array(lateral_s, dtype=float) + speed * tau_pursuit
    future_heading = [lane.heading_at(x) for lane, x in zip(future_lanes, future_s.tolist(), strict=True)]
    speed_nz = _not_zero(speed)
    lateral_speed_command = -kp_lateral * np.array(lateral, dtype=float)
    heading_command = np.arcsin(np.clip(lateral_speed_command / speed_nz, -1, 1))
    heading_ref = np.array(future_heading, dtype=float) + np.clip(heading_command, -np.pi / 4, np.pi / 4)
    heading_rate_command = kp_heading * (((heading_ref - heading) + np.pi) % (2 * np.pi) - np.pi)
    slip_angle = np.arcsin(np.clip(length / 2 / speed_nz * heading_rate_command, -1, 1))
    steering = np.clip(np.arctan(2 * np.tan(slip_angle)), -max_steering, max_steering)
    steering = np.clip(steering, -max_steering, max_steering).tolist()
    # -- acceleration(self, front) on the current lane, and on the target lane while changing ----------
    base = np.where(0 > speed, 0.0, speed) / np.abs(_not_zero(np.array(target_speed, dtype=float)))
    free = comfort_max * (1 - np.power(base, delta))
    owner = np.array(list(range(n)) + second, dtype=np.intp)
    acceleration = free[owner]
    if rows:
        rows_ = np.array(rows, dtype=np.intp)
        who = owner[rows_]
        directions, velocities, _ = rows_of
        egos_, fronts_ = np.array(egos, dtype=np.intp), np.array(fronts, dtype=np.intp)
        dv = np.vecdot(velocities[egos_] - velocities[fronts_], directions[egos_])
        v_speed, c_max = speed[who], comfort_max[who]
        gap = ((distance_wanted[who] + v_speed * time_wanted[who])
               + v_speed * dv / (2 * np.sqrt(-c_max * comfort_min[who])))
        ratio = gap / _not_zero(np.array(gaps_d, dtype=float))
        acceleration[rows_] = acceleration[rows_] - c_max * (ratio * ratio)
    current = acceleration[:n]
    if second:
        picks = np.array(second, dtype=np.intp)
        first, other = current[picks], acceleration[n:]
        current[picks] = np.where(other < first, other, first)
    current = np.clip(current, -acc_max, acc_max).tolist()
    for v, delta_f, a in zip(vehicles, steering, current, strict=True):
        v.action = {"steering": delta_f, "acceleration": a}


class FastRoad(FastRoadMixin, Road):
    """`Road` with indexed neighbour search, batched lane updates and a collision broad phase."""


def _predict_constant_speed(vehicle, times: np.ndarray):
    """`vehicle.predict_trajectory_constant_speed(times)` without deep copies.

    Controlled vehicles (all of simdrive's) predict along their route with no copy in stock already;
    a plain `Vehicle` is integrated here with `Vehicle.step`'s arithmetic on local variables.
    """
    if type(vehicle) is not Vehicle:  # controlled vehicles (and any other class) keep their own prediction
        return vehicle.predict_trajectory_constant_speed(times)
    if vehicle.prediction_type == "zero_steering":
        steering = 0.0
    elif vehicle.prediction_type == "constant_steering":
        steering = vehicle.action["steering"]
    else:
        raise ValueError("Unknown predition type")
    acceleration = 0.0
    position, heading, speed = vehicle.position.copy(), vehicle.heading, vehicle.speed
    impact, crashed = vehicle.impact, vehicle.crashed
    positions, headings = [], []
    for dt in np.diff(np.concatenate(([0.0], times))):
        if crashed:
            steering, acceleration = 0, -1.0 * speed
        steering, acceleration = float(steering), float(acceleration)
        if speed > vehicle.MAX_SPEED:
            acceleration = min(acceleration, 1.0 * (vehicle.MAX_SPEED - speed))
        elif speed < vehicle.MIN_SPEED:
            acceleration = max(acceleration, 1.0 * (vehicle.MIN_SPEED - speed))
        beta = np.arctan(1 / 2 * np.tan(steering))
        v = speed * np.array([np.cos(heading + beta), np.sin(heading + beta)])
        position += v * dt
        if impact is not None:
            position += impact
            crashed, impact = True, None
        heading += speed * np.sin(beta) / (vehicle.LENGTH / 2) * dt
        speed += acceleration * dt
        positions.append(position.copy())
        headings.append(heading)
    return positions, headings


class FastRegulatedRoad(FastRoadMixin, RegulatedRoad):
    """`RegulatedRoad` (right of way by lane priority) on the fast road, with linear-time conflict search."""

    def step(self, dt: float) -> None:
        FastRoadMixin.step(self, dt)

    def before_moves(self, dt: float) -> None:
        self.steps += 1  # RegulatedRoad.step, before Road.step
        if self.steps % int(1 / dt / self.REGULATION_FREQUENCY) == 0:
            self.enforce_road_rules()

    def enforce_road_rules(self) -> None:
        for v in self.vehicles:
            if getattr(v, "is_yielding", False):
                if v.yield_timer >= self.YIELD_DURATION * self.REGULATION_FREQUENCY:
                    v.target_speed = v.lane.speed_limit
                    delattr(v, "color")
                    v.is_yielding = False
                else:
                    v.yield_timer += 1
        vehicles = self.vehicles
        for i, j in self.conflict_candidates():
            v1, v2 = vehicles[i], vehicles[j]
            if self._conflict(v1, v2):
                yielding_vehicle = self.respect_priorities(v1, v2)
                if (yielding_vehicle is not None and isinstance(yielding_vehicle, ControlledVehicle)
                        and not isinstance(yielding_vehicle, MDPVehicle)):
                    yielding_vehicle.color = self.YIELDING_COLOR
                    yielding_vehicle.target_speed = 0
                    yielding_vehicle.is_yielding = True
                    yielding_vehicle.yield_timer = 0

    TIMES = np.arange(0.25, 3, 0.25)  # is_conflict_possible's defaults: horizon 3 s, step 0.25 s

    def conflict_candidates(self) -> list[tuple[int, int]]:
        """Predict each vehicle once; keep the pairs (i < j, sorted) whose predicted boxes come within a length."""
        vehicles = self.vehicles
        self._predictions = [_predict_constant_speed(v, self.TIMES) for v in vehicles]
        self._slots = {id(v): k for k, v in enumerate(vehicles)}
        if len(vehicles) < 2:
            return []
        lo = np.array([np.min(np.array(p[0]), axis=0) for p in self._predictions]).reshape(-1, 2)
        hi = np.array([np.max(np.array(p[0]), axis=0) for p in self._predictions]).reshape(-1, 2)
        # pre-check: |p2 - p1| > v1.LENGTH skips; boxes farther apart than the largest LENGTH never conflict
        length = max(v.LENGTH for v in vehicles)
        centre, half = (lo + hi) / 2, (hi - lo) / 2 + length / 2 + BROAD_PHASE_SLACK
        pairs = _box_pairs(centre, half)
        pairs.sort()
        return pairs

    def _conflict(self, v1, v2) -> bool:
        """`is_conflict_possible(v1, v2)` on the cached predictions: the same tests in the same order."""
        positions_1, headings_1 = self._predictions[self._slots[id(v1)]]
        positions_2, headings_2 = self._predictions[self._slots[id(v2)]]
        for position_1, heading_1, position_2, heading_2 in zip(positions_1, headings_1, positions_2, headings_2,
                                                                 strict=False):
            if np.linalg.norm(position_2 - position_1) > v1.LENGTH:
                continue
            if utils.rotated_rectangles_intersect(
                (position_1, 1.5 * v1.LENGTH, 0.9 * v1.WIDTH, heading_1),
                (position_2, 1.5 * v2.LENGTH, 0.9 * v2.WIDTH, heading_2),
            ):
                return True
        return False


def _box_pairs(centre: np.ndarray, half: np.ndarray) -> list[tuple[int, int]]:
    """Pairs (i < j) of axis-aligned boxes that overlap: sweep and prune on x."""
    n = len(centre)
    order = np.argsort(centre[:, 0] - half[:, 0], kind="stable").tolist()
    x0 = (centre[:, 0] - half[:, 0]).tolist()
    x1 = (centre[:, 0] + half[:, 0]).tolist()
    y0 = (centre[:, 1] - half[:, 1]).tolist()
    y1 = (centre[:, 1] + half[:, 1]).tolist()
    pairs = []
    for a in range(n):
        i = order[a]
        for b in range(a + 1, n):
            j = order[b]
            if x0[j] > x1[i]:
                break
            if y0[j] <= y1[i] and y0[i] <= y1[j]:
                pairs.append((i, j) if i < j else (j, i))
    return pairs


class FastIDMVehicle(IDMVehicle):
    """`IDMVehicle` reading lane coordinates from the road's frame index; the same decisions and numbers."""

    def on_state_update(self) -> None:
        pending = getattr(self.road, "_pending", None)
        if pending is not None:
            pending.append(self)  # the road finds everyone's closest lane at once after the moves
        else:
            super().on_state_update()

    def lane_distance_to(self, other, lane=None) -> float:
        return lane_distance(self, other, lane)

    def act(self, action: dict | str = None):
        frame = _frame(self.road)
        if frame is None:
            return super().act(action)
        if self.crashed:
            return
        action = {}
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        action["steering"] = _clip(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE,
                                   self.MAX_STEERING_ANGLE)
        front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.lane_index)
        action["acceleration"] = self.acceleration(ego_vehicle=self, front_vehicle=front_vehicle,
                                                   rear_vehicle=rear_vehicle)
        if self.lane_index != self.target_lane_index:
            front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.target_lane_index)
            target_idm_acceleration = self.acceleration(ego_vehicle=self, front_vehicle=front_vehicle,
                                                        rear_vehicle=rear_vehicle)
            action["acceleration"] = min(action["acceleration"], target_idm_acceleration)
        action["acceleration"] = _clip(action["acceleration"], -self.ACC_MAX, self.ACC_MAX)
        Vehicle.act(self, action)

    def follow_road(self) -> None:
        frame = _frame(self.road)
        if frame is None:
            return super().follow_road()
        lane = self.road.network.get_lane(self.target_lane_index)
        s = frame.coordinates(lane, self)[0]
        if s > lane.length - lane.VEHICLE_LENGTH / 2:
            self.target_lane_index = self.road.network.next_lane(self.target_lane_index, route=self.route,
                                                                 position=self.position,
                                                                 np_random=self.road.np_random)

    def steering_control(self, target_lane_index) -> float:
        frame = _frame(self.road)
        if frame is None:
            return super().steering_control(target_lane_index)
        target_lane = self.road.network.get_lane(target_lane_index)
        lane_coords = frame.coordinates(target_lane, self)
        lane_next_coords = lane_coords[0] + self.speed * self.TAU_PURSUIT
        lane_future_heading = target_lane.heading_at(lane_next_coords)
        lateral_speed_command = -self.KP_LATERAL * lane_coords[1]
        heading_command = np.arcsin(_clip(lateral_speed_command / utils.not_zero(self.speed), -1, 1))
        heading_ref = lane_future_heading + _clip(heading_command, -np.pi / 4, np.pi / 4)
        heading_rate_command = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        slip_angle = np.arcsin(_clip(self.LENGTH / 2 / utils.not_zero(self.speed) * heading_rate_command, -1, 1))
        steering_angle = np.arctan(2 * np.tan(slip_angle))
        steering_angle = _clip(steering_angle, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)
        return float(steering_angle)

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        ego_target_speed = getattr(ego_vehicle, "target_speed", 0)
        lane = ego_vehicle.lane
        if lane and lane.speed_limit is not None:
            ego_target_speed = _clip(ego_target_speed, 0, lane.speed_limit)
        speed = ego_vehicle.speed
        base = max(speed, 0) / abs(_not_zero_scalar(ego_target_speed))
        frame = getattr(self.road, "_frame", None) if ego_vehicle.road is self.road else None
        if frame is None:
            acceleration = self.COMFORT_ACC_MAX * (1 - np.power(base, self.DELTA))
        else:
            key = (base, self.DELTA)
            power = frame.powers.get(key)
            if power is None:
                power = frame.powers[key] = np.power(base, self.DELTA)
            acceleration = self.COMFORT_ACC_MAX * (1 - power)
        if front_vehicle:
            if frame is None:
                d = ego_vehicle.lane_distance_to(front_vehicle)
                gap = self.desired_gap(ego_vehicle, front_vehicle)
            else:
                slot, items = frame.slot, frame.items
                k_front, k_ego = slot.get(id(front_vehicle), -1), slot.get(id(ego_vehicle), -1)
                if k_front < 0 or k_ego < 0 or items[k_front] is not front_vehicle or items[k_ego] is not ego_vehicle:
                    d = frame.coordinates(lane, front_vehicle)[0] - frame.coordinates(lane, ego_vehicle)[0]
                    direction, velocity = frame.direction_velocity(ego_vehicle)
                    dv = np.dot(velocity - frame.direction_velocity(front_vehicle)[1], direction)
                else:
                    view = frame.views.get(id(lane)) or frame.view(lane)
                    s = view.s
                    d = s[k_front] - s[k_ego]
                    dv = frame.dvs.get((k_ego, k_front))
                    if dv is None:
                        dv = frame.dv(k_ego, k_front)
                # desired_gap; np.sqrt of a float is the correctly rounded square root, as math.sqrt
                gap = (self.DISTANCE_WANTED + speed * self.TIME_WANTED
                       + speed * dv / (2 * math.sqrt(-self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN)))
            ratio = gap / _not_zero_scalar(d)
            acceleration -= self.COMFORT_ACC_MAX * (ratio * ratio)  # np.power(x, 2) is x * x, bit for bit
        return acceleration

    def desired_gap(self, ego_vehicle, front_vehicle=None, projected: bool = True) -> float:
        frame = _frame(self.road)
        if frame is None or not projected:
            return super().desired_gap(ego_vehicle, front_vehicle, projected)
        d0 = self.DISTANCE_WANTED
        tau = self.TIME_WANTED
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        k_ego, k_front = frame.slot_of(ego_vehicle), frame.slot_of(front_vehicle)
        if k_ego < 0 or k_front < 0:
            direction, velocity = frame.direction_velocity(ego_vehicle)
            dv = np.dot(velocity - frame.direction_velocity(front_vehicle)[1], direction)
        else:
            dv = frame.dv(k_ego, k_front)
        return d0 + ego_vehicle.speed * tau + ego_vehicle.speed * dv / (2 * math.sqrt(ab))

    def change_lane_policy(self) -> None:
        frame = _frame(self.road)
        if frame is None:
            return super().change_lane_policy()
        if self.lane_index != self.target_lane_index:
            if self.lane_index[:2] == self.target_lane_index[:2]:
                for k in list(frame.targets.get(self.target_lane_index, ())):
                    v = frame.items[k]
                    if (v is not self and v.lane_index != self.target_lane_index
                            and isinstance(v, ControlledVehicle) and v.target_lane_index == self.target_lane_index):
                        d = self.lane_distance_to(v)
                        d_star = self.desired_gap(self, v)
                        if 0 < d < d_star:
                            self.target_lane_index = self.lane_index
                            break
            return
        if not utils.do_every(self.LANE_CHANGE_DELAY, self.timer):
            return
        self.timer = 0
        for lane_index in self.road.network.side_lanes(self.lane_index):
            lane = self.road.network.get_lane(lane_index)
            if lane.forbidden:
                continue
            longitudinal, lateral = frame.coordinates(lane, self)
            if not (np.abs(lateral) <= 2 * lane.width_at(longitudinal)
                    and 0 <= longitudinal < lane.length + lane.VEHICLE_LENGTH):
                continue
            if np.abs(self.speed) < 1:
                continue
            if self.mobil(lane_index):
                self.target_lane_index = lane_index
