"""The batched world: many worlds stepped as one give each world the states of stepping it alone, bit for bit."""

import numpy as np
import pytest
from simdrive.scenarios import family_names

from simdrive.types import Trajectory
from simdrive.world import World, batch
from simdrive.world.fast_traffic import LaneTable, circular_lane_distances
from simdrive.world.world import export_objects

STEPS = 60


def _vehicles(world: World) -> list[tuple]:
    return [(v.simdrive_id, *v.position.tolist(), v.heading, v.speed, v.lane_index,
             getattr(v, "target_lane_index", None), v.crashed,
             tuple(sorted((k, float(a)) for k, a in getattr(v, "action", {}).items()))) for v in world.road.vehicles]


def _state(world: World) -> tuple:
    objects = world.objects()
    return (world.step_count, _vehicles(world), np.array(world.ego_record.rows).tobytes(),
            tuple(getattr(objects, name).tobytes() for name in objects._dtypes), world.signal_states(),
            tuple((step, o.center.tobytes()) for step, o, _ in world.past()), world.rng.bit_generator.state["state"])


def _straight(world: World, metres_per_second: float | None = None) -> Trajectory:
    """A plan along the ego's heading at its speed (or another): enough to make the egos differ."""
    speed = world.ego.state[3] if metres_per_second is None else metres_per_second
    t = np.arange(1, 9) * 0.5
    return Trajectory(np.stack([speed * t, 0.2 * t, 0.01 * t], axis=1))


def _worlds() -> list[World]:
    """Every family's world, some at two times, tracked egos with different plans, one human-driven ego, one world
    on the stock engine: the mix a batch must keep apart."""
    worlds = []
    for k, family in enumerate(family_names()):
        world = World.build(family, 1000 + k, radius=100.0)
        later = world.copy()
        for _ in range(7):
            later.step()
        placed = world.copy()
        pose = placed.ego.state[:3] + np.array([0.0, 0.5, 0.02])
        placed.place_ego(pose, float(world.ego.state[3]) + 2.0)
        for w, speed in ((world, None), (later, 0.0), (placed, None)):
            w.set_plan(_straight(w, speed))
        worlds += [world, later, placed]
    worlds.append(World.build(family_names()[0], 7))  # its ego drives as the human
    stock = World.build(family_names()[1], 8, traffic="stock")
    stock.set_plan(_straight(stock))
    worlds.append(stock)
    return worlds


def test_a_batch_steps_every_world_as_it_steps_alone():
    together = _worlds()
    alone = [w.copy() for w in together]
    for _ in range(STEPS):
        batch.step(together)
        for world in alone:
            world.step()
        for a, b in zip(together, alone, strict=True):
            assert _state(a) == _state(b), a.family.name


def test_batched_rollouts_are_the_rollouts_of_each_world():
    together = _worlds()[:9]
    alone = [w.copy() for w in together]
    plans = [_straight(w) for w in together]
    rollouts = batch.rollouts(together, plans, 40)
    for world, plan, rollout in zip(alone, plans, rollouts, strict=True):
        expected = world.rollout(plan, 40)
        assert len(rollout.objects) == len(expected.objects) == 41
        for name in ("pose", "velocity", "acceleration", "yaw_rate", "steering_angle", "time"):
            assert np.array_equal(getattr(rollout.ego, name), getattr(expected.ego, name)), name
        for got, want in zip(rollout.objects, expected.objects, strict=True):
            for name in got._dtypes:
                assert np.array_equal(getattr(got, name), getattr(want, name)), name
        assert rollout.signal_states == expected.signal_states


def test_a_batch_refuses_the_same_world_twice():
    world = World.build(family_names()[0], 1)
    with pytest.raises(ValueError, match="same world twice"):
        batch.step([world, world])


def test_objects_of_many_worlds_in_one_pass_are_each_worlds_own():
    worlds = _worlds()
    for world, objects in zip(worlds, export_objects(worlds), strict=True):
        alone = export_objects([world])[0]
        for name in objects._dtypes:
            assert np.array_equal(getattr(objects, name), getattr(alone, name))
            assert not getattr(objects, name).flags.writeable


def test_roads_share_a_lane_table_key_exactly_when_their_layouts_are_equal():
    keys, layouts = {}, {}
    for family in family_names():
        world = World.build(family, 3)
        key = LaneTable.of(world.road.network).key
        assert LaneTable.of(world.copy().road.network).key == key
        keys[family] = key
        layouts[family] = repr((world.family.road, world.family.road_params))
    for a in keys:
        for b in keys:
            assert (keys[a] == keys[b]) == (layouts[a] == layouts[b]), (a, b)


def test_stacked_circular_lane_distances_are_each_lanes_own_bits():
    rng = np.random.default_rng(4)
    for family in family_names():
        table = LaneTable.of(World.build(family, 2).road.network)
        if not len(table.circular):
            continue
        points = rng.uniform(-80, 80, (40, 2))
        headings = rng.uniform(-4, 4, 40)
        stacked = circular_lane_distances(points, headings, *table.circular_parameters)
        for row, k in enumerate(table.circular):
            lane = table.lanes[k]
            for p, h, d in zip(points, headings.tolist(), stacked[row].tolist(), strict=True):
                assert d == float(lane.distance_with_heading(p, h))
