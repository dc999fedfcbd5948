"""Hypothesis property tests: rigid-motion invariance, value sets, human identity, geometry equivalence."""

from __future__ import annotations

import math

import numpy as np
import shapely
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from metric_helpers import DT, T
from simdrive.metrics import EgoStates, FrameInputs, MapGeometry, Objects, Reference, score_frame
from simdrive.metrics.comfort import _filter
from simdrive.metrics.geometry import boxes_intersect, convex_intersect
from simdrive.metrics.inputs import box_corners

SETTINGS = settings(max_examples=40, deadline=None)

LANES = [[[-200, -2 + 4 * i], [400, -2 + 4 * i], [400, 2 + 4 * i], [-200, 2 + 4 * i]] for i in range(3)]
CENTERLINES = [[[-200, 4 * i], [400, 4 * i]] for i in range(3)]
INTERSECTION = [[40, -2], [60, -2], [60, 10], [40, 10]]
CONNECTOR = [[45, -2], [55, -2], [55, 2], [45, 2]]


@st.composite
def scenes(draw):
    """A random but plausible frame: an ego on a 3-lane road (right lane off-route) with objects around it."""
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    n_hist = 14
    n = n_hist + T
    t = np.arange(n) * DT
    v0 = draw(st.floats(0.0, 20.0))
    acc = draw(st.one_of(st.floats(-3.0, 2.0), st.floats(-6.0, 4.0)))
    yaw_rate = draw(st.one_of(st.floats(-0.15, 0.15), st.floats(-1.2, 1.2)))
    y0 = draw(st.floats(-1.5, 9.0))
    speed = np.maximum(v0 + acc * (t - t[n_hist]), 0.0)
    heading = yaw_rate * (t - t[n_hist]) + draw(st.floats(-0.1, 0.1))
    x = np.cumsum(speed * np.cos(heading)) * DT
    y = y0 + np.cumsum(speed * np.sin(heading)) * DT
    x -= x[n_hist]
    a_lon = np.gradient(speed, DT)
    full = EgoStates(
        x=x,
        y=y,
        heading=heading,
        v_lon=speed,
        a_lon=a_lon,
        a_lat=speed * yaw_rate,
        yaw_rate=np.full(n, yaw_rate),
    )
    ego, hist = full.slice(slice(n_hist, None)), full.slice(slice(None, n_hist))
    n_obj = draw(st.integers(0, 6))
    tt = np.arange(T) * DT
    cols = {k: [] for k in ("x", "y", "heading", "length", "width", "vx", "vy")}
    types = []
    for _ in range(n_obj):
        ox, oy = rng.uniform(-15, 60), rng.uniform(-2, 10)
        h = rng.choice([0.0, math.pi, rng.uniform(-math.pi, math.pi)])
        sp = rng.choice([0.0, rng.uniform(0, 20)])
        vx, vy = sp * math.cos(h), sp * math.sin(h)
        cols["x"].append(ox + vx * tt)
        cols["y"].append(oy + vy * tt)
        cols["heading"].append(np.full(T, h))
        cols["length"].append(np.full(T, rng.uniform(1.0, 6.0)))
        cols["width"].append(np.full(T, rng.uniform(0.8, 2.5)))
        cols["vx"].append(np.full(T, vx))
        cols["vy"].append(np.full(T, vy))
        types.append("static" if rng.random() < 0.2 else "vehicle")
    if n_obj:
        arrays = {k: np.stack(v, axis=1) for k, v in cols.items()}
        valid = rng.random((T, n_obj)) > 0.1
        objects = Objects(**arrays, valid=valid, ids=[f"o{i}" for i in range(n_obj)], types=types)
    else:
        objects = Objects.empty(T)
    red = np.zeros((T, 1), bool)
    red[rng.integers(0, T) :] = draw(st.booleans())
    map_ = dict(
        lanes=LANES,
        centerlines=CENTERLINES,
        lane_on_route=[True, True, False],
        route_centerline=[[-200, 0], [400, 0]],
        intersections=[INTERSECTION] if draw(st.booleans()) else [],
        connectors=[CONNECTOR],
        connector_on_route=[True],
    )
    partner = ego if draw(st.booleans()) else None
    reference = Reference(draw(st.floats(0.0, 80.0)), draw(st.sampled_from([0.0, 0.5, 1.0])))
    return ego, hist, objects, map_, red, partner, reference


def _rotate(xy, theta, tx, ty):
    xy = np.asarray(xy, float)
    c, s = math.cos(theta), math.sin(theta)
    return np.stack([c * xy[..., 0] - s * xy[..., 1] + tx, s * xy[..., 0] + c * xy[..., 1] + ty], axis=-1)


def _move_ego(e: EgoStates, theta, tx, ty) -> EgoStates:
    xy = _rotate(np.stack([e.x, e.y], axis=-1), theta, tx, ty)
    return EgoStates(
        x=xy[:, 0],
        y=xy[:, 1],
        heading=e.heading + theta,
        v_lon=e.v_lon,
        v_lat=e.v_lat,
        a_lon=e.a_lon,
        a_lat=e.a_lat,
        yaw_rate=e.yaw_rate,
        yaw_acc=e.yaw_acc,
    )


def _build(scene, theta=0.0, tx=0.0, ty=0.0):
    ego, hist, objects, map_, red, partner, reference = scene
    ego, hist = _move_ego(ego, theta, tx, ty), _move_ego(hist, theta, tx, ty)
    partner = None if partner is None else _move_ego(partner, theta, tx, ty)
    if len(objects):
        xy = _rotate(np.stack([objects.x, objects.y], axis=-1), theta, tx, ty)
        v = _rotate(np.stack([objects.vx, objects.vy], axis=-1), theta, 0.0, 0.0)
        objects = Objects(
            x=xy[..., 0],
            y=xy[..., 1],
            heading=objects.heading + theta,
            length=objects.length,
            width=objects.width,
            vx=v[..., 0],
            vy=v[..., 1],
            valid=objects.valid,
            ids=objects.ids,
            types=objects.types,
        )
    moved = {
        k: (
            [_rotate(p, theta, tx, ty) for p in v]
            if k in ("lanes", "centerlines", "intersections", "connectors")
            else _rotate(v, theta, tx, ty)
            if k == "route_centerline"
            else v
        )
        for k, v in map_.items()
    }
    inputs = FrameInputs(ego=ego, objects=objects, map=MapGeometry(**moved), red=red, history=hist)
    return inputs, partner, reference


def _values(scores):
    return np.array(list(scores.raw.as_dict().values()) + [scores.score])


@SETTINGS
@given(scenes(), st.floats(-math.pi, math.pi), st.floats(-500, 500), st.floats(-500, 500))
def test_rigid_motion_changes_no_score(scene, theta, tx, ty):
    """Away from exact edges: a corner exactly on the seam of two lanes is in neither (NAVSIM's strict test per
    polygon), a hair off it after rounding in a moved frame is in one, so such draws are left out."""
    inputs, partner, reference = _build(scene)
    corners = shapely.points(inputs.ego.corners().reshape(-1, 2))
    edges = shapely.boundary(inputs.map.geometry["drivable_polygons"])
    assume(shapely.distance(edges[:, None], corners[None, :]).min() > 1e-6)
    moved, moved_partner, _ = _build(scene, theta, tx, ty)
    a = score_frame(inputs, reference=reference, partner=partner)
    b = score_frame(moved, reference=reference, partner=moved_partner)
    discrete = [k for k in a.raw.as_dict() if k != "ego_progress"]
    for k in discrete:
        va, vb = getattr(a, k), getattr(b, k)
        assert (math.isnan(va) and math.isnan(vb)) or va == vb, (k, va, vb)
    assert abs(a.ego_progress - b.ego_progress) < 1e-9
    assert abs(a.score - b.score) < 1e-9


VALUE_SETS = {
    "no_at_fault_collisions": {0.0, 0.5, 1.0},
    "drivable_area_compliance": {0.0, 1.0},
    "driving_direction_compliance": {0.0, 0.5, 1.0},
    "traffic_light_compliance": {0.0, 1.0},
    "time_to_collision_within_bound": {0.0, 1.0},
    "lane_keeping": {0.0, 1.0},
    "history_comfort": {0.0, 1.0},
    "two_frame_extended_comfort": {0.0, 1.0},
}


@SETTINGS
@given(scenes())
def test_every_metric_stays_in_its_value_set(scene):
    inputs, partner, reference = _build(scene)
    s = score_frame(inputs, reference=reference, partner=partner)
    for name, allowed in VALUE_SETS.items():
        value = getattr(s, name)
        if name == "two_frame_extended_comfort" and partner is None:
            assert math.isnan(value)
        else:
            assert value in allowed, (name, value)
    assert 0.0 <= s.ego_progress <= 1.0
    assert 0.0 <= s.score <= 1.0 and 0.0 <= s.raw_score <= 1.0
    if s.raw.multiplicative == 0.0:
        assert s.score == 0.0


@SETTINGS
@given(scenes())
def test_agent_identical_to_human_gets_human_values(scene):
    inputs, partner, reference = _build(scene)
    s = score_frame(inputs, reference=reference, human=inputs, partner=partner)
    human, raw = s.human.as_dict(), s.raw.as_dict()
    # NAVSIM scores the human alone (EP normalised by itself) and without a past (HC 1): never 0 there
    assert human["ego_progress"] == 1.0 and human["history_comfort"] == 1.0
    for name, value in human.items():
        if name == "two_frame_extended_comfort":
            continue  # the human frame has no partner; EC is never filtered
        if name not in ("ego_progress", "history_comfort"):
            assert raw[name] == value, name
        expected_filtered = 1.0 if value == 0.0 else raw[name]
        assert getattr(s.filtered, name) == expected_filtered, name
    assert s.filtered.two_frame_extended_comfort == s.two_frame_extended_comfort or partner is None
    assert s.score >= s.raw_score


@st.composite
def boxes(draw):
    c = np.array([draw(st.floats(-10, 10)), draw(st.floats(-10, 10))])
    return c, draw(st.floats(-math.pi, math.pi)), draw(st.floats(0.2, 8.0)), draw(st.floats(0.2, 4.0))


@settings(max_examples=300, deadline=None)
@given(boxes(), boxes())
def test_separating_axis_prefilter_never_drops_a_contact(a, b):
    """The separating-axis test with its tolerance keeps every pair GEOS says intersects (touches included), and
    separates pairs clearly apart; boxes_intersect then gives exactly GEOS's answer."""
    ca = box_corners(a[0][None], np.array([a[1]]), np.array([a[2]]), np.array([a[3]]))[0]
    cb = box_corners(b[0][None], np.array([b[1]]), np.array([b[2]]), np.array([b[3]]))[0]
    pa, pb = shapely.Polygon(ca), shapely.Polygon(cb)
    if pa.intersects(pb):
        assert bool(convex_intersect(ca, cb, tolerance=1e-6))
    elif pa.distance(pb) > 1e-3:
        assert not bool(convex_intersect(ca, cb, tolerance=1e-6))
    assert bool(boxes_intersect(ca, cb)) == pa.intersects(pb)


@settings(max_examples=100, deadline=None)
@given(st.integers(-40, 40), st.integers(-40, 40), st.sampled_from([0.0, math.pi / 2, math.pi, -math.pi / 2]),
       st.integers(2, 20), st.integers(2, 10), st.sampled_from([0, 1, 2, 3]))
def test_boxes_touching_at_a_corner_on_a_grid_intersect(i, j, heading, length_q, width_q, corner):
    """Two boxes on a 0.25 m grid that share exactly one corner point count as intersecting (NAVSIM's GEOS
    query does), however the bounding-circle prefilter rounds."""
    from simdrive.metrics.context import FrameContext

    length, width = 0.25 * length_q, 0.25 * width_q
    ego = EgoStates(x=np.full(T, 0.25 * i), y=np.full(T, 0.25 * j), heading=np.full(T, heading), v_lon=np.ones(T),
                    length=4.0, width=2.0, rear_axle_to_center=1.5)
    touch = box_corners(ego.center[:1], ego.heading[:1], np.array([4.0]), np.array([2.0]))[0, corner]
    sign = np.sign(touch - ego.center[0])  # the object lies diagonally beyond that corner
    center = touch + sign * np.array([length, width]) / 2.0
    objects = Objects(*(np.full((T, 1), v) for v in (center[0], center[1], 0.0, length, width, 0.0, 0.0)),
                      valid=np.ones((T, 1), bool), ids=("o",), types=("vehicle",))
    world = MapGeometry(lanes=LANES, centerlines=CENTERLINES, lane_on_route=[True] * 3, route_centerline=[[-200, 0],
                                                                                                      [400, 0]])
    hits = FrameContext(FrameInputs(ego=ego, objects=objects, map=world)).collision_hits
    corners = ego.corners()[0]
    other = box_corners(center[None], np.zeros(1), np.array([length]), np.array([width]))[0]
    assume(shapely.Polygon(corners).intersects(shapely.Polygon(other)))  # rotated, the corners may round apart
    assert hits.all()


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(5, 90), st.integers(1, 3), st.sampled_from([0.05, 0.1, 0.2, 0.5]),
       st.sampled_from(["noise", "half_points", "constant_half_point", "ramp"]))
def test_comfort_filter_equals_scipys_savgol_filter_bit_for_bit(seed, n, rows, dt, kind):
    """The comfort filters give what scipy's savgol_filter gives on the same (batch, time) array, rounded to 8
    decimals, exactly (no tolerance: the rounding is where a bound is decided), also on signals built to sit on
    the rounding half-points, where the fast operator alone would round the other way."""
    from scipy.signal import savgol_filter

    rng = np.random.default_rng(seed)
    if kind == "noise":
        y = rng.normal(size=(rows, n)) * 3.0
    elif kind == "half_points":  # values k * 1e-8 + 5e-9: every one a half-point of the 8 decimals
        y = (rng.integers(-400_000_000, 400_000_000, size=(rows, n)) + 0.5) * 1e-8
    elif kind == "constant_half_point":
        y = np.full((rows, n), 2.3999999950000004)
    else:
        y = np.round(np.cumsum(rng.normal(size=(rows, n)), axis=-1), 2) + 0.000000005
    for window, order, deriv in ((8, 2, 0), (15, 2, 1), (5, 2, 1), (5, 3, 2), (5, 2, 2)):
        w = min(window, n)
        if order >= w:
            continue
        kwargs = {"deriv": deriv, "delta": dt} if deriv else {}
        expected = np.round(savgol_filter(y, window_length=w, polyorder=order, axis=-1, **kwargs), 8)
        assert np.array_equal(_filter(y, window, order, deriv, dt), expected)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), spread=st.floats(0.1, 60.0), bend=st.floats(-30.0, 30.0))
def test_lane_keeping_s_near_deviation_equals_the_full_distance_where_it_can_matter(seed, spread, bend):
    """The deviation is measured to the route's segments near the ego: bit for bit the distance to the whole line
    below EXACT_WITHIN_M, at least that beyond it, so no threshold below it (LK's 0.5 m) can tell the difference."""
    from simdrive.metrics.context import FrameContext
    from simdrive.metrics.lanes import EXACT_WITHIN_M, centerline_deviation

    rng = np.random.default_rng(seed)
    route = np.c_[np.linspace(-500, 500, 1001), bend * np.sin(np.linspace(0, 6, 1001))]
    x = np.sort(rng.uniform(-spread, spread, T))
    y = rng.normal(0, spread / 4, T)
    ego = EgoStates(x=x, y=y, heading=np.zeros(T), v_lon=np.zeros(T))
    world = MapGeometry(lanes=LANES, centerlines=CENTERLINES, lane_on_route=[True] * 3, route_centerline=route)
    ctx = FrameContext(FrameInputs(ego=ego, objects=Objects.empty(T), map=world))
    exact = shapely.distance(shapely.LineString(route), shapely.points(ctx.ego_center))
    measured = centerline_deviation(ctx)
    near = exact < EXACT_WITHIN_M
    np.testing.assert_array_equal(measured[near], exact[near])
    assert np.all(measured[~near] >= EXACT_WITHIN_M - 1e-9)
