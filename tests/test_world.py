import subprocess
import sys

import numpy as np
import pytest
import shapely
from highway_env.envs import IntersectionEnv
from highway_env.vehicle.behavior import IDMVehicle
from simdrive.scenarios import family_names

from simdrive.frames import wrap_angle
from simdrive.types import HISTORY_STEPS, Command, ObjectType, Trajectory
from simdrive.world import World
from simdrive.world.geometry import lane_index
from simdrive.world.roads import isolated_vehicle_classes
from simdrive.world.traffic import HUMAN_DRIVER


@pytest.mark.parametrize("family", family_names())
def test_every_family_builds_with_history_at_t0(family):
    world = World.build(family, 7)
    snapshot = world.snapshot()
    assert snapshot.step == 0 and world.step_count == 0
    assert len(snapshot.ego) == HISTORY_STEPS + 1
    assert np.allclose(snapshot.ego.time, np.arange(-HISTORY_STEPS, 1) / 10)
    assert len(snapshot.objects) > 0
    assert len(set(snapshot.objects.ids.tolist())) == len(snapshot.objects)
    assert 0 not in snapshot.objects.ids  # the ego's id
    assert any(lane.on_route for lane in snapshot.map.lanes)
    corners = snapshot.ego.corners()[-1]
    assert shapely.contains_xy(snapshot.map.drivable_area, corners).all()


def test_snapshot_is_immutable():
    snapshot = World.build("highway_sparse", 1).snapshot()
    with pytest.raises(ValueError):
        snapshot.ego.pose[0, 0] = 1.0
    with pytest.raises(AttributeError):
        snapshot.step = 3


def test_lane_geometry_in_simdrive_frame():
    world = World.build("highway_sparse", 1)
    lane = world.map.lane("0:1:0")
    # lane 0 is the leftmost lane of highway-env's straight road (y_hw = 0): in simdrive, y = 0 with the
    # others to the right (negative y); its left boundary lies to its left
    assert np.allclose(lane.centerline[:, 1], 0.0)
    assert np.allclose(world.map.lane("0:1:1").centerline[:, 1], -4.0)
    assert np.allclose(lane.left_boundary[:, 1], 2.0) and np.allclose(lane.right_boundary[:, 1], -2.0)
    # highway-env draws a shared line once, as the left line of the lane to the right
    assert lane.left_line == "continuous_line" and lane.right_line == "none"
    assert world.map.lane("0:1:1").left_line == "striped"
    assert np.allclose(lane.direction, 0.0)


def test_object_ids_are_stable_and_motion_is_consistent():
    world = World.build("highway_dense", 3)
    before = world.objects()
    for _ in range(10):
        world.step()
    after = world.objects()
    common, i, j = np.intersect1d(before.ids, after.ids, return_indices=True)
    assert len(common) > 5
    moved = after.center[j] - before.center[i]
    predicted = (before.velocity[i] + after.velocity[j]) / 2 * 1.0
    assert np.median(np.linalg.norm(moved - predicted, axis=1)) < 1.0
    assert set(world.objects().types.tolist()) == {ObjectType.VEHICLE}
    merge = World.build("merge", 3).objects()
    assert ObjectType.STATIC in merge.types.tolist()  # the obstacle at the end of the merge lane


def _rollout_digest(family, seed):
    world = World.build(family, seed)
    world.execute(Trajectory(np.c_[np.arange(1, 9) * 10.0, np.zeros(8), np.zeros(8)]), 20)
    objects = world.objects()
    return np.concatenate([world.ego.state, objects.center.ravel(), objects.velocity.ravel()])


def test_same_seed_same_world_and_seeds_differ():
    assert np.array_equal(_rollout_digest("roundabout", 5), _rollout_digest("roundabout", 5))
    assert not np.array_equal(_rollout_digest("roundabout", 5)[:6], _rollout_digest("roundabout", 6)[:6])


def test_identical_rollouts_across_processes_and_hash_seeds():
    code = ("import numpy as np, hashlib; from tests.test_world import _rollout_digest as d; "
            "digest = np.concatenate([d('intersection', 2), d('highway_dense', 2)]); "
            "print(hashlib.sha256(digest.tobytes()).hexdigest())")
    outputs = []
    for hash_seed in ("0", "12345"):
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                              env={"PYTHONHASHSEED": hash_seed, "PATH": "/usr/bin:/bin"}, cwd=_root())
        outputs.append(done.stdout.strip())
    assert outputs[0] == outputs[1] and len(outputs[0]) == 64


def _root():
    from pathlib import Path

    return str(Path(__file__).resolve().parents[1])


def test_no_class_attribute_leak_between_scenarios():
    """Pitfall 2: intersection-v0 rewrites IDMVehicle's class attributes; our scenes must not."""
    names = ["DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "TIME_WANTED", "DELTA", "POLITENESS"]
    classes = {name: getattr(IDMVehicle, name) for name in names}
    first = _rollout_digest("highway_dense", 11)
    World.build("intersection", 1).execute(Trajectory(np.zeros((8, 3))), 10)
    with isolated_vehicle_classes():
        IntersectionEnv().reset(seed=0)  # stock highway-env leaks into the classes; the worlds must not care
        assert IDMVehicle.DISTANCE_WANTED == 7
        leaked = _rollout_digest("highway_dense", 11)
    assert IDMVehicle.DISTANCE_WANTED == classes["DISTANCE_WANTED"]  # and the context restored them
    after = _rollout_digest("highway_dense", 11)
    assert np.array_equal(first, after) and np.array_equal(first, leaked)
    for name in ("TIME_WANTED", "DELTA", "POLITENESS"):
        assert getattr(IDMVehicle, name) == classes[name]


def test_world_restores_class_attributes_changed_by_stock_envs():
    saved = IDMVehicle.DISTANCE_WANTED
    IntersectionEnv().reset(seed=0)  # leaves DISTANCE_WANTED 7, COMFORT_ACC_MAX 6, COMFORT_ACC_MIN -3
    leaked = IDMVehicle.DISTANCE_WANTED
    try:
        world = World.build("highway_sparse", 1)
        # every traffic vehicle carries the family's own drivers, whatever the classes say
        for vehicle in world.road.vehicles[1:]:
            assert 8.0 <= vehicle.DISTANCE_WANTED <= 12.0
        assert world.ego.DISTANCE_WANTED == 10.0 and world.ego.COMFORT_ACC_MAX == HUMAN_DRIVER["COMFORT_ACC_MAX"]
    finally:
        for name, value in {"DISTANCE_WANTED": saved, "COMFORT_ACC_MAX": 3.0, "COMFORT_ACC_MIN": -5.0}.items():
            setattr(IDMVehicle, name, value)
    assert leaked == 7  # what stock highway-env does (the reason for this test)


def test_no_reversing_in_tracked_or_human_mode():
    """Pitfall 4: highway-env lets vehicles reverse to -40 m/s; the ego never goes below zero."""
    world = World.build("highway_sparse", 2)
    backwards = Trajectory(np.c_[-np.arange(1, 9) * 5.0, np.zeros(8), np.zeros(8)])
    speeds = []
    for _ in range(8):
        world.execute(backwards, 5)
        speeds.append(world.ego.speed)
    assert min(speeds) >= 0.0 and speeds[-1] < 0.5
    assert np.all(world.ego_record.states().speed >= 0.0)
    # human mode: a stopped car right ahead makes IDM brake hard, never into reverse
    human = World.build("highway_sparse", 2)
    leader = human.road.vehicles[1]
    lane = human.road.network.get_lane(human.ego.lane_index)
    s, _ = lane.local_coordinates(human.ego.position)
    leader.position = lane.position(s + 12.0, 0)
    leader.heading = lane.heading_at(s + 12.0)
    leader.speed = 0.0
    leader.enable_lane_change = False
    leader.target_speed = 0.0
    human.ego.enable_lane_change = False
    for _ in range(40):
        human.step()
    assert np.all(human.ego_record.states().speed >= 0.0)


def test_steps_are_integers_and_times_exact():
    """Pitfall 5: env.time accumulates floats; simdrive counts steps."""
    world = World.build("highway_sparse", 2)
    for _ in range(123):
        world.step()
    assert world.step_count == 123 and isinstance(world.step_count, int)
    assert world.snapshot().time == 123 * 0.1
    assert world.snapshot().ego.time[-1] == 12.3


def test_tracked_ego_follows_a_lane_keeping_plan():
    world = World.build("highway_sparse", 4)
    speed = world.ego.speed
    plan = Trajectory(np.c_[np.arange(1, 9) * 0.5 * speed, np.zeros(8), np.zeros(8)])
    start = world.ego.state.copy()
    world.execute(plan, 40)
    travelled = world.ego.state[:2] - start[:2]
    assert abs(np.hypot(*travelled) - 4.0 * speed) < 0.5
    assert abs(wrap_angle(world.ego.state[2] - start[2])) < 0.01


@pytest.mark.parametrize("goal, command", [("o1", Command.LEFT), ("o2", Command.STRAIGHT), ("o3", Command.RIGHT)])
def test_navigation_command_at_the_intersection(goal, command):
    seed = next(s for s in range(50) if World.build("intersection", s).route.lane_ids[-1].split(":")[1] == goal)
    world = World.build("intersection", seed)
    seen = set()
    for _ in range(120):
        seen.add(world.command())
        world.step()
    assert command in seen
    assert ({Command.LEFT, Command.RIGHT} - {command}).isdisjoint(seen)


def test_highway_command_is_straight_even_while_changing_lanes():
    world = World.build("highway_dense", 1000)
    commands = set()
    lanes = set()
    while not world.done:
        commands.add(world.command())
        lanes.add(lane_index(world.current_lane_id())[2])
        world.step()
    assert commands <= {Command.STRAIGHT, Command.UNKNOWN} and Command.STRAIGHT in commands


@pytest.mark.parametrize("family", ["merge", "roundabout"])
def test_continuous_plans_work_on_merge_and_roundabout(family):
    """Pitfall 1: highway-env's merge and roundabout envs raise with continuous actions (their rewards
    compare an array with a list); simdrive never uses their rewards."""
    world = World.build(family, 3)
    speed = world.ego.speed
    world.execute(Trajectory(np.c_[np.arange(1, 9) * 0.5 * speed, np.zeros(8), np.zeros(8)]), 10)
    assert world.step_count == 10 and world.ego.tracking


@pytest.mark.parametrize("steps", [0, 2.5, True])
def test_replanning_interval_is_a_whole_number_of_steps(steps):
    """Pitfall 7: simulated time must not drift; the env refuses fractional intervals."""
    from simdrive.env import SimDriveEnv

    with pytest.raises(ValueError, match="whole number"):
        SimDriveEnv(scene="highway_sparse-001000", replan_steps=steps)


def _place_on(world, lane_index_hw, s, speed=8.0):
    vehicle = world.road.vehicles[1]
    lane = world.road.network.get_lane(lane_index_hw)
    vehicle.position = lane.position(s, 0)
    vehicle.heading = lane.heading_at(s)
    vehicle.speed = vehicle.target_speed = speed
    vehicle.lane_index = vehicle.target_lane_index = lane_index_hw
    vehicle.route = [lane_index_hw]
    return vehicle


def test_traffic_leaves_at_intersection_exits_instead_of_turning_back():
    """Pitfall 9: intersection exit nodes double as entry nodes, so highway-env turns vehicles back."""
    world = World.build("intersection", 1)
    exit_lane = ("il1", "o1", 0)
    vehicle = _place_on(world, exit_lane, world.road.network.get_lane(exit_lane).length - 10.0)
    for _ in range(15):
        world.step()
        assert vehicle not in world.road.vehicles or vehicle.lane_index[:2] == exit_lane[:2]
    assert vehicle not in world.road.vehicles


def test_traffic_leaves_at_roundabout_exits():
    """Pitfall 9: roundabout-v0 never removes vehicles that drive off the end of exit lanes."""
    world = World.build("roundabout", 1)
    exit_lane = ("nxs", "nxr", 0)
    vehicle = _place_on(world, exit_lane, world.road.network.get_lane(exit_lane).length - 3.0, speed=10.0)
    for _ in range(40):
        world.step()
    assert vehicle not in world.road.vehicles
    assert world.ego in world.road.vehicles


def test_warm_up_can_stop_at_the_prev_frame():
    prev = World.build("merge", 4, until_step=-5)
    orig = World.build("merge", 4)
    assert prev.step_count == -5 and len(prev.history()) == HISTORY_STEPS + 1
    for _ in range(5):
        prev.step()
    assert np.array_equal(prev.ego.state, orig.ego.state)
    assert np.array_equal(prev.objects().center, orig.objects().center)


def test_rollout_records_41_states_of_ego_and_objects():
    world = World.build("highway_sparse", 6)
    speed = world.ego.speed
    rollout = world.rollout(Trajectory(np.c_[np.arange(1, 9) * 0.5 * speed, np.zeros(8), np.zeros(8)]))
    assert len(rollout.ego) == 41 and len(rollout.objects) == 41
    assert np.allclose(rollout.ego.time, np.arange(41) / 10)
    assert world.step_count == 40


def test_placed_ego_keeps_a_rigidly_moved_history_and_drives_from_there():
    world = World.build("highway_sparse", 6)
    before = world.history()
    pose = world.ego.state[:3] + np.array([5.0, -4.0, 0.0])
    world.place_ego(pose, speed=20.0, acceleration=0.5)
    after = world.history()
    assert np.allclose(after.pose[-1], pose) and after.speed[-1] == 20.0
    shift = after.pose[:, :2] - before.pose[:, :2]
    assert np.allclose(shift, [5.0, -4.0])  # a pure translation here: heading unchanged
    assert world.current_lane_id() == "0:1:2"
    with pytest.raises(RuntimeError, match="set_plan"):
        world.step()
    world.execute(Trajectory(np.c_[np.arange(1, 9) * 10.0, np.zeros(8), np.zeros(8)]), 10)
    assert world.ego.state[0] > pose[0] + 15.0


def test_lane_graph_successors_and_neighbours():
    world = World.build("exit", 1)
    assert world.map.lane("0:1:2").successors == ("1:2:2",)
    assert world.map.lane("1:2:3").successors == ("2:exit:0",)  # the auxiliary lane leads to the exit only
    assert world.map.lane("1:2:2").successors == ("2:3:2",)
    assert world.map.lane("1:2:0").left_neighbour is None and world.map.lane("1:2:0").right_neighbour == "1:2:1"
    assert world.map.lane("1:2:3").right_neighbour is None
    ring = World.build("roundabout", 1).map
    assert set(ring.lane("se:ex:1").successors) == {"ex:ee:1", "ex:exs:0"}  # across the 5.6 m junction gap
    assert ring.lane("se:ex:0").successors == ("ex:ee:0",)  # the inner ring lane does not exit sideways
    merge = World.build("merge", 1).map
    assert merge.lane("b:c:2").successors == ()  # the merge lane ends (at highway-env's obstacle)
    crossing = World.build("intersection", 1).map
    assert set(crossing.lane("o0:ir0:0").successors) == {"ir0:il1:0", "ir0:il2:0", "ir0:il3:0"}
    assert crossing.lane("il3:o3:0").successors == ()  # highway-env's U-turn back into o3:ir3 is no successor
