"""Adapter from simdrive's world model: the human driver's own frame scores as a clean drive."""

from __future__ import annotations

import numpy as np
import pytest
from simdrive.metrics import FrameInputs, score_frame
from simdrive.metrics.adapter import (
    ego_from_states,
    map_from_world,
    objects_from_frames,
    red_from_signal_states,
)

world_mod = pytest.importorskip("simdrive.world")


@pytest.fixture(scope="module")
def human_frame():
    from simdrive.world.human import record_human

    world = world_mod.World.build("highway_sparse", 1000)
    snapshot = world.snapshot()
    log = record_human(world)
    start = log.index(0)
    ego = ego_from_states(log.ego[start : start + 41])
    history = ego_from_states(log.ego[start - 14 : start])
    first = 0 - log.first_step
    objects = objects_from_frames(log.objects[first : first + 41])
    geometry = map_from_world(snapshot.map, snapshot.route)
    red = red_from_signal_states(snapshot.map, [snapshot.map.signal_states] * 41)
    return FrameInputs(ego=ego, objects=objects, map=geometry, red=red, history=history)


def test_adapter_shapes(human_frame):
    assert len(human_frame.ego) == 41 and human_frame.objects.n_steps == 41
    assert len(human_frame.objects) > 0
    assert human_frame.map.lane_on_route.any()


def test_human_drive_is_compliant(human_frame):
    s = score_frame(human_frame)
    assert s.drivable_area_compliance == 1.0
    assert s.driving_direction_compliance == 1.0
    assert s.no_at_fault_collisions == 1.0
    assert s.progress_m > 5.0


def test_objects_union_and_validity():
    from types import SimpleNamespace

    def frame(ids, xs):
        n = len(ids)
        return SimpleNamespace(
            ids=np.array(ids),
            types=np.zeros(n, np.int8),
            center=np.c_[xs, np.zeros(n)],
            heading=np.zeros(n),
            length=np.full(n, 4.0),
            width=np.full(n, 2.0),
            velocity=np.zeros((n, 2)),
        )

    objects = objects_from_frames([frame([7], [1.0]), frame([7, 9], [2.0, 5.0]), frame([9], [6.0])])
    assert objects.ids == ("7", "9")
    assert objects.valid.tolist() == [[True, False], [True, True], [False, True]]
    assert objects.x[1].tolist() == [2.0, 5.0] and objects.types == ("vehicle", "vehicle")


def test_simulated_states_are_fed_to_comfort_as_navsim_records_them():
    from simdrive.metrics.adapter import simulated_ego

    n = 6
    rate = np.array([0.2, 0.25, 0.3, 0.3, 0.2, 0.1])
    args = (np.zeros(n), np.zeros(n), np.zeros(n), np.full(n, 10.0), np.zeros(n), np.ones(n), 10.0 * rate, rate)
    navsim = simulated_ego(*args)
    # the start state as NAVSIM builds it from the ego status (yaw rate 0), then its bicycle's records
    assert navsim.yaw_rate[0] == 0.0 and np.array_equal(navsim.yaw_rate[1:], rate[1:])
    assert navsim.a_lat[0] == 2.0 and not navsim.a_lat[1:].any()
    assert np.allclose(navsim.yaw_acc, [0.0, 2.5, 0.5, 0.0, -1.0, -1.0])
    physical = simulated_ego(*args, feed="physical")
    assert np.array_equal(physical.a_lat, 10.0 * rate) and np.allclose(physical.yaw_acc, np.gradient(rate, 0.1))
    with pytest.raises(ValueError, match="comfort feed"):
        simulated_ego(*args, feed="other")


def test_reference_centerline_is_the_lane_chain_from_the_starting_lane():
    """NAVSIM's PDM centerline: from the on-route lane under the rear axle with the smallest heading error."""
    from simdrive.metrics.adapter import cached_map_from_world, chain_centerline, reference_lanes, starting_lane

    world = world_mod.World.build("highway_sparse", 1000)
    snapshot = world.snapshot()
    lanes = {lane.id: lane for lane in snapshot.map.lanes}
    first = lanes[snapshot.route.lane_ids[0]]
    neighbour = lanes[first.left_neighbour or first.right_neighbour]
    pose = np.array([*neighbour.centerline[3], neighbour.direction[3]])
    assert starting_lane(snapshot.map, pose).id == neighbour.id
    chain = reference_lanes(snapshot.map, snapshot.route, neighbour)
    assert chain[0] is neighbour and all(lane.on_route for lane in chain)
    geometry = cached_map_from_world(snapshot.map, snapshot.route, pose)
    assert np.array_equal(np.asarray(geometry.geometry["route"].coords), chain_centerline(chain))
    on_route_start = np.array([*first.centerline[3], first.direction[3]])
    assert cached_map_from_world(snapshot.map, snapshot.route, on_route_start) is not geometry
