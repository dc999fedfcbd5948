"""DiffVLA network pieces: vocabulary, DDIM schedule, mini-VLM, planner model, losses and post-processing."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from simdrive.agents.diffvla.config import BATCH_SPEC, LATERAL, LONGITUDINAL, DiffVLAConfig
from simdrive.agents.diffvla.diffusion import DDIM
from simdrive.agents.diffvla.model import (
    DiffVLA,
    blend_poses,
    lane_pose,
    nearest_anchor,
    redistribute,
    sample_bev,
    sigmoid_focal_loss,
    smooth_path,
    smooth_progress,
)
from simdrive.agents.diffvla.vlm import (
    BOS,
    CAMERA_PALETTE,
    COMMA,
    LAT_IDS,
    LONG_IDS,
    MiniVLM,
    MiniVLMAdapter,
    answer_class_weights,
    format_answer,
    parse_answer,
)
from simdrive.agents.diffvla.vocab import TrajectoryNormaliser, fit_anchors

HIGH = {"command": 4, "map_types": 7, "camera": 8, "prompt": 64}


def _targets(n=200, seed=0):
    rng = np.random.default_rng(seed)
    speed = rng.uniform(0, 30, n)[:, None]
    lateral = rng.normal(0, 1.0, n)[:, None]
    t = np.arange(1, 9)[None] * 0.5
    x = speed * t
    y = lateral * (t / 4) ** 2 * 4
    h = np.arctan2(np.gradient(y, axis=1), np.maximum(np.gradient(x, axis=1), 1e-3))
    return np.stack([x, y, h], axis=-1).astype(np.float32)


def _batch(b, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = {}
    for key, (shape, dtype) in BATCH_SPEC.items():
        size = (b, *shape)
        if dtype == "float32":
            out[key] = torch.rand(size, generator=g)
        elif dtype == "bool":
            out[key] = torch.rand(size, generator=g) < 0.5
        else:
            out[key] = torch.randint(0, HIGH[key], size, generator=g)
    out["bev"] = (out["bev"] < 0.2).float()
    out["agents"][..., :2] = out["agents"][..., :2] * 60 - 30
    out["agents"][..., 8] = (out["agents"][..., 8] < 0.5).float()
    out["map_points"] = out["map_points"] * 60 - 30
    out["ego_status"] = out["ego_status"] * 20
    return out


def _labels(b, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"target": torch.as_tensor(_targets(b, seed)),
            "longitudinal": torch.randint(0, 4, (b,), generator=g),
            "lateral": torch.randint(0, 5, (b,), generator=g),
            "seg": (torch.rand((b, 5, 32, 32), generator=g) < 0.3).float()}


@pytest.fixture(scope="module")
def fitted():
    targets = _targets(300)
    return fit_anchors(targets, k=32, seed=0), TrajectoryNormaliser.fit(targets)


def _model(fitted, perturb=False, **overrides):
    torch.manual_seed(0)
    anchors, normaliser = fitted
    model = DiffVLA(DiffVLAConfig().replace(**overrides), anchors, normaliser, prompt_vocab_size=64)
    if perturb:  # the regression heads start at zero (output = the denoised sample): make plans input-dependent
        for layer in model.layers:
            torch.nn.init.normal_(layer.reg_head[-1].weight, std=0.05)
    return model


def _decisions(b, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 4, (b,), generator=g), torch.randint(0, 5, (b,), generator=g)


# -- vocabulary ------------------------------------------------------------------------------------
def test_fit_anchors_deterministic_and_shaped():
    targets = _targets(300)
    a, b = fit_anchors(targets, k=32, seed=0), fit_anchors(targets, k=32, seed=0)
    assert a.shape == (32, 8, 2) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        fit_anchors(targets[:10], k=32)


def test_normaliser_round_trip_and_range():
    targets = _targets(300)
    norm = TrajectoryNormaliser.fit(targets, margin=0.1)
    poses = torch.as_tensor(targets)
    n = norm.normalise(poses)
    assert n[..., :2].abs().max() <= 1.0 / 1.1 + 1e-5
    torch.testing.assert_close(norm.denormalise(n), poses, atol=1e-4, rtol=1e-5)
    again = TrajectoryNormaliser.from_dict(norm.to_dict())
    torch.testing.assert_close(again.normalise(poses[..., :2]), n[..., :2])


# -- diffusion -------------------------------------------------------------------------------------
def test_ddim_truncation_schedule():
    ddim = DDIM.from_config(DiffVLAConfig())
    assert ddim.truncation_infer == 8 and ddim.infer_timesteps == (10, 0)
    assert ddim.schedule() == [(10, 0), (0, -1)]
    x0, noise = torch.zeros(4, 32, 8, 2), torch.ones(4, 32, 8, 2)
    level8 = ddim.add_noise(x0, noise, 8)[0, 0, 0, 0].item()
    level49 = ddim.add_noise(x0, noise, 49)[0, 0, 0, 0].item()
    betas = np.linspace(math.sqrt(0.00085), math.sqrt(0.012), 1000) ** 2
    abar = np.cumprod(1 - betas)
    assert level8 == pytest.approx(math.sqrt(1 - abar[8]), rel=1e-4)
    assert level49 == pytest.approx(math.sqrt(1 - abar[49]), rel=1e-4)
    assert 0 < level8 < level49 < 0.5  # truncated: the anchors stay recognisable
    sample, pred = torch.randn(2, 32, 8, 2), torch.randn(2, 32, 8, 2)
    torch.testing.assert_close(ddim.ddim_step(sample, pred, 0, -1), pred)
    # a perfect x0 prediction of a noised sample steps to the same x0 noised at the lower level
    x_t = ddim.add_noise(pred, sample, 10)
    torch.testing.assert_close(ddim.ddim_step(x_t, pred, 10, 0), ddim.add_noise(pred, sample, 0))
    t = ddim.sample_train_timesteps(10000, generator=torch.Generator().manual_seed(0))
    assert int(t.min()) == 0 and int(t.max()) == 49
    noisy, _ = ddim.noise_train(torch.full((64, 32, 8, 2), 0.99), torch.Generator().manual_seed(0))
    assert noisy.abs().max() <= 1.0


# -- losses and post-processing --------------------------------------------------------------------
def test_nearest_anchor_mean_l2():
    anchors = torch.zeros(3, 8, 2)
    anchors[1, :, 0] = torch.arange(1, 9) * 2.0  # straight at 4 m/s
    anchors[2, :, 1] = 5.0  # 5 m to the left throughout
    target = torch.zeros(2, 8, 3)
    target[0, :, 0] = torch.arange(1, 9) * 2.2
    target[1, :, 1] = 4.0
    target[1, :4, 0] = 1.0
    assert nearest_anchor(anchors, target).tolist() == [1, 2]


def test_focal_loss_hand_value():
    logits = torch.tensor([0.0, 2.0, -1.0])
    targets = torch.tensor([1.0, 0.0, 0.0])
    expected = 0.0
    for z, y in zip(logits.tolist(), targets.tolist(), strict=True):
        p = 1 / (1 + math.exp(-z))
        if y == 1:
            expected += -0.25 * (1 - p) ** 2 * math.log(p)
        else:
            expected += -0.75 * p ** 2 * math.log(1 - p)
    got = sigmoid_focal_loss(logits, targets, 0.25, 2.0, reduction="sum").item()
    assert got == pytest.approx(expected, rel=1e-5)
    assert sigmoid_focal_loss(logits, targets, reduction="mean").item() == pytest.approx(expected / 3, rel=1e-5)


def test_redistribute_straight_constant_speed():
    poses = np.zeros((8, 3), dtype=np.float32)
    poses[:, 0] = np.arange(1, 9) * 5.0
    out = redistribute(poses, 0.98)
    np.testing.assert_allclose(out[:, 0], poses[:, 0] * 0.98, rtol=1e-5)
    np.testing.assert_allclose(out[:, 1:], 0.0, atol=1e-6)
    # torch in, torch out; batched; headings kept along a constant-heading diagonal
    h = math.atan2(1, 2)
    diag = torch.zeros(2, 8, 3)
    diag[:, :, 0] = torch.arange(1, 9) * 2.0
    diag[:, :, 1] = torch.arange(1, 9) * 1.0
    diag[:, :, 2] = h
    got = redistribute(diag, 0.98)
    assert isinstance(got, torch.Tensor)
    torch.testing.assert_close(got[..., :2], diag[..., :2] * 0.98)
    torch.testing.assert_close(got[:, 1:, 2], torch.full((2, 7), h))
    torch.testing.assert_close(redistribute(diag, 1.0), diag)
    still = torch.zeros(1, 8, 3)  # standing still: nothing moves, no NaN
    torch.testing.assert_close(redistribute(still, 0.98), still)


def _straight(progress):
    poses = np.zeros((8, 3))
    poses[:, 0] = progress
    return poses


def test_smooth_progress_is_a_constant_acceleration_from_the_current_speed():
    t = 0.5 * np.arange(1, 9)
    steady = smooth_progress(_straight(20.0 * t), 20.0)  # a plan at the current speed is kept
    np.testing.assert_allclose(steady, 20.0 * t, atol=1e-9)
    # uneven waypoints (the 24.8, 24.5, 24.3, 24.3, 27.4, 24.0, 22.9, 29.3 m/s): one smooth profile
    speeds = np.array([24.8, 24.5, 24.3, 24.3, 27.4, 24.0, 22.9, 29.3])
    smooth = smooth_progress(_straight(np.cumsum(0.5 * speeds)), 24.8).numpy()
    interval_speeds = np.diff(np.r_[0.0, smooth]) / 0.5
    np.testing.assert_allclose(np.diff(interval_speeds, 2), 0.0, atol=1e-9)  # constant acceleration
    assert abs(interval_speeds[0] - 24.8) < 0.5 and smooth[-1] == pytest.approx(np.sum(0.5 * speeds), rel=0.03)


def test_smooth_progress_stops_rather_than_reverses_and_bounds_the_acceleration():
    t = 0.5 * np.arange(1, 9)
    stop = smooth_progress(_straight(np.full(8, 5.0)), 10.0).numpy()  # a plan to stand 5 m ahead
    assert np.all(np.diff(stop) >= -1e-12) and stop[-1] == pytest.approx(stop[-2])  # stopped, not reversing
    assert 10.0 <= stop[-1] < 12.0  # braking from 10 m/s at no more than 5 m/s2 needs 10 m
    launch = smooth_progress(_straight(10.0 * t**2), 0.0).numpy()  # 20 m/s2 asked: 2 m/s2 given
    np.testing.assert_allclose(launch, 0.5 * 2.0 * t**2)
    torch.testing.assert_close(smooth_progress(torch.zeros(3, 8, 3), torch.zeros(3)), torch.zeros(3, 8,
                                                                                                    dtype=torch.float64))


def test_redistribute_with_speed_moves_the_poses_along_their_own_path():
    bend = np.zeros((8, 3))
    angle = np.linspace(0.05, 0.4, 8)
    bend[:, 0], bend[:, 1], bend[:, 2] = 30 * np.sin(angle), 30 * (1 - np.cos(angle)), angle  # an arc
    out = redistribute(bend, 1.0, speed=2.5)  # slower than the plan's 3 m/s: every pose stays on the arc
    radius = np.hypot(out[:, 0], out[:, 1] - 30.0)
    np.testing.assert_allclose(radius, 30.0, rtol=1e-3)  # on the polyline of the arc (chords)
    assert np.all(np.diff(np.hypot(*np.diff(np.r_[[[0.0, 0.0]], out[:, :2]], axis=0).T)) > 0)  # accelerating
    beyond = redistribute(_straight(2.0 * np.arange(1, 9)), 1.0, speed=20.0)  # past the plan's end: straight on
    assert beyond[-1, 0] > 30.0 and np.allclose(beyond[:, 1:], 0.0)


def test_smooth_path_damps_a_pose_to_pose_zigzag_and_keeps_smooth_paths():
    t = 0.5 * np.arange(1, 9)
    zigzag = _straight(20.0 * t)
    zigzag[:, 1] = 0.3 * (-1.0) ** np.arange(8)  # +-0.3 m from pose to pose, as the raw plans swing
    out = smooth_path(zigzag).numpy()
    assert np.abs(out[:-1, 1]).max() < 0.06 and abs(out[-1, 1]) < 0.2  # the last pose has one neighbour
    np.testing.assert_allclose(out[:, 0], 20.0 * t, atol=0.05)
    assert np.abs(out[:, 2]).max() < 0.02  # headings along the smoothed path, straight on
    angle = np.linspace(np.pi / 16, np.pi / 2, 8)  # a quarter circle of 15 m radius: a turn keeps its shape
    turn = np.stack([15 * np.sin(angle), 15 * (1 - np.cos(angle)), angle], axis=-1)
    bent = smooth_path(turn).numpy()
    assert np.hypot(*(bent[:7, :2] - turn[:7, :2]).T).max() < 0.2 and np.abs(bent[:7, 2] - angle[:7]).max() < 0.1
    change = _straight(25.0 * t)  # a lane change, 4 m in 3 s
    u = np.clip(t / 3.0, 0.0, 1.0)
    change[:, 1] = 4.0 * (3 * u**2 - 2 * u**3)
    assert np.abs(smooth_path(change).numpy()[:, 1] - change[:, 1]).max() < 0.2
    stopped = torch.zeros(2, 8, 3)  # standing still (batched): nothing moves, the model's heading stays
    stopped[..., 2] = 0.1
    torch.testing.assert_close(smooth_path(stopped), stopped.double())


@given(speed=st.floats(0.5, 40.0), heading=st.floats(-0.5, 0.5))
def test_smooth_path_leaves_a_steady_straight_plan_unchanged(speed, heading):
    # the ego came straight along its heading: a plan that goes on the same way, at any speed, is kept
    t = 0.5 * np.arange(1, 9)
    plan = _straight(speed * t)
    out = smooth_path(plan).numpy()
    np.testing.assert_allclose(out, plan, atol=1e-6)
    rotated = plan.copy()  # a straight plan that turns away from the heading at once is bent, not kept
    rotated[:, 0], rotated[:, 1], rotated[:, 2] = (speed * t * np.cos(heading), speed * t * np.sin(heading),
                                                     heading)
    if abs(heading) > 0.1:
        assert not np.allclose(smooth_path(rotated).numpy(), rotated, atol=1e-3)


def test_sample_bev_matches_grid_sample_and_pixel_convention():
    feats = torch.randn(2, 3, 32, 32)
    xy = torch.rand(2, 17, 2) * torch.tensor([70.0, 70.0]) - torch.tensor([20.0, 35.0])
    from simdrive.agents.diffvla.model import bev_grid
    ref = torch.nn.functional.grid_sample(feats, bev_grid(xy)[:, :, None], align_corners=False)[..., 0]
    torch.testing.assert_close(sample_bev(feats, xy), ref.transpose(1, 2), atol=1e-5, rtol=1e-5)
    # the centre of cell (row 0, column 0) is x = 48 - 1, y = 32 - 1 at 2 m cells of the 32 x 32 map
    one = torch.zeros(1, 1, 32, 32)
    one[0, 0, 0, 0] = 1.0
    assert sample_bev(one, torch.tensor([[[47.0, 31.0]]])).item() == pytest.approx(1.0)


# -- the model -------------------------------------------------------------------------------------
def test_shapes_losses_and_budget(fitted):
    model = _model(fitted)
    counts = model.parameter_counts()
    assert 1_000_000 <= counts["total"] <= 3_000_000
    assert 300_000 <= counts["vlm"] <= 600_000
    batch, labels = _batch(3), _labels(3)
    total, parts = model.loss(batch, labels, _decisions(3))
    assert torch.isfinite(total)
    assert {"cls_0", "reg_0", "cls_1", "reg_1", "seg"} <= set(parts)
    assert all(torch.isfinite(v) for v in parts.values())
    plan = model.plan(batch)
    assert plan.shape == (3, 8, 3) and torch.isfinite(plan).all()
    torch.testing.assert_close(model.plan(batch), plan)  # deterministic inference


def test_lateral_weight_scales_the_ego_y_error_alone(fitted):
    model = _model(fitted, perturb=True)
    model.train()
    batch, labels, decisions = _batch(4), _labels(4), _decisions(4)

    def regression(weight, target=labels["target"]):
        parts = model.loss(batch, {**labels, "target": target}, decisions, torch.Generator().manual_seed(3),
                           lateral_weight=weight)[1]
        return float(parts["reg_0"] + parts["reg_1"])

    zero, one, three = regression(0.0), regression(1.0), regression(3.0)
    assert three - one == pytest.approx(2 * (one - zero), rel=1e-4) and one > zero  # linear: y's term, scaled
    # the y term is the y error: a target whose y is off by 1 m more everywhere adds to it alone
    shifted = labels["target"].clone()
    shifted[..., 1] += 1.0
    assert regression(0.0, shifted) == pytest.approx(zero, rel=1e-6)


def test_optimisation_lowers_loss(fitted):
    model = _model(fitted, branch_dropout=0.0)
    batch, labels, decisions = _batch(8), _labels(8), _decisions(8)

    def loss():
        return model.loss(batch, labels, decisions, generator=torch.Generator().manual_seed(3))[0]

    before = loss().item()
    opt = torch.optim.AdamW(model.parameters(), lr=5e-4)
    for _ in range(8):
        opt.zero_grad()
        loss().backward()
        opt.step()
    after = loss().item()
    assert after < 0.8 * before, (before, after)


def test_use_sparse_off_ignores_agents_and_map(fitted):
    model = _model(fitted, perturb=True, use_sparse=False)
    batch = _batch(2)
    other = dict(batch, agents=_batch(2, seed=5)["agents"], map_points=_batch(2, seed=5)["map_points"])
    decisions = _decisions(2)
    torch.testing.assert_close(model.plan(batch, decisions), model.plan(other, decisions))
    model.set_variant(use_sparse=True)  # the same weights see them when switched on
    assert not torch.allclose(model.plan(batch, decisions), model.plan(other, decisions))


def test_use_vlm_off_ignores_decisions(fitted):
    model = _model(fitted, perturb=True, use_vlm=False)
    batch = _batch(2)
    a = model.plan(batch, (torch.tensor([0, 1]), torch.tensor([0, 2])))
    b = model.plan(batch, (torch.tensor([3, 2]), torch.tensor([4, 1])))
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(model.plan(batch), a)
    model.set_variant(use_vlm=True)
    assert not torch.allclose(model.plan(batch, (torch.tensor([0, 1]), torch.tensor([0, 2]))),
                              model.plan(batch, (torch.tensor([3, 2]), torch.tensor([4, 1]))))


def test_use_dense_off_has_no_seg_loss(fitted):
    model = _model(fitted, perturb=True, use_dense=False)
    batch = _batch(2)
    other = dict(batch, bev=_batch(2, seed=7)["bev"])
    _, parts = model.loss(batch, _labels(2), _decisions(2))
    assert "seg" not in parts
    torch.testing.assert_close(model.plan(batch, _decisions(2)), model.plan(other, _decisions(2)))
    model.set_variant(use_dense=True)
    assert not torch.allclose(model.plan(batch, _decisions(2)), model.plan(other, _decisions(2)))


def test_no_nan_without_agents_or_map(fitted):
    model = _model(fitted, branch_dropout=0.5)
    batch = _batch(4)
    batch["agents"] = torch.zeros_like(batch["agents"])
    batch["map_points"] = torch.zeros_like(batch["map_points"])
    batch["map_mask"] = torch.zeros_like(batch["map_mask"])
    total, _ = model.loss(batch, _labels(4), _decisions(4))
    total.backward()
    assert torch.isfinite(total)
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    assert torch.isfinite(model.plan(batch)).all()


def test_branch_dropout_never_drops_sparse_and_dense_together(fitted):
    model = _model(fitted, branch_dropout=0.9)
    model.train()
    keep_vlm, keep_sparse, keep_dense = model._keep_masks(5000, "cpu", torch.Generator().manual_seed(0))
    assert (keep_sparse | keep_dense).all()
    assert 0.05 < keep_vlm.float().mean() < 0.15
    model.eval()
    assert all(m.all() for m in model._keep_masks(10, "cpu", None))


def test_oracle_requires_decisions(fitted):
    model = _model(fitted, oracle_decisions=True)
    with pytest.raises(ValueError, match="oracle"):
        model.plan(_batch(1))
    assert model.plan(_batch(1), (torch.tensor([2]), torch.tensor([1]))).shape == (1, 8, 3)


def _map(*polylines):
    """A one-sample map input of (type index, points (P, 2)) polylines, resampled to 20 points."""
    points, types = torch.zeros(1, 48, 20, 2), torch.zeros(1, 48, dtype=torch.long)
    mask = torch.zeros(1, 48, dtype=torch.bool)
    for row, (kind, line) in enumerate(polylines):
        line = np.asarray(line, dtype=np.float64)
        s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(line, axis=0).T))]
        grid = np.linspace(0.0, s[-1], 20)
        points[0, row] = torch.as_tensor(np.stack([np.interp(grid, s, line[:, 0]), np.interp(grid, s, line[:, 1])], -1))
        types[0, row], mask[0, row] = kind, True
    return points, types, mask


CENTERLINE, ROUTE = 0, 6


def test_lane_pose_reads_the_ego_against_the_nearest_lane_heading_its_way():
    tilt = math.atan(0.05)
    ahead = [[-30.0, -0.8 - 30 * 0.05], [60.0, -0.8 + 60 * 0.05]]  # passes 0.8 m to the right, turned left
    oncoming = [[60.0, 0.3], [-30.0, 0.3]]  # nearer, but heading the other way: not the ego's lane
    right_far = [[-30.0, -4.5], [60.0, -4.5]]
    route = [[-30.0, 3.0], [60.0, 3.0]]
    pose = lane_pose(*_map((CENTERLINE, oncoming), (CENTERLINE, right_far), (CENTERLINE, ahead), (ROUTE, route)))
    offset = 0.8 * math.cos(tilt)  # perpendicular to the lane, left of it positive
    torch.testing.assert_close(pose[0], torch.tensor([offset * 0.5, tilt * 5, 1.0, -3.0 * 0.25, 0.0, 1.0]),
                               atol=1e-4, rtol=0)
    # on a left curve of radius 21 m passing 1 m right of the ego: the nearest segment, to the chord error
    angles = np.linspace(-0.6, 1.2, 200)
    curve = np.stack([21.0 * np.sin(angles), 20.0 - 21.0 * np.cos(angles)], -1)
    pose = lane_pose(*_map((CENTERLINE, curve)))
    assert float(pose[0, 0]) * 2 == pytest.approx(1.0, abs=0.1) and abs(float(pose[0, 1])) / 5 < 0.1
    # nothing heading the ego's way, no route: zeros, flagged
    assert torch.equal(lane_pose(*_map((CENTERLINE, oncoming)))[0], torch.zeros(6))


@given(shift=st.floats(-3.0, 3.0), turn=st.floats(-0.6, 0.6))
def test_lane_pose_offset_follows_the_lane_moved_sideways(shift, turn):
    line = np.array([[-30.0, 0.0], [60.0, 0.0]]) @ np.array([[math.cos(turn), math.sin(turn)],
                                                            [-math.sin(turn), math.cos(turn)]])
    line[:, 1] += shift / math.cos(turn)  # the lane's line moved `shift` metres across itself
    pose = lane_pose(*_map((CENTERLINE, line)))[0]
    assert float(pose[0]) == pytest.approx(-shift * 0.5, abs=1e-3)
    assert float(pose[1]) == pytest.approx(turn * 5, abs=1e-4) and float(pose[2]) == 1.0


def test_lane_token_counts_only_with_the_sparse_branch(fitted):
    model = _model(fitted, perturb=True)  # the lane encoder starts at zero: plans as without a lane token
    batch = _batch(1)
    batch["map_points"], batch["map_types"], batch["map_mask"] = _map((CENTERLINE, [[-30.0, -1.0], [60.0, -1.0]]))
    decisions = _decisions(1)
    unread = model.plan(batch, decisions)
    torch.nn.init.normal_(model.lane_encoder.weight, std=0.5)
    assert not torch.allclose(model.plan(batch, decisions), unread)
    model.set_variant(use_sparse=False)
    without_sparse = model.plan(batch, decisions)
    torch.nn.init.zeros_(model.lane_encoder.weight)
    torch.testing.assert_close(model.plan(batch, decisions), without_sparse)


# -- the mini-VLM ----------------------------------------------------------------------------------
def test_parse_answer_round_trip_and_errors():
    for i in range(len(LONGITUDINAL)):
        for j in range(len(LATERAL)):
            assert parse_answer(format_answer(i, j)) == (i, j)
    assert parse_answer("  decelerate ,left_change. ") == (2, 1)
    for bad in ("", "KEEP", "KEEP STRAIGHT", "FAST, STRAIGHT", "KEEP, UP", "KEEP, STRAIGHT, STOP"):
        with pytest.raises(ValueError, match="unparseable"):
            parse_answer(bad)


def test_minivlm_decision_logits_are_greedy_decoding_one_token_at_a_time():
    torch.manual_seed(1)
    vlm = MiniVLM(prompt_vocab_size=64, d_model=32, layers=1).eval()
    for parameter in vlm.parameters():  # away from the initialisation, so that the answers differ per sample
        parameter.data.add_(torch.randn_like(parameter))
    batch = _batch(16, seed=5)
    long_logits, lat_logits = vlm.decision_logits(batch["camera"], batch["prompt"])
    with torch.no_grad():
        memory, mask = vlm.encode(batch["camera"], batch["prompt"])
        prefix = torch.full((16, 1), BOS)
        step_one = vlm.decode_logits(prefix, memory, mask)[:, -1, list(LONG_IDS)]
        word = step_one.argmax(-1) + LONG_IDS[0]
        prefix = torch.stack([prefix[:, 0], word, torch.full_like(word, COMMA)], dim=1)
        step_two = vlm.decode_logits(prefix, memory, mask)[:, -1, list(LAT_IDS)]
    torch.testing.assert_close(long_logits, step_one, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(lat_logits, step_two, rtol=1e-5, atol=1e-5)
    assert len(set(step_one.argmax(-1).tolist())) > 1  # the rows took different longitudinal words


def test_minivlm_loss_decide_and_adapter():
    torch.manual_seed(0)
    weights = answer_class_weights(np.array([0] * 90 + [1] * 5 + [2] * 5), np.array([0] * 95 + [1] * 5))
    vlm = MiniVLM(prompt_vocab_size=64, d_model=96, layers=3, class_weights=weights)
    assert weights[list(range(3, 7))].tolist()[0] < weights[4].item()  # rare classes weigh more
    batch = _batch(4)
    loss = vlm.loss(batch["camera"], batch["prompt"], torch.tensor([0, 1, 2, 3]), torch.tensor([0, 1, 2, 4]))
    assert torch.isfinite(loss)
    long_idx, lat_idx = vlm.decide(batch["camera"], batch["prompt"])
    assert long_idx.shape == (4,) and lat_idx.shape == (4,)
    assert 0 <= long_idx.min() and long_idx.max() < 4 and 0 <= lat_idx.min() and lat_idx.max() < 5
    palette = np.asarray(CAMERA_PALETTE, dtype=np.uint8)
    image = palette[batch["camera"][0].numpy()]
    adapter = MiniVLMAdapter(vlm, lambda text: batch["prompt"][0].numpy())
    text = adapter.answer([image], "take the exit on the right")
    assert parse_answer(text) == (int(long_idx[0]), int(lat_idx[0]))


def test_blend_poses_goes_the_short_way_round_and_redistribute_blends_the_progress():
    start = torch.tensor([[[0.0, 0.0, 3.1], [10.0, 0.0, 0.0]]])
    end = torch.tensor([[[2.0, 4.0, -3.1], [10.0, 2.0, 0.5]]])
    half = blend_poses(start, end, torch.tensor([0.5]))
    assert half[0, 0, :2].tolist() == [1.0, 2.0] and half[0, 1, 2] == pytest.approx(0.25)
    assert abs(float(half[0, 0, 2])) == pytest.approx(3.1 + (2 * np.pi - 6.2) / 2)  # across +-pi, not through 0
    torch.testing.assert_close(blend_poses(start, end, torch.tensor([0.0])), start)
    x = torch.linspace(2.0, 40.0, 8, dtype=torch.float64)
    path = torch.stack([x, torch.zeros(8, dtype=torch.float64), torch.zeros(8, dtype=torch.float64)], -1)[None]
    speed, braking = torch.tensor([10.0], dtype=torch.float64), (torch.tensor([-5.0]), torch.tensor([-1.0]))
    free, bounded = redistribute(path, 1.0, speed), redistribute(path, 1.0, speed, braking)
    middle = redistribute(path, 1.0, speed, braking, strength=torch.tensor([0.5]))
    torch.testing.assert_close(middle[..., 0], (free[..., 0] + bounded[..., 0]) / 2)  # straight: x is the progress
    torch.testing.assert_close(redistribute(path, 1.0, speed, braking, strength=torch.tensor([1.0])), bounded)


@pytest.mark.parametrize("switches", [{}, {"use_vlm": False}, {"use_sparse": False}, {"use_dense": False},
                                      {"guidance_margin": 0.0}])
def test_traced_inference_plans_exactly_as_eager(fitted, switches):
    eager = _model(fitted, perturb=True, **switches).eval()
    traced = _model(fitted, perturb=True, **switches).trace_inference()
    for batch in (_batch(1), _batch(3, seed=4), _batch(1, seed=5)):  # graphs traced at batch 1 serve batch 3
        with torch.no_grad():
            decisions, strength = eager.decide_with_strength(batch)
            again, strength_again = traced.decide_with_strength(batch)
        assert all(torch.equal(a, b) for a, b in zip(decisions, again, strict=True))
        assert (strength is None and strength_again is None) or torch.equal(strength, strength_again)
        last = lambda candidates, scores: torch.full((scores.shape[0],), scores.shape[1] - 1)  # noqa: E731
        assert torch.equal(eager.plan(batch), traced.plan(batch))
        assert torch.equal(eager.plan(batch, decisions, choose=last, strength=strength),
                           traced.plan(batch, decisions, choose=last, strength=strength))
        forced = _decisions(len(batch["ego_status"]))
        assert torch.equal(eager.plan(batch, forced), traced.plan(batch, forced))
    assert traced._graphs  # the plans above did come from graphs


def test_traced_inference_ends_with_training_and_survives_pickling(fitted):
    import pickle

    model = _model(fitted, perturb=True).trace_inference()
    batch = _batch(2)
    plan = model.plan(batch)
    assert torch.equal(pickle.loads(pickle.dumps(model)).plan(batch), plan)  # a copy traces its own graphs
    model.train()
    with torch.no_grad():
        for layer in model.layers:
            layer.reg_head[-1].bias.add_(0.5)
    model.eval()
    assert model._graphs is None
    assert not torch.allclose(model.plan(batch), plan)  # eager again: the changed weights count
