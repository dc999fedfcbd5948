"""DiffVLA's training pipeline on a tiny collected dataset: both stages run, the planner learns from the frozen
VLM's predicted decisions (never the labels), the checkpoint carries its metadata and loads strictly."""

import json

import pytest
import torch
from simdrive.agents.diffvla import checkpoint
from simdrive.agents.diffvla.agent import load_diffvla, load_ego_mlp
from simdrive.agents.diffvla.config import DiffVLAConfig
from simdrive.agents.diffvla.dataset import collect
from simdrive.agents.diffvla.model import DiffVLA
from simdrive.agents.diffvla.train import train_diffvla, train_ego_mlp
from simdrive.agents.diffvla.vlm import MiniVLM

TINY = DiffVLAConfig(d_model=32, heads=2, bev_channels=16, vlm_d_model=32, vlm_layers=1, vlm_epochs=1,
                     planner_epochs=2, vlm_batch=32, planner_batch=16)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return collect("navtest-mini", tmp_path_factory.mktemp("data") / "mini", workers=1, limit=3)


def test_stage_two_trains_on_the_frozen_vlms_predictions_not_the_labels(data, tmp_path, monkeypatch):
    # A VLM that always answers (STOP, LEFT_TURN): decisions the labels of these highway scenes never hold.
    monkeypatch.setattr(MiniVLM, "decide", lambda self, camera, prompt: (
        torch.full((len(camera),), 3, dtype=torch.long), torch.full((len(camera),), 3, dtype=torch.long)))
    seen = []
    original = DiffVLA.loss

    def spy(self, batch, labels, decisions, generator=None):
        seen.append((decisions, labels["longitudinal"], labels["lateral"]))
        return original(self, batch, labels, decisions, generator)

    monkeypatch.setattr(DiffVLA, "loss", spy)
    train_diffvla(data, tmp_path / "model.pt", TINY, threads=1, progress=False)
    assert seen
    for (longitudinal, lateral), _, _ in seen:
        assert (longitudinal == 3).all() and (lateral == 3).all()
    assert not any(((lon == 3) & (lat == 3)).all() for _, lon, lat in seen)  # the labels were something else


def test_training_writes_a_checkpoint_with_its_metadata_that_loads(data, tmp_path):
    path = train_diffvla(data, tmp_path / "model.pt", TINY, threads=1, progress=False)
    model, config = load_diffvla(path)
    assert config == TINY
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["data"]["split"] == "navtest-mini" and meta["seed"] == 0 and meta["commit"]
    sources = meta["data"]["label_sources"]  # which labels came from where
    assert sources["pdm_closed"]["samples"] > 0 and sources["human"]["samples"] > sources["pdm_closed"]["samples"]
    assert [row["epoch"] for row in meta["planner"]["curve"]] == [1, 2]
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
