"""Two-way roads: the layout, oncoming traffic that never runs out, the slow leader, and DDC in the oncoming lane."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from simdrive import metrics
from simdrive.eval.adapter import frame_inputs
from simdrive.eval.execute import run_frame
from simdrive.types import EgoStates, ObjectStates, Rollout, Trajectory
from simdrive.world import World
from simdrive.world.human import record_human


@pytest.fixture(scope="module")
def world():
    return World.build("two_way", 2000, radius=100.0)


def test_one_lane_per_direction_and_only_the_own_lane_on_route(world):
    lanes = {lane.id: lane for lane in world.map.lanes}
    assert set(lanes) == {"w0:e0:0", "e1:w1:0"}
    own, oncoming = lanes["w0:e0:0"], lanes["e1:w1:0"]
    assert own.on_route and not oncoming.on_route
    np.testing.assert_allclose(own.direction, 0.0)
    np.testing.assert_allclose(np.abs(oncoming.direction), np.pi)
    np.testing.assert_allclose(oncoming.centerline[:, 1], 4.0)  # left of the ego's lane (y up)
    assert own.left_line == "striped"  # the centre line may be crossed to overtake
    assert shapely.contains_xy(world.map.drivable_area, [[100.0, 4.0], [100.0, 0.0]]).all()
    assert oncoming.successors == () and own.successors == ()  # no U-turns


def test_slow_leader_ahead_and_oncoming_traffic_keeps_coming(world):
    copy = world.copy()
    ego_x = copy.ego.position[0]
    ahead = [v for v in copy.road.vehicles if v.lane_index[:2] == ("w0", "e0") and v.position[0] > ego_x]
    leader = min(ahead, key=lambda v: v.position[0])
    assert 25.0 <= leader.position[0] - ego_x <= 50.0 and leader.target_speed <= 8.0
    seen = set()
    for step in range(160):
        copy.step()
        oncoming = [v for v in copy.road.vehicles if v.lane_index[:2] == ("e1", "w1")]
        if step >= 60:  # long after the vehicles spawned at the start have passed the ego
            assert any(v.position[0] > copy.ego.position[0] for v in oncoming), step
        seen |= {v.simdrive_id for v in oncoming}
    assert len(seen) >= 5 and len({v.simdrive_id for v in copy.road.vehicles}) == len(copy.road.vehicles)


def test_the_human_keeps_to_its_lane():
    for seed in (2000, 2001, 2002):
        start = World.build("two_way", seed, until_step=-5, radius=100.0)
        log = record_human(start)
        first = log.first_step
        rollout = Rollout(ego=log.states(first, first + len(log.objects)), objects=log.objects)
        inputs = frame_inputs(rollout, log.states(first - 15, first + 1), start.map, start.route)
        assert metrics.FrameContext(inputs).value("driving_direction_compliance") == 1.0


def _in_oncoming_lane(world, speed: float) -> metrics.FrameInputs:
    """41 states driving east at `speed` with the centre in the oncoming lane (y = 4)."""
    t = np.arange(41) * 0.1
    x = world.ego.state[0] + speed * t
    pose = np.c_[x, np.full(41, 4.0), np.zeros(41)]  # rear axle and centre both on y = 4 (heading east)
    ego = EgoStates(pose=pose, velocity=np.c_[np.full(41, speed), np.zeros(41)], acceleration=np.zeros((41, 2)),
                    yaw_rate=np.zeros(41), steering_angle=np.zeros(41), time=t)
    rollout = Rollout(ego=ego, objects=tuple(ObjectStates.empty() for _ in range(41)))
    return frame_inputs(rollout, world.history(), world.map, world.route)


@pytest.mark.parametrize("metres_per_second, expected", [(6.1, 0.0), (8.0, 0.0), (3.0, 0.5), (1.5, 1.0)])
def test_ddc_of_driving_in_the_oncoming_lane(world, metres_per_second, expected):
    """DDC: 6 m or more in the oncoming lane within 1 s -> 0; 3 m -> 0.5; under 2 m -> 1."""
    inputs = _in_oncoming_lane(world, metres_per_second)
    assert metrics.FrameContext(inputs).value("driving_direction_compliance") == expected


def test_a_plan_that_overtakes_in_the_oncoming_lane_fails_ddc(world):
    speed = world.ego.speed
    overtake = Trajectory(np.c_[np.arange(1, 9) * 0.5 * (speed + 2.0), np.minimum(np.arange(1, 9) * 2.0, 4.0),
                                np.zeros(8)])
    frame = run_frame(world, overtake)
    ctx = metrics.FrameContext(frame.inputs)
    assert ctx.value("driving_direction_compliance") == 0.0
    assert ctx.value("drivable_area_compliance") == 1.0  # the oncoming lane is road, only the wrong way
    keep = Trajectory(np.c_[np.arange(1, 9) * 0.5 * speed * 0.6, np.zeros(8), np.zeros(8)])
    assert metrics.FrameContext(run_frame(world, keep).inputs).value("driving_direction_compliance") == 1.0


def test_cut_in_vehicle_moves_into_the_ego_lane():
    """highway_hard: the scripted vehicle starts in the lane left of the ego, close ahead, and cuts in."""
    world = World.build("highway_hard", 2000, until_step=-5)
    cutter, start_step, target = world._cut_in
    assert cutter.lane_index[2] == 0 and target == ("0", "1", 1) and not cutter.enable_lane_change
    assert 0.0 < cutter.position[0] - world.ego.position[0] < 20.0
    while world.step_count < start_step + 40:
        world.step()
    assert cutter in world.road.vehicles and cutter.lane_index == target
