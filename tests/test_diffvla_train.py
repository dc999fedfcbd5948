"""DiffVLA's training pipeline on a tiny collected dataset: the three stages run, stage 2 learns from the frozen
VLM's predicted decisions (never the labels), stage 3 from the labels for a share of its samples, with rare
decisions drawn more often; the checkpoint carries its metadata and loads strictly."""

import json

import numpy as np
import pytest
import torch
from simdrive.agents.diffvla import checkpoint
from simdrive.agents.diffvla.agent import load_diffvla, load_ego_mlp
from simdrive.agents.diffvla.config import DiffVLAConfig
from simdrive.agents.diffvla.dataset import DiffVLADataset, collect
from simdrive.agents.diffvla.model import DiffVLA
from simdrive.agents.diffvla.train import _grown, decision_weights, train_diffvla, train_ego_mlp, with_share
from simdrive.agents.diffvla.vlm import MiniVLM

TINY = DiffVLAConfig(d_model=32, heads=2, bev_channels=16, vlm_d_model=32, vlm_layers=1, vlm_epochs=1,
                     planner_epochs=2, vlm_batch=32, planner_batch=16, guidance_epochs=1)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return collect("navtest-mini", tmp_path_factory.mktemp("data") / "mini", workers=1, limit=3)


class Calls(list):
    """(decisions, longitudinal labels, lateral labels) of each training loss call; `lateral_weights` beside."""

    lateral_weights: list


@pytest.fixture
def seen(monkeypatch):
    """The (decisions, longitudinal labels, lateral labels) of every training loss call, with a VLM that always
    answers (STOP, LEFT_TURN): decisions the labels of these highway scenes never hold."""
    monkeypatch.setattr(MiniVLM, "decide", lambda self, camera, prompt: (
        torch.full((len(camera),), 3, dtype=torch.long), torch.full((len(camera),), 3, dtype=torch.long)))
    calls = Calls()
    calls.lateral_weights = []
    original = DiffVLA.loss

    def spy(self, batch, labels, decisions, generator=None, lateral_weight=1.0):
        if generator is None:  # validation passes its own generator
            calls.append((decisions, labels["longitudinal"], labels["lateral"]))
            calls.lateral_weights.append(lateral_weight)
        return original(self, batch, labels, decisions, generator, lateral_weight)

    monkeypatch.setattr(DiffVLA, "loss", spy)
    return calls


def test_stages_two_and_three_train_on_the_frozen_vlms_predictions_not_the_labels(data, tmp_path, seen):
    path = train_diffvla(data, tmp_path / "model.pt", TINY, threads=1, progress=False)
    assert json.loads(path.with_suffix(".json").read_text())["guidance"]["curve"] and seen  # stage 3 ran too
    for (longitudinal, lateral), _, _ in seen:
        assert (longitudinal == 3).all() and (lateral == 3).all()
    assert not any(((lon == 3) & (lat == 3)).all() for _, lon, lat in seen)  # the labels were something else


def test_stage_three_conditions_a_share_of_its_samples_on_the_labels(data, tmp_path, seen):
    config = TINY.replace(planner_epochs=0, guidance_epochs=2, guidance_label_rate=0.5)
    train_diffvla(data, tmp_path / "model.pt", config, threads=1, progress=False)
    longitudinal = torch.cat([decisions[0] for decisions, _, _ in seen])
    lateral = torch.cat([decisions[1] for decisions, _, _ in seen])
    labels = (torch.cat([lon for _, lon, _ in seen]), torch.cat([lat for _, _, lat in seen]))
    from_vlm = (longitudinal == 3) & (lateral == 3)
    from_labels = (longitudinal == labels[0]) & (lateral == labels[1])
    assert not (from_vlm & from_labels).any() and (from_vlm | from_labels).all()
    assert 0.3 < float(from_labels.float().mean()) < 0.7  # about guidance_label_rate


def test_stage_three_draws_the_recovery_share_and_weighs_the_lateral_error(data, tmp_path, seen):
    config = TINY.replace(planner_epochs=1, guidance_epochs=1, guidance_recovery_share=0.6,
                          guidance_lateral_weight=4.0)
    path = train_diffvla(data, tmp_path / "model.pt", config, threads=1, progress=False)
    half = len(seen) // 2  # one epoch of stage 2, then one of stage 3, as many batches each
    assert set(seen.lateral_weights[:half]) == {1.0} and set(seen.lateral_weights[half:]) == {4.0}
    drawn = json.loads(path.with_suffix(".json").read_text())["guidance"]["drawn"]["source"]
    assert drawn["pdm_closed"]["samples"] < 0.4 and 0.45 < drawn["pdm_closed"]["drawn"] < 0.75


def test_with_share_gives_the_chosen_samples_their_share():
    weights = np.array([1.0, 2.0, 3.0, 4.0])
    chosen = np.array([True, False, False, False])
    shared = with_share(weights, chosen, 0.5)
    assert shared[chosen].sum() == pytest.approx(shared[~chosen].sum()) and (shared[~chosen] == weights[1:]).all()
    assert (with_share(weights, np.zeros(4, bool), 0.5) == weights).all()  # nothing to scale
    with pytest.raises(ValueError, match="share"):
        with_share(weights, chosen, 1.0)


def test_rare_decisions_are_drawn_more_often_within_the_cap():
    longitudinal = np.array([0] * 90 + [3] * 9 + [1])
    lateral = np.array([0] * 90 + [0] * 9 + [2])
    weights = decision_weights(longitudinal, lateral, balance=0.5, max_weight=5.0)
    assert weights[0] == 1.0  # the commonest pair
    assert weights[90] == pytest.approx(np.sqrt(90 / 9))  # (frequency ratio) ** balance
    assert weights[-1] == 5.0  # sqrt(90) > 5: capped
    assert (decision_weights(longitudinal, lateral, balance=0.0, max_weight=5.0) == 1.0).all()  # no balancing


def test_stage_three_on_top_of_a_checkpoint_keeps_its_vlm_and_stage_two_metadata(data, tmp_path):
    first = train_diffvla(data, tmp_path / "first.pt", TINY.replace(guidance_epochs=0), threads=1, progress=False)
    asked = TINY.replace(guidance_epochs=2, guidance_lr=1e-3, d_model=64)  # the architecture comes from `init`
    second = train_diffvla(data, tmp_path / "second.pt", asked, threads=1, progress=False, init=first)
    (before, _), (after, config) = load_diffvla(first), load_diffvla(second)
    assert config == TINY.replace(guidance_epochs=2, guidance_lr=1e-3)
    old, new = before.state_dict(), after.state_dict()
    assert all(torch.equal(old[name], new[name]) for name in old if name.startswith("vlm.") or name == "anchors")
    assert any(not torch.equal(old[name], new[name]) for name in old if name.startswith("layers."))
    meta_before = json.loads(first.with_suffix(".json").read_text())
    meta = json.loads(second.with_suffix(".json").read_text())
    assert meta["init"]["path"] == str(first) and meta["planner"] == meta_before["planner"]
    assert [row["epoch"] for row in meta["guidance"]["curve"]] == [1, 2]
    assert meta["guidance"]["drawn"]["lateral"].keys() == meta_before["vlm"]["val_f1"]["lateral"].keys()


def test_stage_three_grows_a_lane_token_onto_a_checkpoint_without_one(data, tmp_path):
    old = train_diffvla(data, tmp_path / "old.pt", TINY.replace(lane_token=False, guidance_epochs=0), threads=1,
                        progress=False)
    payload = checkpoint.read(old, "diffvla")
    del payload["config"]["lane_token"]  # as checkpoints from before the field were written
    torch.save(payload, old)
    before, stored = load_diffvla(old)
    assert not stored.lane_token and not hasattr(before, "lane_encoder")
    grown = _grown(before, stored.replace(lane_token=True))
    batch = {key: torch.as_tensor(value) for key, value in DiffVLADataset(data).batch(np.arange(4))[0].items()}
    assert grown.lane_encoder.weight.abs().sum() == 0 and torch.equal(grown.plan(batch), before.plan(batch))
    on_top = train_diffvla(data, tmp_path / "grown.pt", TINY, threads=1, progress=False, init=old)
    after, config = load_diffvla(on_top)
    assert config.lane_token and after.lane_encoder.weight.abs().sum() > 0  # it trained
    assert json.loads(on_top.with_suffix(".json").read_text())["init"]["grown"] == ["lane_token"]
    kept = before.state_dict()
    assert all(torch.equal(kept[name], after.state_dict()[name]) for name in kept if name.startswith("vlm."))


def test_all_three_stages_equal_stage_three_on_top_of_the_saved_stage_two(data, tmp_path):
    # `make train` and `simdrive train diffvla_gt --init <its stages 1 and 2>` give the same model
    whole = train_diffvla(data, tmp_path / "whole.pt", TINY, threads=1, progress=False)
    stage_two = train_diffvla(data, tmp_path / "two.pt", TINY.replace(guidance_epochs=0), threads=1, progress=False)
    on_top = train_diffvla(data, tmp_path / "three.pt", TINY, threads=1, progress=False, init=stage_two)
    (first, _), (second, _) = load_diffvla(whole), load_diffvla(on_top)
    for name, tensor in first.state_dict().items():
        assert torch.equal(tensor, second.state_dict()[name]), name


def test_relabel_retrains_stage_one_as_from_scratch_under_the_kept_stage_two(data, tmp_path):
    # labels unchanged: the relabelled VLM is the one a run from scratch trains, so the whole model is that run's
    whole = train_diffvla(data, tmp_path / "whole.pt", TINY, threads=1, progress=False)
    stage_two = train_diffvla(data, tmp_path / "two.pt", TINY.replace(guidance_epochs=0, vlm_epochs=2), threads=1,
                              progress=False)  # a different VLM than `whole`'s
    relabelled = train_diffvla(data, tmp_path / "three.pt", TINY, threads=1, progress=False, init=stage_two,
                               relabel=True)
    (first, _), (second, _), (kept, _) = load_diffvla(whole), load_diffvla(relabelled), load_diffvla(stage_two)
    vlm = [name for name in first.state_dict() if name.startswith("vlm.")]
    assert any(not torch.equal(kept.state_dict()[name], first.state_dict()[name]) for name in vlm)
    assert all(torch.equal(first.state_dict()[name], second.state_dict()[name]) for name in vlm)
    meta = json.loads(relabelled.with_suffix(".json").read_text())
    assert meta["init"]["relabel"] is True
    assert meta["vlm"] == json.loads(whole.with_suffix(".json").read_text())["vlm"]
    with pytest.raises(ValueError, match="needs `init`"):
        train_diffvla(data, tmp_path / "four.pt", TINY, threads=1, progress=False, relabel=True)


def test_a_vlm_only_relabel_keeps_the_planner_and_its_stage_three(data, tmp_path):
    parent = train_diffvla(data, tmp_path / "parent.pt", TINY, threads=1, progress=False)
    relabelled = train_diffvla(data, tmp_path / "vlm.pt", TINY.replace(guidance_epochs=0, vlm_epochs=2), threads=1,
                               progress=False, init=parent, relabel=True)
    (old, old_config), (new, new_config) = load_diffvla(parent), load_diffvla(relabelled)
    assert new_config == old_config.replace(vlm_epochs=2)  # stage 3's settings stay the parent's
    changed = {name for name, tensor in new.state_dict().items() if not torch.equal(tensor, old.state_dict()[name])}
    assert changed and all(name.startswith("vlm.") for name in changed)
    old_meta, new_meta = (json.loads(p.with_suffix(".json").read_text()) for p in (parent, relabelled))
    assert new_meta["guidance"] == old_meta["guidance"] and new_meta["vlm"] != old_meta["vlm"]


def test_training_writes_a_checkpoint_with_its_metadata_that_loads(data, tmp_path):
    path = train_diffvla(data, tmp_path / "model.pt", TINY, threads=1, progress=False)
    model, config = load_diffvla(path)
    assert config == TINY
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["data"]["split"] == "navtest-mini" and meta["seed"] == 0 and meta["commit"]
    sources = meta["data"]["label_sources"]  # which labels came from where
    assert sources["pdm_closed"]["samples"] > 0 and sources["human"]["samples"] > sources["pdm_closed"]["samples"]
    assert [row["epoch"] for row in meta["planner"]["curve"]] == [1, 2]
    assert [row["epoch"] for row in meta["guidance"]["curve"]] == [1]
    assert {"val_loss", "val_ade", "val_fde", "train_loss"} <= set(meta["planner"]["curve"][-1])
    assert set(meta["vlm"]["val_f1"]["longitudinal"]) == {"KEEP", "ACCELERATE", "DECELERATE", "STOP"}
    assert meta["anchors_digest"] == checkpoint.array_digest(model.anchors.numpy())
    assert (tmp_path / "model_training.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # the curves, plotted
    # seeded: the same data, config and seed give the same weights
    again, _ = load_diffvla(train_diffvla(data, tmp_path / "again.pt", TINY, threads=1, progress=False))
    for name, tensor in model.state_dict().items():
        assert torch.equal(tensor, again.state_dict()[name]), name


def test_ego_mlp_training_lowers_its_loss_and_loads(data, tmp_path):
    path = train_ego_mlp(data, tmp_path / "ego.pt", epochs=30, batch=16, threads=1, progress=False)
    curve = json.loads(path.with_suffix(".json").read_text())["curve"]
    assert curve[-1]["train_loss"] < 0.5 * curve[0]["train_loss"]
    assert isinstance(load_ego_mlp(path), torch.nn.Module)


class Interrupted(Exception):
    pass


def test_an_interrupted_run_goes_on_from_its_last_epoch_and_ends_with_the_same_weights(data, tmp_path, monkeypatch):
    """A session that ends mid-training: run again with the same arguments, the finished stages and epochs are
    not redone and the checkpoint is the one an uninterrupted run makes."""
    from simdrive.agents.diffvla import train as train_module

    config = TINY.replace(vlm_epochs=1, planner_epochs=2, guidance_epochs=2)
    whole = train_diffvla(data, tmp_path / "whole.pt", config, threads=1, progress=False)
    original, calls = train_module.Trainer.validate, []

    def stop_in_stage_three(self, model, decided):
        calls.append(1)
        if len(calls) == 4:  # planner epochs 1 and 2, guidance epoch 1 done: stop in guidance epoch 2
            raise Interrupted
        return original(self, model, decided)

    monkeypatch.setattr(train_module.Trainer, "validate", stop_in_stage_three)
    out = tmp_path / "resumed.pt"
    with pytest.raises(Interrupted):
        train_diffvla(data, out, config, threads=1, progress=False)
    saved = sorted(path.name for path in (tmp_path / "resumed.pt.resume").iterdir())
    assert saved == ["guidance-epoch.pt", "planner.pt", "vlm.pt"] and not out.exists()
    monkeypatch.setattr(train_module.Trainer, "train_vlm", lambda *a: pytest.fail("stage 1 ran again"))
    monkeypatch.setattr(train_module.Trainer, "validate", original)
    resumed = train_diffvla(data, out, config, threads=1, progress=False)
    assert not (tmp_path / "resumed.pt.resume").exists()
    a, b = checkpoint.read(whole, "diffvla"), checkpoint.read(resumed, "diffvla")
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    curves = [json.loads(p.with_suffix(".json").read_text())["guidance"]["curve"] for p in (whole, resumed)]
    assert curves[0] == curves[1]
