"""Traffic lights: controllers, stop lines, IDM traffic and the human stopping for red, TLC through the eval."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from simdrive.scenarios import ScenarioError, load_family, split_scenes
from simdrive.scenarios.schema import Range

from simdrive import metrics
from simdrive.eval.adapter import frame_inputs
from simdrive.eval.execute import run_frame
from simdrive.eval.startpoints import red_connectors
from simdrive.observe import MAP_FEATURES, build_observation, observation_space
from simdrive.types import Rollout, Trajectory
from simdrive.world import World
from simdrive.world.human import record_human
from simdrive.world.signals import is_signal_obstacle

ROOT = Path(__file__).resolve().parents[1]
SIGNALISED_SPLITS = ("navtest", "navhard")


def signalised_scenes():
    scenes = {s for split in SIGNALISED_SPLITS for s in split_scenes(split) if load_family(s.family).signals}
    return sorted(scenes)


def test_the_shipped_splits_have_signalised_scenes():
    # curation kept the hard family's scenes (red on arrival); constant velocity drives the plain one's first 4 s
    families = {s.family for s in signalised_scenes()}
    assert families == {"intersection_signalised_hard"}
    assert len(signalised_scenes()) >= 30


def test_stop_lines_states_and_map_per_step():
    world = World.build("intersection_signalised", 2000)
    static = world._static_map
    assert len(static.stop_lines) == 4 and static.signal_states == ()
    by_signal = {stop.signal_id: stop for stop in static.stop_lines}
    assert set(by_signal) == {"o0", "o1", "o2", "o3"}
    assert set(by_signal["o0"].connector_ids) == {"ir0:il1:0", "ir0:il2:0", "ir0:il3:0"}
    for stop in static.stop_lines:  # the connectors named are the intersection's lanes
        assert all(static.lane(c).in_intersection for c in stop.connector_ids)
        assert np.hypot(*(stop.line[1] - stop.line[0])) == pytest.approx(4.0)
    seen = set()
    for _ in range(600):  # a whole cycle (60 s): every state; one green approach at a time
        snapshot = world.snapshot()
        states = dict(snapshot.map.signal_states)
        assert states == dict(world.signal_states()) and snapshot.map.lanes is static.lanes
        assert sum(state != "red" for state in states.values()) <= 1
        seen |= {(k, v) for k, v in states.items()}
        world.step()
    assert seen == {(k, v) for k in "o0 o1 o2 o3".split() for v in ("green", "yellow", "red")}
    # integer-step timing: the states repeat after exactly one cycle
    assert world.signal_states(7) == world.signal_states(7 + 600) and world.signals.cycle == 600
    # the virtual stop obstacles (three approaches are red) are never exported as objects
    obstacles = [o for o in world.road.objects if is_signal_obstacle(o)]
    assert len(obstacles) >= 3 and not any(o.collidable for o in obstacles)
    assert len(world.objects()) == len(world.road.vehicles) - 1 and (world.objects().ids >= 0).all()


def test_observation_carries_the_lights():
    world = World.build("intersection_signalised", 2000)
    snapshot = world.snapshot()
    obs = build_observation(snapshot)
    assert observation_space().contains(obs) and obs["map_features"].shape[1] == len(MAP_FEATURES)
    column = MAP_FEATURES.index("signal")
    codes = {"green": 1.0, "yellow": 2.0, "red": 3.0}
    ego_state = dict(snapshot.map.signal_states)["o0"]
    # the first polyline is the route lane under the ego: the approach lane, coded with its light
    assert obs["map_features"][0, column] == codes[ego_state]
    real = obs["map_features"][obs["map_mask"] == 1]
    assert set(np.unique(real[:, column])) <= {0.0, 1.0, 2.0, 3.0} and (real[:, column] > 0).sum() > 1
    plain = build_observation(World.build("intersection", 1000).snapshot())
    assert not plain["map_features"][:, column].any()


def _crossings_on_red(world: World) -> list:
    """(step, vehicle id, signal) where a vehicle's front crossed a stop line while its light was red."""
    network, found, previous = world.layout.network, [], {}
    lanes = [(a.signal_id, index, network.get_lane(index)) for a in world.signals.approaches.values()
             for index in a.lanes]
    while world.step_count < world.end_step + 40:  # the scene and the 4 s the human log runs past it
        before = dict(world.signal_states())
        world.step()
        for vehicle in world.road.vehicles:
            for signal_id, index, lane in lanes:
                s, r = lane.local_coordinates(vehicle.position)
                if abs(r) > 2.5 or np.cos(vehicle.heading - lane.heading_at(0)) < 0.9 or s < -10:
                    continue
                front = s + vehicle.LENGTH / 2 - lane.length  # > 0: past the stop line
                key = (vehicle.simdrive_id, index)
                if key in previous and previous[key] < 0 <= front and before[signal_id] == "red":
                    found.append((world.step_count, vehicle.simdrive_id, signal_id))
                previous[key] = front
    return found


def test_idm_traffic_never_crosses_a_stop_line_on_red():
    """Every signalised scene of the shipped splits, from t = -0.5 s (the earliest step a world is built at) to
    the end of the human log (the ego, driving as the human, included)."""
    held = 0
    for scene in signalised_scenes():
        world = World.build(scene.family, scene.seed, until_step=-steps_warmup(scene.family))
        assert _crossings_on_red(world) == [], scene.token
        held += 1
    assert held == len(signalised_scenes())


def steps_warmup(family: str) -> int:
    return int(round(load_family(family).warmup * 10)) - 15  # the earliest step with 1.5 s of history


def _human_log_inputs(world: World):
    log = record_human(world)
    first, count = log.first_step, len(log.objects)
    rollout = Rollout(ego=log.states(first, first + count), objects=log.objects, signal_states=log.signal_states)
    return frame_inputs(rollout, log.states(first - 15, first + 1), world.map, world.route)


def test_the_human_obeys_the_lights():
    """TLC = 1 for the human's whole log (t = -0.5 s to the end + 4 s: both stage-one frames and the stage-two
    starts) on every signalised scene of navtest and navhard, built as the evaluation builds them."""
    stopped = 0
    for scene in signalised_scenes():
        world = World.build(scene.family, scene.seed, until_step=-5, radius=100.0)
        inputs = _human_log_inputs(world)
        assert inputs.red.any(), scene.token
        ctx = metrics.FrameContext(inputs)
        assert ctx.value("traffic_light_compliance") == 1.0, scene.token
        ego_approach = inputs.red[:, :3].any()  # o0's connectors come first
        stopped += bool(ego_approach and np.any(inputs.ego.v_lon < 0.1))
    assert stopped > 10  # many of those humans did wait at a red light


def _red_world() -> World:
    """The ego 20 m before its stop line with its light red for the next 10 s."""
    spec = load_family("intersection_signalised")
    spec = spec.model_copy(update={
        "signals": spec.signals.model_copy(update={"phase": Range(low=-10.0, high=-10.0)}),
        "ego": spec.ego.model_copy(update={"start_position": Range(low=78.0, high=78.0)}),
    })
    return World.build(spec, 3)


def test_a_plan_through_a_red_light_fails_tlc():
    world = _red_world()
    assert dict(world.signal_states())["o0"] == "red"
    speed = 8.0
    through = Trajectory(np.c_[np.arange(1, 9) * 0.5 * speed, np.zeros(8), np.zeros(8)])
    frame = run_frame(world, through)
    assert frame.inputs.red.any() and metrics.FrameContext(frame.inputs).value("traffic_light_compliance") == 0.0
    stop = Trajectory(np.c_[np.minimum(np.arange(1, 9) * 2.0, 10.0), np.zeros(8), np.zeros(8)])
    assert metrics.FrameContext(run_frame(world, stop).inputs).value("traffic_light_compliance") == 1.0
    assert frame.inputs.red.shape[1] == 12  # four approaches, three connectors each
    # the red connectors that stage-two start points must avoid: the ego's own approach's among them
    red = red_connectors(world.map)
    assert len(red) >= 6 and any(p.equals(world.map.lane("ir0:il2:0").polygon) for p in red)


def test_signals_are_checked(tmp_path):
    good = (ROOT / "scenarios" / "families" / "intersection_signalised.toml").read_text()
    for edit, message in (
        (lambda t: t.replace('road = "intersection"', 'road = "highway"'), "signals need road"),
        (lambda t: t.replace("[signals.approaches.o3]", "[signals.approaches.o9]"), "unknown approach"),
        (lambda t: t.replace("green = 8.0", "green = 58.0", 1), "exceeds the cycle"),
    ):
        path = tmp_path / "intersection_signalised.toml"
        path.write_text(edit(good))
        with pytest.raises(ScenarioError, match=message):
            load_family(str(path))
