"""The fast traffic engine gives stock highway-env's trajectories, bit for bit.

The grid test steps every shipped family x 20 seeds x 200 steps (20 s, past `end_step`; the ego stays in
human mode) with both engines and compares every vehicle's and object's state after every step with `==`
on the floats. The unit tests check the pieces against the stock functions they replace, on random and
hand-built configurations: lane coordinates and closest lanes, neighbour search (ties, obstacles, the ego in
tracked mode), the collision broad phase and the right-of-way conflict search.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from highway_env.road.lane import StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Obstacle
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from simdrive.scenarios import family_names, load_family

from simdrive.types import Trajectory
from simdrive.world import World
from simdrive.world.fast_traffic import (
    FastIDMVehicle,
    FastRegulatedRoad,
    FastRoad,
    handle_collisions,
    lane_coordinates,
    lane_distances_with_heading,
    straight_lane_distances,
    sweep_pairs,
    update_lanes,
)
from simdrive.world.roads import build_layout
from simdrive.world.traffic import DEFAULT_ENGINE, ENGINES

SEEDS = range(20)
STEPS = 200
HYPOTHESIS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def state(road) -> list:
    """Everything that must agree: who exists, in which order, and their exact states."""
    rows = []
    for v in road.vehicles:
        rows.append((getattr(v, "simdrive_id", None), type(v).__name__.replace("Fast", ""), v.position.tobytes(),
                     float(v.heading), float(v.speed), v.lane_index, getattr(v, "target_lane_index", None),
                     bool(v.crashed), float(v.action["steering"]), float(v.action["acceleration"]),
                     getattr(v, "is_yielding", False), getattr(v, "target_speed", None)))
    for o in road.objects:
        rows.append((getattr(o, "simdrive_id", None), o.position.tobytes(), bool(o.crashed), bool(o.hit)))
    return rows


def test_fast_engine_is_registered_and_default():
    assert ENGINES["fast"].road_class is FastRoad and ENGINES["fast"].vehicle_class is FastIDMVehicle
    assert ENGINES["fast"].regulated_road_class is FastRegulatedRoad
    assert DEFAULT_ENGINE == "fast"


@pytest.mark.parametrize("family", family_names())
def test_same_trajectories_as_stock_every_step(family):
    """20 seeds x 200 steps per family: bit-identical states (no tolerance)."""
    compared = 0
    for seed in SEEDS:
        stock, fast = World.build(family, seed, traffic="stock"), World.build(family, seed, traffic="fast")
        assert isinstance(fast.road, (FastRoad, FastRegulatedRoad)) and not isinstance(stock.road, FastRoad)
        assert state(stock.road) == state(fast.road), (family, seed, "after build and warm-up")
        for step in range(STEPS):
            stock.step()
            fast.step()
            assert state(stock.road) == state(fast.road), (family, seed, step)
            compared += 1
    assert compared == len(SEEDS) * STEPS


def test_tracked_ego_same_as_stock():
    """The ego driven by the LQR tracker (not IDM) is a neighbour and a collider like any vehicle."""
    for family in ("highway_dense", "merge"):
        for seed in range(3):
            worlds = [World.build(family, seed, traffic=engine) for engine in ("stock", "fast")]
            speed = worlds[0].ego.speed
            for k in range(40):
                if k % 5 == 0:  # replan now and then, veering to the side to meet traffic
                    lateral = (-1) ** k * 0.4 * np.arange(1, 9) ** 1.5
                    plan = Trajectory(np.c_[np.arange(1, 9) * 0.5 * speed, lateral, np.zeros(8)])
                    for world in worlds:
                        world.set_plan(plan)
                for world in worlds:
                    world.step()
                assert worlds[0].ego.tracking and worlds[1].ego.tracking
                assert state(worlds[0].road) == state(worlds[1].road), (family, seed, k)
            fast = worlds[1].road
            for v in fast.vehicles:  # everyone's neighbours, the tracked ego's included, as stock finds them
                for lane_index in {v.lane_index, *fast.network.side_lanes(v.lane_index)}:
                    assert fast.neighbour_vehicles(v, lane_index) == Road.neighbour_vehicles(fast, v, lane_index)


# -- lane geometry --------------------------------------------------------------------------------
NETWORKS = {family: build_layout(load_family(family).road, load_family(family).road_params).network
            for family in family_names()}


def all_lanes():
    return [(family, lane) for family, network in NETWORKS.items() for lane in network.lanes_list()]


def _points_near(lane, rng, count):
    s = rng.uniform(-20, lane.length + 20, count)
    r = rng.uniform(-8, 8, count)
    return np.array([lane.position(a, b) for a, b in zip(s, r, strict=True)]) + rng.normal(0, 1e-3, (count, 2))


def test_vectorised_lane_coordinates_are_stock_bits():
    rng = np.random.default_rng(0)
    for _family, lane in all_lanes():
        points = np.concatenate([_points_near(lane, rng, 60), rng.uniform(-300, 900, (20, 2))])
        s, r = lane_coordinates(lane, points)
        for p, a, b in zip(points, s.tolist(), r.tolist(), strict=True):
            assert (a, b) == tuple(float(x) for x in lane.local_coordinates(p))
        headings = rng.uniform(-7, 7, len(points))
        distances = lane_distances_with_heading(lane, points, headings)
        for p, h, d in zip(points, headings.tolist(), distances.tolist(), strict=True):
            assert d == float(lane.distance_with_heading(p, h))


def test_batched_closest_lane_is_stock():
    rng = np.random.default_rng(1)
    for family, network in NETWORKS.items():
        road = FastRoad(network=network, np_random=np.random.default_rng(0))
        vehicles = []
        for lane in network.lanes_list():
            for p in _points_near(lane, rng, 8):
                vehicles.append(IDMVehicle(road, p, heading=float(rng.uniform(-4, 4)), speed=5.0))
        vehicles[0].heading = lane.heading_at(0.0)  # an exact heading match
        update_lanes([road], [vehicles])
        for v in vehicles:
            assert v.lane_index == network.get_closest_lane_index(v.position, v.heading), family
            assert v.lane is network.get_lane(v.lane_index)


def test_stacked_straight_lane_distances_are_stock_bits():
    rng = np.random.default_rng(2)
    for family, network in NETWORKS.items():
        lanes = [lane for lane in network.lanes_list() if type(lane) is StraightLane]
        if not lanes:
            continue
        points = np.concatenate([_points_near(lane, rng, 20) for lane in lanes]).reshape(-1, 2)
        headings = rng.uniform(-4, 4, len(points))
        got = straight_lane_distances(points, headings, np.array([lane.start for lane in lanes]),
                                      np.array([lane.direction for lane in lanes]),
                                      np.array([lane.direction_lateral for lane in lanes]),
                                      np.array([lane.heading for lane in lanes]),
                                      np.array([lane.length for lane in lanes]))
        expected = np.array([[lane.distance_with_heading(p, h) for p, h in zip(points, headings, strict=True)]
                             for lane in lanes])
        assert got.tobytes() == expected.tobytes(), family


def test_numpy_arrays_give_scalar_bits():
    """What the batched paths rely on: numpy's ufunc loops give a contiguous array's elements the bits they
    give each 0-d call, `np.vecdot` is `np.dot`'s dot on 2-vectors, and `np.power(x, 2)` is `x * x`."""
    rng = np.random.default_rng(5)
    cases = [(np.arcsin, rng.uniform(-1, 1, 4000)), (np.tan, rng.uniform(-1.6, 1.6, 4000)),
             (np.arctan, rng.uniform(-40, 40, 4000)), (np.cos, rng.uniform(-10, 10, 4000)),
             (np.sin, rng.uniform(-10, 10, 4000)), (lambda x: np.power(x, 4.0), rng.uniform(0, 3, 4000)),
             (lambda x: np.power(x, 3.0), rng.uniform(0, 3, 4000))]
    for function, values in cases:
        assert function(values).tobytes() == np.array([function(x) for x in values.tolist()]).tobytes()
    values = rng.uniform(-50, 50, 4000)
    assert all(np.power(x, 2) == x * x for x in values.tolist())
    a, b = rng.normal(size=(2000, 2)) * 30, rng.normal(size=(2000, 2))
    assert np.vecdot(a, b).tobytes() == np.array([np.dot(x, y) for x, y in zip(a, b, strict=True)]).tobytes()


# -- neighbour search -----------------------------------------------------------------------------
def _crowd(road_class, family, rng, count, duplicates=True):
    """Vehicles scattered over a family's lanes, some on exactly the same spot (ties), some between lanes."""
    network = NETWORKS[family]
    road = road_class(network=network, np_random=np.random.default_rng(0))
    lanes = network.lanes_list()
    for _ in range(count):
        lane = lanes[rng.integers(len(lanes))]
        s = float(rng.uniform(-6, lane.length + 6))
        r = float(rng.choice([0.0, rng.uniform(-3.5, 3.5)]))
        position = lane.position(s, r)
        if duplicates and road.vehicles and rng.random() < 0.2:
            position = road.vehicles[rng.integers(len(road.vehicles))].position.copy()
        vehicle = FastIDMVehicle(road, position, heading=lane.heading_at(s), speed=float(rng.uniform(0, 25)))
        road.vehicles.append(vehicle)
    if family == "merge":
        road.objects.append(Obstacle(road, network.get_lane(("j", "k", 0)).position(120.0, 0.0)))
    for _ in range(3 if duplicates else 0):  # static obstacles sitting on lanes, and in a tie with a vehicle
        road.objects.append(Obstacle(road, road.vehicles[rng.integers(len(road.vehicles))].position.copy()))
    return road


@HYPOTHESIS
@given(seed=st.integers(0, 2**32 - 1), family=st.sampled_from(sorted(NETWORKS)), count=st.integers(1, 40))
def test_neighbours_match_stock_on_random_crowds(seed, family, count):
    rng = np.random.default_rng(seed)
    road = _crowd(FastRoad, family, rng, count)
    lane_indexes = list(road.network.lanes_dict())
    for v in road.vehicles:
        for lane_index in [None, v.lane_index, *[lane_indexes[k] for k in rng.integers(len(lane_indexes), size=3)]]:
            expected = Road.neighbour_vehicles(road, v, lane_index)
            assert road.neighbour_vehicles(v, lane_index) == expected  # one-shot index
            road._frame = None


def test_neighbours_hand_built_ties_and_order():
    """Front: the last in list order among equal s; rear: the first; the vehicle itself is never its neighbour."""
    network = NETWORKS["highway_dense"]
    road = FastRoad(network=network, np_random=np.random.default_rng(0))
    lane = network.get_lane(("0", "1", 1))
    make = lambda s, r=0.0: FastIDMVehicle(road, lane.position(s, r), heading=0.0, speed=20.0)  # noqa: E731
    me = make(100.0)
    front_a, front_b = make(120.0), make(120.0, 0.5)  # same s, in a tie
    rear_a, rear_b = make(90.0, -0.5), make(90.0)
    level = make(100.0, 2.9)  # same s as `me`, within the margin of the lane: counts as in front
    far_side = make(105.0, 3.1)  # beyond width / 2 + 1 m: not on this lane
    road.vehicles = [front_a, rear_a, me, front_b, rear_b, far_side]
    for lane_index in [("0", "1", 1), ("0", "1", 0), ("0", "1", 2)]:
        assert road.neighbour_vehicles(me, lane_index) == Road.neighbour_vehicles(road, me, lane_index)
    assert road.neighbour_vehicles(me, ("0", "1", 1)) == (front_b, rear_a)
    road.vehicles.append(level)
    assert road.neighbour_vehicles(me, ("0", "1", 1)) == (level, rear_a)
    assert road.neighbour_vehicles(me, ("0", "1", 1)) == Road.neighbour_vehicles(road, me, ("0", "1", 1))
    twin = make(100.0)  # exactly the same position as `me`
    road.vehicles.insert(0, twin)
    assert road.neighbour_vehicles(me, ("0", "1", 1)) == Road.neighbour_vehicles(road, me, ("0", "1", 1))
    assert road.neighbour_vehicles(twin, ("0", "1", 1)) == Road.neighbour_vehicles(road, twin, ("0", "1", 1))
    obstacle = Obstacle(road, lane.position(110.0, 0.0))
    road.objects.append(obstacle)
    assert road.neighbour_vehicles(me, ("0", "1", 1)) == Road.neighbour_vehicles(road, me, ("0", "1", 1))
    road.vehicles = [me, front_a, rear_a]
    assert road.neighbour_vehicles(me, ("0", "1", 1)) == (obstacle, rear_a)


def test_merge_obstacle_is_a_neighbour_in_world():
    world = World.build("merge", 2, traffic="fast")
    obstacle = world.road.objects[0]
    probe = FastIDMVehicle(world.road, obstacle.position - [30.0, 0.0], heading=0.0, speed=10.0)
    assert world.road.neighbour_vehicles(probe, obstacle.lane_index)[0] is obstacle
    assert world.road.neighbour_vehicles(probe) == Road.neighbour_vehicles(world.road, probe)


@HYPOTHESIS
@given(seed=st.integers(0, 2**32 - 1), family=st.sampled_from(sorted(NETWORKS)), count=st.integers(1, 40))
def test_batched_decisions_match_stock_act(seed, family, count):
    """`FastRoad.act` (lanes decided in order, then steering and IDM for all at once) gives every vehicle the
    action and target lane that stock's `Road.act` (each vehicle's `IDMVehicle.act` in turn) gives."""
    rng = np.random.default_rng(seed)
    road = _crowd(FastRoad, family, rng, count)
    lane_indexes = list(road.network.lanes_dict())
    for v in road.vehicles:
        v.timer = float(rng.choice([0.0, 0.05, 1.0, 2.0]))  # MOBIL runs when the timer says so
        v.target_speed = float(rng.choice([0.0, rng.uniform(0, 35)]))
        v.TIME_WANTED, v.DISTANCE_WANTED = float(rng.uniform(0.5, 2.5)), float(rng.uniform(2, 12))
        v.COMFORT_ACC_MAX, v.DELTA = float(rng.uniform(1, 4)), float(rng.choice([4.0, 3.0]))
        if rng.random() < 0.3:
            v.target_lane_index = lane_indexes[rng.integers(len(lane_indexes))]
        if rng.random() < 0.05:
            v.crashed = True
    stock = copy.deepcopy(road)
    Road.act(stock)  # every vehicle's act in list order; no frame: the stock code paths
    road.act()
    assert [(v.target_lane_index, float(v.action["steering"]), float(v.action["acceleration"]), v.timer)
            for v in road.vehicles] == [(v.target_lane_index, float(v.action["steering"]),
                                         float(v.action["acceleration"]), v.timer) for v in stock.vehicles]


# -- collisions -----------------------------------------------------------------------------------
def _collision_state(road):
    return [(bool(o.crashed), bool(getattr(o, "hit", False)),
             None if o.impact is None else np.asarray(o.impact).tobytes()) for o in road.vehicles + road.objects]


@HYPOTHESIS
@given(seed=st.integers(0, 2**32 - 1), count=st.integers(2, 60), spread=st.floats(8.0, 120.0))
def test_collision_broad_phase_matches_all_pairs(seed, count, spread):
    rng = np.random.default_rng(seed)
    network = NETWORKS["merge"]
    road = FastRoad(network=network, np_random=np.random.default_rng(0))
    centre = network.get_lane(("b", "c", 0)).position(50.0, 0.0)
    for _ in range(count):
        position = centre + rng.uniform(-spread, spread, 2) * [1.0, 0.15]
        vehicle = FastIDMVehicle(road, position, heading=float(rng.normal(0, 0.6)),
                                 speed=float(rng.uniform(-5, 35)))
        road.vehicles.append(vehicle)
    for _ in range(rng.integers(0, 4)):
        road.objects.append(Obstacle(road, centre + rng.uniform(-spread, spread, 2) * [1.0, 0.15]))
    stock = copy.deepcopy(road)
    for i, vehicle in enumerate(stock.vehicles):
        for other in stock.vehicles[i + 1:]:
            vehicle.handle_collisions(other, 0.1)
        for other in stock.objects:
            vehicle.handle_collisions(other, 0.1)
    handle_collisions([road], 0.1)
    assert _collision_state(road) == _collision_state(stock)


def test_sweep_pairs_finds_every_close_pair():
    rng = np.random.default_rng(3)
    for _ in range(30):
        points = rng.uniform(-50, 50, (80, 2))
        reach = rng.uniform(0.5, 8.0, 80)
        i, j = sweep_pairs(points, reach)
        found = set(zip(i.tolist(), j.tolist(), strict=True))
        bound = reach[:, None] + reach[None, :]
        gap = np.abs(points[:, None, :] - points[None, :, :])
        close = (gap[..., 0] <= bound) & (gap[..., 1] <= bound)
        assert found == {(a, b) for a, b in zip(*np.nonzero(close), strict=True) if a < b}


def test_crashes_hand_built():
    """Overlapping, about-to-overlap and far-apart vehicles, and a vehicle driving into an obstacle."""
    network = NETWORKS["merge"]
    for road_class in (FastRoad, Road):
        road = road_class(network=network, np_random=np.random.default_rng(0))
        lane = network.get_lane(("b", "c", 0))
        road.vehicles = [FastIDMVehicle(road, lane.position(s, r), heading=0.0, speed=v)
                         for s, r, v in [(10, 0, 20), (13, 0.5, 10), (40, 0, 30), (60, 0, 0), (80, 0, 25)]]
        road.objects = [Obstacle(road, lane.position(83.2, 0.0))]
        road.step(0.1)
        if road_class is FastRoad:
            fast = _collision_state(road)
        else:
            assert _collision_state(road) == fast
    assert [row[0] for row in fast] == [True, True, False, False, True, True]


# -- right of way ---------------------------------------------------------------------------------
@HYPOTHESIS
@given(seed=st.integers(0, 2**32 - 1), count=st.integers(2, 30))
def test_right_of_way_matches_stock(seed, count):
    rng = np.random.default_rng(seed)
    road = _crowd(FastRegulatedRoad, "intersection", rng, count, duplicates=False)
    for v in road.vehicles:
        v.plan_route_to(str(rng.choice(["o0", "o1", "o2", "o3"])))
    stock = copy.deepcopy(road)
    RegulatedRoad.enforce_road_rules(stock)
    road.enforce_road_rules()
    assert state(road) == state(stock)
    assert [getattr(v, "is_yielding", False) for v in road.vehicles] == \
           [getattr(v, "is_yielding", False) for v in stock.vehicles]


def test_bench_traffic_json(capsys):
    import json

    from simdrive.bench import traffic_main

    assert traffic_main(["--vehicles", "8", "--seconds", "0.5", "--seeds", "1", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["speedup"] > 0 and payload["results"][0]["vehicles"] >= 2
    assert payload["stock_fps"] > 0 and payload["fast_fps"] > 0
