"""Training the sensor DiffVLA (sensor_model.py) on a sensor collection (`simdrive collect --sensors`).

The planner and the guidance start from the ground-truth model's checkpoint (`init`, trained on the same scenes'
true tokens): what the sensor model must learn anew is to see. Two phases over one optimiser and schedule:

1. `perception_epochs`: the perception heads, the BEV segmentation and the camera VLM alone (their losses against
   the ground truth and the decision labels); the planner is not run.
2. `joint_epochs`: everything together, the planner on the perceived batch (the detections as its tokens, the
   sensor BEV features as its dense input), conditioned on the VLM's own decisions as the ground-truth model's
   planner is; its loss reaches the perception through the BEV features.

The state (weights, optimiser, schedule, generators, curve) is saved every `save_every` steps and at each epoch's
end beside the checkpoint being made (`train.Resume`), so an interrupted run started again with the same arguments
goes on from its last saved step: a training longer than a session spans sessions.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from . import checkpoint
from .dataset import DatasetError, DiffVLADataset
from .features import PROMPT_VOCAB
from .sensor_model import SENSOR_KEYS, TRUTH_KEYS, SensorDiffVLA
from .train import Resume, _batches, _commit, _cosine, _tensors, build_model
from .vlm import LAT_IDS, LONG_IDS, answer_class_weights, answer_tokens

LABEL_KEYS = ("target", "longitudinal", "lateral", "seg")
NEW_MODULES = ("bev_encoder.", "vlm.", "perception.")  # trained from scratch; the rest comes from `init`


@dataclass(frozen=True)
class SensorTraining:
    perception_epochs: int = 1
    joint_epochs: int = 3
    batch: int = 48
    lr: float = 1e-3  # the new modules
    planner_lr: float = 2e-4  # the planner, from the ground-truth model
    weight_decay: float = 1e-4
    clip: float = 5.0  # gradient norm
    save_every: int = 200  # steps
    validation_samples: int = 1024
    seed: int = 0

    @property
    def epochs(self) -> int:
        return self.perception_epochs + self.joint_epochs


def sensor_model_from(init) -> SensorDiffVLA:
    """A sensor model whose planner, guidance inputs and segmentation head are the ground-truth checkpoint's
    `init` (every weight of the same name and shape outside NEW_MODULES)."""
    from .agent import load_diffvla  # the agent module imports train's build_model

    truth_model, config = load_diffvla(init)
    model = build_model(config.replace(sensors=True), truth_model.anchors.numpy(), truth_model.normaliser)
    own = model.state_dict()
    kept = {name: value for name, value in truth_model.state_dict().items()
            if not name.startswith(NEW_MODULES) and name in own and own[name].shape == value.shape}
    model.load_state_dict(kept, strict=False)
    return model


def _step_batch(dataset, indices):
    inputs, labels = dataset.batch(indices, keys=SENSOR_KEYS + TRUTH_KEYS, label_keys=LABEL_KEYS)
    inputs, labels = _tensors(inputs), _tensors(labels)
    return ({key: inputs[key] for key in SENSOR_KEYS}, {key: inputs[key] for key in TRUTH_KEYS}, labels)


def vlm_step(vlm, images, prompt, longitudinal, lateral):
    """The VLM's teacher-forced loss and its decisions read off the same pass: the longitudinal word after <bos> is
    greedy decoding's first step; the lateral one is conditioned on the true longitudinal word (greedy decoding's
    on its own: the same wherever the first word is right). One pass instead of a loss pass and a decoding pass."""
    memory, mask = vlm.encode(images, prompt)
    tokens = answer_tokens(longitudinal.long(), lateral.long())
    logits = vlm.decode_logits(tokens[:, :-1], memory, mask)
    loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), tokens[:, 1:].reshape(-1),
                           weight=vlm.class_weights)
    with torch.no_grad():
        decisions = (logits[:, 0, list(LONG_IDS)].argmax(-1), logits[:, 2, list(LAT_IDS)].argmax(-1))
    return loss, decisions


def _losses(model: SensorDiffVLA, dataset, indices, planner: bool, generator):
    batch, truth, labels = _step_batch(dataset, indices)
    vlm_loss, decisions = vlm_step(model.vlm, batch["images"], batch["prompt"], labels["longitudinal"],
                                   labels["lateral"])
    decisions = decisions if planner else None
    total, parts = model.sensor_loss(batch, labels, truth, decisions, generator, planner=planner)
    parts["vlm"] = vlm_loss.detach()
    return total + vlm_loss, parts


@torch.no_grad()
def validate(model: SensorDiffVLA, dataset, indices, planner: bool, batch: int = 64) -> dict:
    """Mean losses (and the planner's ADE) over `indices`, with fixed draws."""
    model.eval()
    sums, count = {}, 0
    generator = torch.Generator().manual_seed(12345)
    for start in range(0, len(indices), batch):
        chunk = indices[start:start + batch]
        _, parts = _losses(model, dataset, chunk, planner, generator)
        for name, value in parts.items():
            sums[name] = sums.get(name, 0.0) + float(value) * len(chunk)
        count += len(chunk)
    model.train()
    return {name: value / max(count, 1) for name, value in sums.items()}


def train_sensor(data_dir, out, init, settings: SensorTraining | None = None, threads: int = 2,
                 progress: bool = True, proceed=None) -> Path:
    """Train the sensor DiffVLA on the sensor collection `data_dir`, its planner from the ground-truth checkpoint
    `init`; write the checkpoint to `out` (kind "diffvla", config `sensors` true). `proceed`: an earlier sensor
    checkpoint (its training on top of the same `init`) to go on from: every weight of it that this model has is
    kept, the rest (heads added since) start new."""
    settings = settings or SensorTraining()
    torch.set_num_threads(threads)
    dataset = DiffVLADataset(data_dir)
    if not dataset.sensors:
        raise DatasetError(f"{Path(data_dir) / 'meta.json'}: field 'sensors' is false: collect it with "
                           "`simdrive collect --sensors`")
    train_idx, val_idx = dataset.held_out()
    val_idx = val_idx[np.random.default_rng(settings.seed).permutation(len(val_idx))[:settings.validation_samples]]
    val_idx = np.sort(val_idx)
    torch.manual_seed(settings.seed)
    model = sensor_model_from(init)
    earlier = None if proceed is None else checkpoint.read(proceed, "diffvla")
    if earlier is not None:
        own = model.state_dict()
        model.load_state_dict({name: value for name, value in earlier["state_dict"].items()
                               if name in own and own[name].shape == value.shape}, strict=False)
    model.vlm.class_weights.copy_(answer_class_weights(np.asarray(dataset.arrays["longitudinal"])[train_idx],
                                                       np.asarray(dataset.arrays["lateral"])[train_idx]))
    new = [p for name, p in model.named_parameters() if name.startswith(NEW_MODULES)]
    kept = [p for name, p in model.named_parameters() if not name.startswith(NEW_MODULES)]
    optimiser = torch.optim.AdamW([{"params": new, "lr": settings.lr}, {"params": kept, "lr": settings.planner_lr}],
                                  weight_decay=settings.weight_decay)
    steps_per_epoch = math.ceil(len(train_idx) / settings.batch)
    schedule = _cosine(optimiser, steps_per_epoch * settings.epochs)
    generator = torch.Generator().manual_seed(settings.seed)
    resume = Resume(out, {"data": str(data_dir), "samples": len(dataset),
                          "init": [str(init), Path(init).stat().st_size], "settings": asdict(settings),
                          "proceed": None if proceed is None else [str(proceed), Path(proceed).stat().st_size]})
    state = resume.load("sensor")
    epoch, step, curve, seconds, running = 0, 0, [], 0.0, {}
    if state is not None:
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        schedule.load_state_dict(state["schedule"])
        generator.set_state(state["generator"])
        epoch, step, curve, seconds = state["epoch"], state["step"], state["curve"], state["seconds"]
        running = state["running"]

    def save() -> None:
        resume.save("sensor", {"model": model.state_dict(), "optimiser": optimiser.state_dict(),
                               "schedule": schedule.state_dict(), "generator": generator.get_state(),
                               "epoch": epoch, "step": step, "curve": curve, "seconds": seconds,
                               "running": running})

    model.train()
    while epoch < settings.epochs:
        planner = epoch >= settings.perception_epochs
        batches = list(_batches(train_idx, settings.batch, np.random.default_rng([settings.seed, epoch])))
        bar = tqdm(total=len(batches), initial=step, desc=f"sensor diffvla epoch {epoch + 1}/{settings.epochs}",
                   unit="batch", dynamic_ncols=True, disable=not progress)
        started = time.perf_counter()
        while step < len(batches):
            loss, parts = _losses(model, dataset, batches[step], planner, generator)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), settings.clip)
            optimiser.step()
            schedule.step()
            step += 1
            for name, value in parts.items():
                running[name] = 0.98 * running.get(name, float(value)) + 0.02 * float(value)  # the bar's, the curve's
            bar.update(1)
            bar.set_postfix({name: f"{running[name]:.3f}" for name in ("total", "agent_heat", "map_type", "vlm",
                                                                       "ade_m") if name in running})
            if step % settings.save_every == 0 and step < len(batches):
                seconds += time.perf_counter() - started
                started = time.perf_counter()
                save()
        bar.close()
        seconds += time.perf_counter() - started
        curve.append({"epoch": epoch + 1, "planner": planner, "train": running,
                      "val": validate(model, dataset, val_idx, planner)})
        epoch, step, running = epoch + 1, 0, {}
        save()
    metadata = {
        "commit": _commit(), "init": {"path": str(init), "metadata": checkpoint.read(init, "diffvla")["metadata"].get(
            "final")},
        "proceed": None if earlier is None else {"path": str(proceed), **{
            key: earlier["metadata"].get(key) for key in ("settings", "seconds", "curve")}},
        "data": {"path": str(data_dir), "samples": len(dataset), "train_samples": int(len(train_idx)),
                 "val_samples": int(len(val_idx)), "label_sources": dataset.meta.get("label_sources")},
        "settings": asdict(settings), "seconds": seconds, "curve": curve, "final": curve[-1]["val"],
        "parameters": {"total": sum(p.numel() for p in model.parameters()),
                       "perception": sum(p.numel() for p in model.perception.parameters())
                       + sum(p.numel() for p in model.bev_encoder.parameters()),
                       "vlm": sum(p.numel() for p in model.vlm.parameters())},
        "anchors_digest": checkpoint.array_digest(model.anchors.numpy()),
    }
    extra = {"anchors": model.anchors.clone(), "normaliser": model.normaliser.to_dict(),
             "prompt_vocab": list(PROMPT_VOCAB)}
    path = checkpoint.save(out, "diffvla", model.config.to_dict(), model, extra, metadata)
    resume.finish()
    return path


__all__ = ["SensorTraining", "sensor_model_from", "train_sensor", "validate"]
