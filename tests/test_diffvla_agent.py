"""DiffVLA's checkpoints and agents: strict loading, the shipped models driving closed loop, no ground-truth
decisions at evaluation (except the oracle), batched inference equal to single plans."""

import numpy as np
import pytest
import torch
from simdrive.agents import load_agent
from simdrive.agents.diffvla import checkpoint
from simdrive.agents.diffvla.agent import (
    VARIANT_CLASSES,
    DiffVLAAgent,
    DiffVLANoVLM,
    DiffVLAOracle,
    EgoMLPAgent,
    load_diffvla,
    oracle_decisions,
)
from simdrive.agents.diffvla.config import DiffVLAConfig
from simdrive.agents.diffvla.features import PROMPT_VOCAB, decisions_from_future, features_from_snapshot
from simdrive.agents.diffvla.train import build_model
from simdrive.agents.diffvla.vocab import TrajectoryNormaliser
from simdrive.scenarios import split_scenes

from simdrive.rollout import agent_observation, run_closed_loop
from simdrive.world import World
from simdrive.world.human import record_human

TINY = DiffVLAConfig(d_model=32, heads=2, bev_channels=16, vlm_d_model=32, vlm_layers=1)


def _tiny_checkpoint(path, config=TINY, seed=0):
    rng = np.random.default_rng(seed)
    targets = np.cumsum(rng.uniform(0, 12, (200, 8, 3)), axis=1) * [1.0, 0.05, 0.01]
    anchors = targets[: config.anchors, :, :2].astype(np.float32)
    normaliser = TrajectoryNormaliser.fit(targets)
    torch.manual_seed(seed)
    model = build_model(config, anchors, normaliser)
    extra = {"anchors": torch.as_tensor(anchors), "normaliser": normaliser.to_dict(),
             "prompt_vocab": list(PROMPT_VOCAB)}
    return checkpoint.save(path, "diffvla", config.to_dict(), model, extra,
                           {"anchors_digest": checkpoint.array_digest(anchors)})


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return _tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


@pytest.fixture(scope="module")
def scene_snapshots():
    """Snapshots with the human's future of two navtest-mini scenes (t = 0 and t = 2 s)."""
    snapshots = []
    for scene in split_scenes("navtest-mini")[:2]:
        world = World.from_scene(scene)
        log = record_human(world)
        snapshots.append(world.snapshot(log.future(world.step_count)))
        for _ in range(20):
            world.step()
        snapshots.append(world.snapshot(log.future(world.step_count)))
    return snapshots


# -- checkpoints -------------------------------------------------------------------------------------
def test_a_saved_checkpoint_loads_back_to_the_same_weights(tiny):
    model, config = load_diffvla(tiny)
    assert config == TINY
    payload = torch.load(tiny, weights_only=True)
    for name, tensor in model.state_dict().items():
        assert torch.equal(tensor, payload["state_dict"][name]), name


def test_a_missing_checkpoint_names_the_file(tmp_path):
    with pytest.raises(checkpoint.CheckpointError, match="missing.pt: checkpoint not found"):
        load_diffvla(tmp_path / "missing.pt")


def test_a_truncated_checkpoint_is_a_clear_error(tiny, tmp_path):
    cut = tmp_path / "cut.pt"
    cut.write_bytes(tiny.read_bytes()[: tiny.stat().st_size // 2])
    with pytest.raises(checkpoint.CheckpointError, match="cut.pt: not a readable checkpoint"):
        load_diffvla(cut)


def test_a_checkpoint_of_another_kind_is_refused(tiny):
    with pytest.raises(checkpoint.CheckpointError, match="field 'kind' is 'diffvla', expected 'ego_mlp'"):
        checkpoint.read(tiny, "ego_mlp")


def test_a_checkpoint_of_another_architecture_is_refused(tiny):
    with pytest.raises(checkpoint.CheckpointError, match="field 'config' does not match: d_model: checkpoint 32"):
        load_diffvla(tiny, expected=TINY.replace(d_model=64))
    # inference switches may differ from the trained configuration
    load_diffvla(tiny, expected=TINY.replace(use_vlm=False))
    with pytest.raises(checkpoint.CheckpointError, match="d_model cannot change at inference"):
        load_diffvla(tiny, overrides={"d_model": 64})


def test_weights_of_another_shape_never_load_partially(tiny, tmp_path):
    payload = torch.load(tiny, weights_only=True)
    name = next(n for n in payload["state_dict"] if n.startswith("agent_mlp"))
    payload["state_dict"][name] = torch.zeros(3, 3)
    del payload["state_dict"][next(n for n in payload["state_dict"] if n.startswith("map_mlp"))]
    broken = tmp_path / "broken.pt"
    torch.save(payload, broken)
    with pytest.raises(checkpoint.CheckpointError, match=r"'state_dict' does not fit the model: missing map_mlp"):
        load_diffvla(broken)


def test_other_anchors_are_refused(tiny, tmp_path):
    payload = torch.load(tiny, weights_only=True)
    payload["extra"]["anchors"] = payload["extra"]["anchors"] + 1.0
    other = tmp_path / "other_anchors.pt"
    torch.save(payload, other)
    with pytest.raises(checkpoint.CheckpointError, match="does not match the anchors it was trained with"):
        load_diffvla(other)
    payload["extra"]["anchors"] = payload["extra"]["anchors"][:20]
    torch.save(payload, other)
    with pytest.raises(checkpoint.CheckpointError, match=r"has shape \(20, 8, 2\), expected \(32, 8, 2\)"):
        load_diffvla(other)


def test_the_shipped_checkpoints_load_weights_only_with_their_metadata():
    for kind in ("diffvla_gt", "ego_mlp"):
        path = checkpoint.shipped(kind)
        assert path.stat().st_size < 20e6
        payload = torch.load(path, map_location="cpu", weights_only=True)
        meta = payload["metadata"]
        assert meta["data"]["split"] == "navtrain" and meta["seed"] == 0 and meta["commit"]
        assert meta["data"]["label_sources"]["pdm_closed"]["samples"] > 0  # trained with recovery samples
        curve = meta["curve"] if kind == "ego_mlp" else meta["planner"]["curve"]
        assert curve[-1]["val_ade"] < curve[0]["val_ade"]  # it learned
    meta = torch.load(checkpoint.shipped("diffvla_gt"), weights_only=True)["metadata"]
    assert set(meta["vlm"]["val_f1"]["lateral"]) == {"STRAIGHT", "LEFT_CHANGE", "RIGHT_CHANGE", "LEFT_TURN",
                                                     "RIGHT_TURN"}


# -- agents ------------------------------------------------------------------------------------------
def test_every_variant_and_ego_mlp_is_registered():
    for name in [*VARIANT_CLASSES, "ego_mlp"]:
        agent = load_agent(name)
        assert agent.name == name
    assert load_agent("diffvla_gt_sparse_only").config.use_dense is False
    assert load_agent("diffvla_gt_dense_only").config.use_sparse is False
    assert load_agent("diffvla_gt_no_decel").config.decelerate == 1.0
    assert load_agent("diffvla_gt_no_decel").config.smooth_speed is False


def test_the_shipped_diffvla_drives_two_scenes_closed_loop():
    agent = DiffVLAAgent()
    for scene in split_scenes("navtest-mini")[:2]:
        result = run_closed_loop(scene, agent)
        assert len(result.plans) >= 20
        assert all(np.isfinite(plan.poses).all() for plan in result.plans)
        assert result.collision_step is None and result.offroad_step is None, scene.token
        assert result.progress > 0.5 * result.route_length or result.progress > 100.0, scene.token


def test_evaluation_never_feeds_ground_truth_decisions(tiny, scene_snapshots, monkeypatch):
    seen = []
    for cls in (DiffVLAAgent, DiffVLANoVLM, DiffVLAOracle):
        agent = cls(checkpoint_path=tiny)
        observations = [agent_observation(snapshot, agent) for snapshot in scene_snapshots]
        if cls is not DiffVLAOracle:  # the scene an ordinary agent sees holds no human future
            assert all(o["snapshot"].human_future is None for o in observations)
        decide = agent.model.decide_with_strength  # what the agent hands the model to decide with
        monkeypatch.setattr(agent.model, "decide_with_strength", lambda batch, decisions=None, _decide=decide: (
            seen.append(decisions), _decide(batch, decisions))[1])
        agent.plan_batch(observations)
        if cls is DiffVLAOracle:
            truth = [oracle_decisions(s) for s in scene_snapshots]
            assert [tuple(int(d[i]) for d in seen[-1]) for i in range(len(truth))] == truth
        else:
            assert seen[-1] is None  # the model decides with its own VLM (or without decisions)


def test_oracle_decisions_are_the_labels_on_the_log_and_ignore_the_egos_offset_from_it(scene_snapshots):
    from dataclasses import replace

    from simdrive import frames
    from simdrive.types import Trajectory

    for snapshot in scene_snapshots:  # on the log: the label function itself
        future = snapshot.human_future.poses
        assert oracle_decisions(snapshot) == decisions_from_future(future, snapshot.ego.speed[-1], snapshot.map,
                                                                   snapshot.route, snapshot.ego_pose)
        # an ego placed 2 m to the left and 10 m behind (a stage-two start) sees the same log, the same decisions
        moved = frames.poses_to_world(np.array([[-10.0, 2.0, 0.0]]), snapshot.ego_pose)[0]
        logged = frames.poses_to_world(future, snapshot.ego_pose)
        ego = replace(snapshot.ego, pose=np.vstack([snapshot.ego.pose[:-1], moved]))
        displaced = replace(snapshot, ego=ego, human_future=Trajectory(frames.poses_to_local(logged, moved)))
        assert oracle_decisions(displaced) == oracle_decisions(snapshot)


def test_the_oracle_alone_is_privileged():
    others = [cls for name, cls in VARIANT_CLASSES.items() if name != "diffvla_gt_oracle"]
    assert DiffVLAOracle.privileged and not any(cls.privileged for cls in others)
    assert not EgoMLPAgent.privileged


def test_batched_plans_equal_single_plans(tiny, scene_snapshots):
    agent = DiffVLAAgent(checkpoint_path=tiny)
    observations = [agent_observation(snapshot, agent) for snapshot in scene_snapshots]
    batched = agent.plan_batch(observations)
    for observation, plan in zip(observations, batched, strict=True):
        np.testing.assert_allclose(agent.plan(observation).poses, plan.poses, atol=1e-4)


def test_ego_mlp_plans_from_ego_status_alone(scene_snapshots):
    from dataclasses import replace

    from simdrive.types import ObjectStates

    agent = EgoMLPAgent()
    snapshot = scene_snapshots[0]
    alone = replace(snapshot, objects=ObjectStates.empty())
    with_traffic, without = agent.plan_batch([{"snapshot": snapshot}, {"snapshot": alone}])
    np.testing.assert_array_equal(with_traffic.poses, without.poses)
    assert with_traffic.poses[-1, 0] > 20.0  # at highway speed it plans well ahead


def test_perception_noise_moves_the_agent_tokens_only_when_asked(scene_snapshots):
    from simdrive.agents.diffvla.features import PerceptionNoise, features_from_snapshot, noise_rng, parse_noise

    snapshot = scene_snapshots[0]
    noise = parse_noise(["position_sigma=0.5", "miss_probability=0.2"])
    assert noise == PerceptionNoise(position_sigma=0.5, miss_probability=0.2)
    clean = features_from_snapshot(snapshot)
    noisy = features_from_snapshot(snapshot, noise, noise_rng(snapshot.token, snapshot.step))
    again = features_from_snapshot(snapshot, noise, noise_rng(snapshot.token, snapshot.step))
    assert not np.array_equal(clean["agents"], noisy["agents"])
    np.testing.assert_array_equal(noisy["agents"], again["agents"])  # seeded by the frame
    np.testing.assert_array_equal(clean["bev"], noisy["bev"])  # the dense branch sees ground truth
    default, with_noise = DiffVLAAgent(), DiffVLAAgent(noise=PerceptionNoise(position_sigma=3.0))  # shipped model
    assert default.noise is None
    observations = [agent_observation(s, default) for s in scene_snapshots]
    assert any(not np.allclose(a.poses, b.poses) for a, b in zip(default.plan_batch(observations),
                                                                  with_noise.plan_batch(observations), strict=True))
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        parse_noise(["sigma=1"])


def test_an_external_vlm_plugs_in_through_the_text_interface(scene_snapshots):
    from simdrive.agents.diffvla.features import tokenize
    from simdrive.agents.diffvla.vlm import MiniVLMAdapter

    builtin = DiffVLAAgent(guidance_margin=0.0)  # text answers carry no margin: they steer at full strength
    observations = [agent_observation(s, builtin) for s in scene_snapshots]
    adapted = DiffVLAAgent(vlm=MiniVLMAdapter(builtin.model.vlm, tokenize))  # the mini-VLM, through text
    for a, b in zip(builtin.plan_batch(observations), adapted.plan_batch(observations), strict=True):
        np.testing.assert_allclose(a.poses, b.poses, atol=1e-5)

    class Asked:
        def __init__(self, answer):
            self.answer_text, self.prompts = answer, []

        def answer(self, images, prompt):
            assert images[0].shape == (64, 64, 3) and images[0].dtype == np.uint8
            self.prompts.append(prompt)
            return self.answer_text

    stopping = Asked("STOP, LEFT_TURN")
    plans = DiffVLAAgent(vlm=stopping).plan_batch(observations)
    assert len(stopping.prompts) == len(observations) and "speed" in stopping.prompts[0]
    assert any(not np.allclose(a.poses, b.poses) for a, b in zip(plans, builtin.plan_batch(observations), strict=True))
    with pytest.raises(ValueError, match="unparseable"):
        DiffVLAAgent(vlm=Asked("I would rather not say")).plan_batch(observations)


def test_the_protocol_hands_diffvla_no_human_future(tiny):
    from simdrive.eval.cache import build_scene_cache
    from simdrive.eval.protocol import evaluate_scene
    from simdrive.eval.settings import EvalSettings

    class Watched(DiffVLAAgent):
        seen: list = []

        def plan_batch(self, observations):
            type(self).seen.extend(o["snapshot"].human_future for o in observations)
            return super().plan_batch(observations)

    settings = EvalSettings(max_start_points=5)
    cache = build_scene_cache(split_scenes("navtest-mini")[0], settings)
    result = evaluate_scene(Watched(checkpoint_path=tiny), cache, settings)
    assert result.valid and len(Watched.seen) == 2 + len(cache.starts_now) + len(cache.starts_prev)
    assert all(future is None for future in Watched.seen)


def test_forcing_a_decision_changes_the_shipped_plan_as_it_should(scene_snapshots):
    """The counterfactual: the same scene planned with each longitudinal decision forced. STOP ends the plan
    below 2 m/s and shortens it; DECELERATE lies in between; the VLM's own KEEP leaves the planner's profile;
    ACCELERATE lengthens it when its bound is on (`guide_accelerate`; off by default: the VLM adds braking only)."""
    from simdrive.agents.diffvla.agent import _stack, guided_choice
    from simdrive.agents.diffvla.config import LONGITUDINAL

    agent = load_agent("diffvla_gt")
    snapshot = scene_snapshots[1]  # t = 2 s, driving
    batch = _stack([features_from_snapshot(snapshot)])
    lateral = agent.model.decide(batch)[1]
    ends, last_speed = {}, {}
    for name in (*LONGITUDINAL, "ACCELERATE guided"):
        model = load_agent("diffvla_gt", guide_accelerate=True).model if name.endswith("guided") else agent.model
        decisions = (torch.tensor([LONGITUDINAL.index(name.split()[0])]), lateral)
        plan = model.plan(batch, decisions, choose=guided_choice([snapshot], decisions))[0].double().numpy()
        ends[name] = np.hypot(*np.diff(np.r_[[[0.0, 0.0]], plan[:, :2]], axis=0).T).sum()
        last_speed[name] = np.hypot(*(plan[-1, :2] - plan[-2, :2])) / 0.5
    speed = snapshot.ego.speed[-1]
    assert speed > 5.0 and last_speed["STOP"] < max(2.0, speed - 5.0 * 3.75) + 0.1  # the last 0.5 s: as hard as allowed
    assert ends["STOP"] < 0.75 * ends["KEEP"] and ends["STOP"] < ends["DECELERATE"] < ends["KEEP"]
    # unguided, ACCELERATE reaches the plan through the command encoder only; guided, its bound adds metres
    assert ends["ACCELERATE guided"] > max(ends["KEEP"], ends["ACCELERATE"]) + 1.0
    unguided = load_agent("diffvla_gt", guided_choice=False).model.plan(batch, (torch.tensor([0]), lateral))
    keep = agent.model.plan(batch, (torch.tensor([0]), lateral))
    torch.testing.assert_close(keep, unguided)  # KEEP never overrules the planner's own profile


def test_forcing_a_lane_change_moves_the_plan_to_that_side(scene_snapshots):
    """The lateral counterfactual: with every anchor a candidate for the guided choice (`guided_candidates`
    = the number of anchors), forcing LEFT_CHANGE / RIGHT_CHANGE ends the plan a lane's share to that side of
    STRAIGHT's. (The shipped 4 candidates keep the plan close to the planner's own choice.)"""
    from simdrive.agents.diffvla.agent import _stack, guided_choice
    from simdrive.agents.diffvla.config import LATERAL

    agent = load_agent("diffvla_gt")
    snapshot = scene_snapshots[1]  # t = 2 s on a highway
    batch = _stack([features_from_snapshot(snapshot)])
    longitudinal = agent.model.decide(batch)[0]
    end_y = {}
    for name in ("STRAIGHT", "LEFT_CHANGE", "RIGHT_CHANGE"):
        decisions = (longitudinal, torch.tensor([LATERAL.index(name)]))
        choose = guided_choice([snapshot], decisions, candidates=agent.config.anchors)
        end_y[name] = float(agent.model.plan(batch, decisions, choose=choose)[0, -1, 1])
    assert end_y["LEFT_CHANGE"] > end_y["STRAIGHT"] + 1.5  # ego frame: y left
    assert end_y["RIGHT_CHANGE"] < end_y["STRAIGHT"] - 1.5


def _answer(monkeypatch, agent, longitudinal: str, lateral: str, margin: float):
    """Make the agent's VLM answer (longitudinal, lateral), each `margin` more probable than the runner-up."""
    from simdrive.agents.diffvla.config import LATERAL, LONGITUDINAL

    def logits(names, answer):
        p = np.full(len(names), (1.0 - margin) / len(names))
        p[names.index(answer)] += margin
        return torch.log(torch.tensor(p, dtype=torch.float32))[None]

    monkeypatch.setattr(agent.model.vlm, "decision_logits", lambda camera, prompt: (
        logits(LONGITUDINAL, longitudinal).expand(len(camera), -1), logits(LATERAL, lateral).expand(len(camera), -1)))


def test_guidance_strength_follows_the_vlms_margin(scene_snapshots, monkeypatch):
    """With `guidance_margin`, an answer barely ahead of its runner-up plans as if there were no VLM, one ahead
    by the margin or more as the answer itself, and one in between in between: an answer that changes between
    two frames no longer jumps the plan."""
    snapshot = scene_snapshots[1]  # t = 2 s, driving
    observation = [agent_observation(snapshot, load_agent("diffvla_gt"))]
    margin = 0.4
    plans = {}
    for label, answer_margin in (("none", 0.0), ("half", margin / 2), ("full", margin)):
        agent = load_agent("diffvla_gt", guidance_margin=margin)
        _answer(monkeypatch, agent, "STOP", "STRAIGHT", answer_margin)
        plans[label] = agent.plan_batch(observation)[0].poses
    no_vlm = load_agent("diffvla_gt_no_vlm").plan_batch(observation)[0].poses
    np.testing.assert_allclose(plans["none"], no_vlm, atol=1e-5)
    hard = load_agent("diffvla_gt", guidance_margin=0.0)  # every answer at full strength
    _answer(monkeypatch, hard, "STOP", "STRAIGHT", 0.01)
    np.testing.assert_allclose(plans["full"], hard.plan_batch(observation)[0].poses, atol=1e-5)
    length = {k: np.hypot(*np.diff(np.r_[[[0.0, 0.0]], v[:, :2]], axis=0).T).sum() for k, v in plans.items()}
    assert length["full"] + 1.0 < length["none"]  # STOP at full strength shortens the plan
    assert length["full"] < length["half"] < length["none"]
