"""The sensor DiffVLA: its inputs are NAVSIM's AgentInput alone, its lift and heads do what they say on hand-built
inputs, its training phases and resume work on a tiny sensor collection, and its agent drives from sensors."""

import numpy as np
import pytest
import torch
from simdrive.agents.diffvla import checkpoint
from simdrive.agents.diffvla.agent import DiffVLASensorAgent, DiffVLASensorOracle, load_diffvla
from simdrive.agents.diffvla.config import AGENT_FEATURES, MAP_TYPES, DiffVLAConfig
from simdrive.agents.diffvla.dataset import DiffVLADataset, collect
from simdrive.agents.diffvla.features import features_from_snapshot
from simdrive.agents.diffvla.perception import (
    CELL,
    GRID,
    LIFT_HEIGHTS,
    LIFT_SIZE,
    MAP_QUERIES,
    agent_targets,
    cell_centres,
    decode_agents,
    decode_lane,
    lane_loss,
    lift_matrix,
    map_loss,
)
from simdrive.agents.diffvla.sensing import LIDAR_CHANNELS, SENSOR_CAMERAS, lidar_bev, model_inputs, sensor_inputs
from simdrive.agents.diffvla.sensor_model import (
    footprint_corners,
    on_perceived_road,
    perceived_lane_shifts,
)
from simdrive.agents.diffvla.train import train_diffvla
from simdrive.agents.diffvla.train_sensor import SensorTraining, train_sensor
from simdrive.scenarios import split_scenes

from simdrive.rollout import agent_observation
from simdrive.sensors import render_sensors, to_agent_input
from simdrive.world import World

TINY = DiffVLAConfig(d_model=32, heads=2, bev_channels=16, vlm_d_model=32, vlm_layers=1, vlm_epochs=1,
                     planner_epochs=1, vlm_batch=32, planner_batch=16, guidance_epochs=0)
SETTINGS = SensorTraining(perception_epochs=1, joint_epochs=1, batch=16, validation_samples=16, save_every=1)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return collect("navtest-mini", tmp_path_factory.mktemp("sensor-data") / "mini", workers=1, limit=2, sensors=True)


@pytest.fixture(scope="module")
def truth_checkpoint(data, tmp_path_factory):
    return train_diffvla(data, tmp_path_factory.mktemp("truth") / "truth.pt", TINY, threads=1, progress=False)


def _snapshot(step: int = 12):
    world = World.from_scene(split_scenes("navtest-mini")[0])
    for _ in range(step):
        world.step()
    return world.snapshot()


# -- inputs ---------------------------------------------------------------------------------------------------
def test_lidar_channels_put_each_return_in_its_cell_height_band_and_material():
    points = np.array([
        [10.2, 0.2, 0.0, 12.0, 0, 0],  # ground, 10 m ahead: row (48 - 10.2) / 0.5 = 75, column (32 - 0.2) / 0.5 = 63
        [10.2, 0.2, 1.5, 90.0, 0, 0],  # a vehicle's side at 1.5 m in the same cell
        [-20.0, 0.0, 1.0, 90.0, 0, 0],  # behind the window: dropped
        [40.1, -5.1, 4.5, 40.0, 0, 0],  # a lamp head: row 15, column 74
    ])
    bev = lidar_bev(points, past_points=points[1:2] + np.array([2.0, 0, 0, 0, 0, 0]))
    on = {name: set(zip(*np.nonzero(bev[LIDAR_CHANNELS.index(name)]), strict=True)) for name in LIDAR_CHANNELS}
    assert on["ground"] == {(75, 63)}
    assert on["mid"] == on["vehicle"] == {(75, 63)}
    assert on["high"] == on["light"] == {(15, 74)}
    assert on["low"] == on["static"] == set()
    assert on["obstacles_0.5s_ago"] == {(71, 63)}  # 12.2 m ahead


def test_model_inputs_are_the_agent_inputs_ego_status_command_and_prompt_and_the_collected_sensors():
    snapshot = _snapshot()
    inputs = model_inputs(to_agent_input(snapshot, render_sensors(snapshot, DiffVLASensorAgent.sensors)))
    truth = features_from_snapshot(snapshot)
    np.testing.assert_array_equal(inputs["ego_status"], truth["ego_status"])
    np.testing.assert_array_equal(inputs["prompt"], truth["prompt"])
    assert inputs["command"] == truth["command"]
    collected = sensor_inputs(snapshot)
    np.testing.assert_array_equal(inputs["images"], collected["images"])
    np.testing.assert_array_equal(inputs["lidar"], collected["lidar"])
    assert inputs["images"].shape == (len(SENSOR_CAMERAS), 90, 160, 3) and inputs["lidar"].any()


def test_the_sensor_agent_is_given_no_scene_and_only_its_oracle_variant_is_privileged():
    observation = agent_observation(_snapshot(), DiffVLASensorAgent)
    assert "snapshot" not in observation and "agent_input" in observation
    assert not DiffVLASensorAgent.privileged and "scene" not in DiffVLASensorAgent.inputs
    assert DiffVLASensorOracle.privileged and "snapshot" in agent_observation(_snapshot(), DiffVLASensorOracle)


def test_a_sensor_collection_stores_what_rendering_the_same_step_gives(data):
    dataset = DiffVLADataset(data)
    assert dataset.sensors
    k = int(np.flatnonzero(dataset.steps == 10)[0])  # the first scene's human sample at step 10
    inputs, _ = dataset.batch([k], keys=("images", "lidar"))
    world = World.from_scene(split_scenes("navtest-mini")[0])
    for _ in range(10):
        world.step()
    rendered = sensor_inputs(world.snapshot())
    np.testing.assert_array_equal(inputs["images"][0], rendered["images"])
    np.testing.assert_array_equal(inputs["lidar"][0], rendered["lidar"])


# -- lift and heads -------------------------------------------------------------------------------------------
def test_the_lift_averages_the_cameras_that_see_a_cell_and_the_ground_ahead_lands_mid_front_image():
    lift = lift_matrix().to_dense()
    cells = LIFT_SIZE * LIFT_SIZE
    sums = lift.sum(1)
    seen = sums > 0
    torch.testing.assert_close(sums[seen], torch.ones(int(seen.sum())), atol=1e-5, rtol=0)
    assert not seen[: cells].reshape(LIFT_SIZE, LIFT_SIZE)[-8:].any()  # the ground 12-16 m behind: no front camera
    centres = cell_centres(LIFT_SIZE).reshape(-1, 2)
    ahead = int(np.argmin(np.hypot(centres[:, 0] - 20.0, centres[:, 1] - 0.5)))  # ground 20 m ahead
    weights = lift[ahead]
    front = SENSOR_CAMERAS.index("cam_f0")
    pixels = 45 * 80
    assert weights[front * pixels:(front + 1) * pixels].sum() > 0.3
    columns = torch.nonzero(weights[front * pixels:(front + 1) * pixels]).flatten() % 80
    assert 35 <= float(columns.float().mean()) <= 45  # near the image's centre column
    assert len(LIFT_HEIGHTS) * cells == lift.shape[0]


def _agent_rows(xy, heading, velocity, size):
    rows = torch.zeros(1, 30, len(AGENT_FEATURES))
    for k, ((x, y), h, (vx, vy), (length, width)) in enumerate(zip(xy, heading, velocity, size, strict=True)):
        rows[0, k] = torch.tensor([x, y, np.cos(h), np.sin(h), vx, vy, length, width, 1.0])
    return rows


def test_decoding_a_head_output_built_from_true_agents_gives_them_back():
    truth = _agent_rows([(12.3, 3.1), (-5.2, -7.7)], [0.3, -2.0], [(8.0, 1.0), (-3.0, 0.5)], [(4.6, 1.9), (5.2, 2.1)])
    heat, index, inside = agent_targets(truth)
    assert inside[0, :2].all() and not inside[0, 2:].any()
    output = torch.zeros(1, 9, GRID, GRID)
    output[0, 0] = torch.logit(heat[0].clamp(1e-4, 1 - 1e-4) * 0.999)
    for k in range(2):
        row, col = divmod(int(index[0, k]), GRID)
        x, y = float(truth[0, k, 0]), float(truth[0, k, 1])
        frac = torch.tensor([(48 - x) / CELL - row, (32 - y) / CELL - col])
        output[0, 1:3, row, col] = torch.logit(frac)
        output[0, 3:5, row, col] = torch.log(truth[0, k, 6:8] / torch.tensor([5.0, 2.0]))
        output[0, 5:7, row, col] = truth[0, k, 2:4]
        output[0, 7:9, row, col] = truth[0, k, 4:6] / 10
    rows, scores = decode_agents(output)
    assert int((rows[0, :, 8] > 0).sum()) == 2 and float(scores[0, 0]) > 0.99
    found = rows[0, :2][torch.argsort(-rows[0, :2, 0])]
    torch.testing.assert_close(found, truth[0, :2], atol=1e-3, rtol=1e-4)


def test_the_map_loss_does_not_depend_on_the_order_of_the_queries_and_is_zero_for_perfect_points():
    g = torch.Generator().manual_seed(0)
    true_points = torch.rand(2, 48, 20, 2, generator=g) * 30
    true_types = torch.randint(0, len(MAP_TYPES), (2, 48), generator=g)
    true_mask = torch.zeros(2, 48, dtype=torch.bool)
    true_mask[0, :5] = True
    true_mask[1, :3] = True
    points = torch.rand(2, MAP_QUERIES, 20, 2, generator=g) * 30
    points[0, 7:12] = true_points[0, :5]
    points[1, 2:5] = true_points[1, :3]
    logits = torch.full((2, MAP_QUERIES, len(MAP_TYPES) + 1), -5.0)
    logits[..., -1] = 5.0
    logits[0, torch.arange(7, 12), true_types[0, :5]] = 10.0
    logits[1, torch.arange(2, 5), true_types[1, :3]] = 10.0
    loss = map_loss(logits, points, true_points, true_types, true_mask)
    assert float(loss["map_points"]) < 1e-6 and float(loss["map_type"]) < 0.01
    order = torch.randperm(MAP_QUERIES, generator=g)
    shuffled = map_loss(logits[:, order], points[:, order], true_points, true_types, true_mask)
    for name in loss:
        torch.testing.assert_close(loss[name], shuffled[name])
    worse = map_loss(logits, points + 1.0, true_points, true_types, true_mask)
    assert float(worse["map_points"]) > 0.1


def test_lane_shifts_are_read_across_the_perceived_lanes_direction():
    heading = 0.1  # the lane turns 0.1 rad left of the ego's heading; the ego stands 0.8 m left of its centre
    lane = np.array([0.8 * 0.5, heading * 5.0, 1.0, 0.0, 0.0, 0.0])  # `lane_pose` units
    along = np.array([np.cos(heading), np.sin(heading)])
    left = np.array([-np.sin(heading), np.cos(heading)])
    ends = np.array([40 * along, 40 * along + 3.5 * left, 40 * along - 2.0 * left])
    np.testing.assert_allclose(perceived_lane_shifts(lane, ends), [0.0, 3.5, -2.0], atol=1e-9)
    route_only = np.array([0.0, 0.0, 0.0, 0.3, heading * 5.0, 1.0])  # no centerline: the route's direction
    np.testing.assert_allclose(perceived_lane_shifts(route_only, ends), [0.0, 3.5, -2.0], atol=1e-9)
    np.testing.assert_allclose(perceived_lane_shifts(np.zeros(6), ends), ends[:, 1])  # nothing: the ego's heading


def test_lane_errors_are_in_metres_and_radians_over_the_samples_where_both_found_a_lane():
    from simdrive.agents.diffvla.perception_eval import lane_errors

    # `lane_pose` units: centerline offset x 0.5, route offset x 0.25, headings x 5
    truth = np.array([[0.5, 0.5, 1, 1.0, 0.0, 1], [0.0, 0.0, 1, 0.0, 0.0, 1], [0.0, 0.0, 0, 0.0, 0.0, 0]])
    predicted = np.array([[0.6, 0.5, 1, 1.0, 0.1, 1], [0.1, 0.25, 1, 0.0, 0.0, 0], [0.3, 0.0, 1, 0.0, 0.0, 0]])
    errors = lane_errors(predicted, truth)
    centerline, route = errors["centerline"], errors["route"]
    assert centerline["samples"] == 2 and centerline["found"] == 1.0  # the third sample has no true lane
    assert centerline["offset_median"] == pytest.approx(0.2)  # 0.1 / 0.5 m in both
    assert centerline["heading_median"] == pytest.approx(0.025)  # 0 and 0.25 / 5 rad
    assert route["samples"] == 1 and route["found"] == 0.5  # found in one of the two with a true route
    assert route["offset_median"] == pytest.approx(0.0) and route["heading_median"] == pytest.approx(0.02)


def test_the_lane_head_decodes_found_flags_and_its_loss_vanishes_on_the_truth():
    raw = torch.tensor([[0.4, 0.5, 3.0, -0.2, 0.1, -3.0]])
    decoded = decode_lane(raw)
    torch.testing.assert_close(decoded, torch.tensor([[0.4, 0.5, 1.0, 0.0, 0.0, 0.0]]))
    truth = torch.tensor([[0.4, 0.5, 1.0, 0.0, 0.0, 0.0]])
    sure = torch.tensor([[0.4, 0.5, 20.0, 5.0, 9.0, -20.0]])  # offsets / headings of a missing route do not count
    assert float(lane_loss(sure, truth)) < 1e-6
    assert float(lane_loss(sure + torch.tensor([[0.3, 0, 0, 0, 0, 0]]), truth)) == pytest.approx(0.15, abs=1e-5)


def _plan(y_end: float, heading: float = 0.0) -> np.ndarray:
    """(8, 3) poses 5 m apart to x = 40 m, moving linearly to `y_end`."""
    x = np.linspace(5.0, 40.0, 8)
    return np.column_stack([x, y_end * x / 40.0, np.full(8, heading)])


def test_the_footprint_is_the_ego_box_around_its_centre_ahead_of_the_rear_axle():
    from simdrive.frames import EGO_LENGTH, EGO_WIDTH, box_corners, center_from_rear_axle

    poses = torch.tensor([[[3.0, -1.0, 0.4], [10.0, 2.0, -1.2]]], dtype=torch.float64)
    corners = footprint_corners(poses)[0].reshape(2, 4, 2).numpy()
    for pose, mine in zip(poses[0].numpy(), corners, strict=True):
        centre = center_from_rear_axle(pose[None, :2], pose[None, 2])
        theirs = box_corners(centre, pose[None, 2], EGO_LENGTH, EGO_WIDTH)[0]
        assert sorted(map(tuple, np.round(mine, 9))) == sorted(map(tuple, np.round(theirs, 9)))


def test_a_plan_is_admissible_only_while_its_footprint_stays_on_the_perceived_road():
    drivable = torch.zeros(1, 32, 32)
    drivable[0, :, 14:18] = 1.0  # columns 14..17: y from +4 m to -4 m (2 m cells, column 0 at y = +32 m)
    plans = torch.tensor(np.stack([_plan(0.0), _plan(1.0), _plan(4.0), _plan(-8.0)]))[None]
    np.testing.assert_array_equal(on_perceived_road(drivable, plans).numpy(), [[True, True, False, False]])
    turned = torch.tensor(np.stack([_plan(2.5), _plan(2.5, heading=0.6)]))[None]  # the same path, turned across
    np.testing.assert_array_equal(on_perceived_road(drivable, turned).numpy(), [[True, False]])
    assert on_perceived_road(drivable, plans, floor=0.0).all()
    # beyond the window (48 m) the road goes on along the lane: the drift to y = +4.5 m at 80 m is caught
    drifting = torch.tensor(np.stack([_plan(0.0) * [2.0, 1, 1], _plan(8.0) * [2.0, 1, 1] - [0, 3.5, 0]]))[None]
    assert on_perceived_road(drivable, drifting[:, 1:, :4]).all()  # its first 20 m stay on the road
    np.testing.assert_array_equal(on_perceived_road(drivable, drifting).numpy(), [[True, False]])
    # a lane turning 0.1 rad to the right: the straight plan leaves it beyond the window, the turning one follows it
    turning = np.column_stack([_plan(0.0)[:, 0] * 2.0, -0.1 * _plan(0.0)[:, 0] * 2.0, np.full(8, -0.1)])
    both = torch.tensor(np.stack([_plan(0.0) * [2.0, 1, 1], turning]))[None]
    right = torch.zeros(1, 32, 32)
    right[0, :, 14:23] = 1.0  # y from +4 m to -14 m in the window: room for the turning lane up to 48 m
    np.testing.assert_array_equal(on_perceived_road(right, both, heading=torch.tensor([-0.1])).numpy(),
                                  [[False, True]])


def test_rejected_candidates_rank_below_every_admissible_one(truth_checkpoint):
    model, _ = load_diffvla(truth_checkpoint, {"guided_choice": False})
    features = features_from_snapshot(_snapshot())
    batch = {key: torch.from_numpy(np.asarray(value)[None]) for key, value in features.items()}
    seen = {}

    def reject_the_best_two(candidates):
        keep = torch.ones(candidates.shape[:2], dtype=torch.bool)
        keep[0, seen["order"][:2]] = False
        return keep

    def spy(candidates, scores):
        seen["order"] = torch.argsort(scores[0], descending=True)
        return scores.argmax(-1)

    model.plan(batch, choose=spy)  # the unfiltered order
    order = seen["order"]
    filtered = model.plan(batch, choose=spy, admissible=reject_the_best_two)
    assert torch.equal(seen["order"][:-2], order[2:])  # the two rejected are last, the others keep their order
    assert torch.equal(seen["order"][-2:], order[:2])
    nothing = model.plan(batch, choose=spy, admissible=lambda c: torch.zeros(c.shape[:2], dtype=torch.bool))
    assert torch.equal(seen["order"], order)  # none admissible: the order stands
    assert not torch.equal(filtered, nothing)


def test_the_shipped_diffvla_is_the_sensor_model_and_diffvla_gt_the_ground_truth_one():
    from simdrive.agents.diffvla.sensor_model import DRIVABLE_FLOOR, SensorDiffVLA
    from simdrive.agents.registry import load_agent

    path = checkpoint.shipped("diffvla")
    assert path.stat().st_size <= 30e6
    agent = load_agent("diffvla")
    assert isinstance(agent.model, SensorDiffVLA) and agent.config.sensors
    assert agent.inputs == {"cameras", "lidar"} and not agent.privileged
    assert agent.config.drivable_floor == DRIVABLE_FLOOR
    meta = torch.load(path, map_location="cpu", weights_only=True)["metadata"]
    assert meta["data"]["samples"] > meta["data"]["train_samples"] > 0 and meta["commit"]
    assert meta["init"]["metadata"]  # the ground-truth checkpoint its planner started from
    truth = load_agent("diffvla_gt")
    assert not truth.config.sensors and truth.inputs == {"scene"}


# -- training and the agent -----------------------------------------------------------------------------------
class Interrupted(Exception):
    pass


def test_training_phases_resume_and_the_checkpoint_drives(data, truth_checkpoint, tmp_path, monkeypatch):
    from simdrive.agents.diffvla import sensor_model
    from simdrive.agents.diffvla import train_sensor as train_module

    calls = []
    original = sensor_model.SensorDiffVLA.sensor_loss

    def spy(self, batch, labels, truth, decisions, generator=None, planner=True, lateral_weight=1.0):
        calls.append(planner)
        return original(self, batch, labels, truth, decisions, generator, planner, lateral_weight)

    monkeypatch.setattr(sensor_model.SensorDiffVLA, "sensor_loss", spy)
    whole = train_sensor(data, tmp_path / "whole.pt", truth_checkpoint, SETTINGS, threads=1, progress=False)
    steps = int(np.ceil(len(DiffVLADataset(data).held_out()[0]) / SETTINGS.batch))
    # perception and the VLM alone, its validation batch, then everything with its validation batch
    assert calls == [False] * (steps + 1) + [True] * (steps + 1)

    # the planner starts as the ground-truth model's; perception is new
    truth_model, _ = load_diffvla(truth_checkpoint)
    fresh = train_module.sensor_model_from(truth_checkpoint)
    for name, value in truth_model.state_dict().items():
        if name.startswith(("layers.", "agent_mlp.", "map_mlp.", "command_encoder.")):
            assert torch.equal(value, fresh.state_dict()[name]), name

    real_step, count = train_module._losses, []

    def stop(*args, **kwargs):
        count.append(1)
        if len(count) == steps + 1:  # in the joint epoch, after its first saved step
            raise Interrupted
        return real_step(*args, **kwargs)

    monkeypatch.setattr(train_module, "_losses", stop)
    out = tmp_path / "resumed.pt"
    with pytest.raises(Interrupted):
        train_sensor(data, out, truth_checkpoint, SETTINGS, threads=1, progress=False)
    assert (tmp_path / "resumed.pt.resume" / "sensor.pt").is_file() and not out.exists()
    monkeypatch.setattr(train_module, "_losses", real_step)
    resumed = train_sensor(data, out, truth_checkpoint, SETTINGS, threads=1, progress=False)
    a, b = checkpoint.read(whole, "diffvla"), checkpoint.read(resumed, "diffvla")
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    assert a["config"]["sensors"] and b["metadata"]["curve"] == a["metadata"]["curve"]

    agent = DiffVLASensorAgent(checkpoint_path=whole)
    snapshots = [_snapshot(step) for step in (5, 12)]
    plans = agent.plan_batch([agent_observation(s, agent) for s in snapshots])
    assert len(plans) == 2 and all(np.isfinite(p.poses).all() and p.poses.shape == (8, 3) for p in plans)
    alone = agent.plan(agent_observation(snapshots[1], agent))
    np.testing.assert_allclose(alone.poses, plans[1].poses, atol=1e-5)
    with pytest.raises(checkpoint.CheckpointError, match="sensors"):
        DiffVLASensorAgent(checkpoint_path=truth_checkpoint)
