"""Training of DiffVLA (the paper's two stages, and a third) and of the ego-status MLP, on a `simdrive collect`
dataset.

Stage 1 trains the mini-VLM alone on the decision labels, then freezes it. Stage 2 trains perception and
planner on the frozen VLM's *predicted* decisions (never the labels), as the paper does. Stage 3 (guidance)
goes on with the planner, drawing the samples of rare decisions (turns, lane changes, stops, speed changes) more
often, still on the predicted decisions (a share conditioned on the labels instead is a setting, off: it made the
planner follow the VLM's wrong answers). AdamW with cosine decay per stage, seeded; the scenes of a held-out 10 %
never enter training and give the reported validation numbers.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import time
from pathlib import Path

import numpy as np
import torch
from simdrive.agents.diffvla import checkpoint
from simdrive.agents.diffvla.config import LATERAL, LONGITUDINAL, DiffVLAConfig
from simdrive.agents.diffvla.dataset import HELD_OUT, SOURCES, DatasetUnion, DiffVLADataset
from simdrive.agents.diffvla.ego_mlp import EgoStatusMLP
from simdrive.agents.diffvla.features import PROMPT_VOCAB
from simdrive.agents.diffvla.model import DiffVLA
from simdrive.agents.diffvla.plots import plot_training
from simdrive.agents.diffvla.vlm import answer_class_weights
from simdrive.agents.diffvla.vocab import TrajectoryNormaliser, fit_anchors
from sklearn.metrics import f1_score
from tqdm import tqdm

VAL_SAMPLES = 2048  # validation after each epoch on (at most) this many held-out samples
VLM_KEYS = ("camera", "prompt")


def _commit() -> str:
    try:
        root = Path(__file__).resolve().parents[2]
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
        return head.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _tensors(arrays: dict) -> dict[str, torch.Tensor]:
    return {key: torch.from_numpy(np.ascontiguousarray(value)) for key, value in arrays.items()}


def _batches(indices: np.ndarray, size: int, rng: np.random.Generator | None):
    order = rng.permutation(indices) if rng is not None else indices
    for start in range(0, len(order), size):
        yield np.sort(order[start:start + size])  # sorted: memory-mapped reads go forward


def _cosine(optimizer, total_steps: int, warmup: int = 100):
    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total_steps - warmup))))
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def _data_meta(dataset, train: np.ndarray, val: np.ndarray, path) -> dict:
    """The training data: the base dataset (`samples`, `label_sources`: its own), and per DAgger round
    aggregated with it (`dagger`) how many of its labels there are and who drove for them."""
    base = dataset.base if isinstance(dataset, DatasetUnion) else dataset
    meta = {"path": str(path), "split": base.meta.get("split"), "samples": len(base),
            "train_samples": int(len(train)), "val_samples": int(len(val)),
            "val_scenes": int(len(np.unique(dataset.scene_index[val]))), "noise": base.meta.get("noise"),
            "recovery": base.meta.get("recovery"), "label_sources": base.meta.get("label_sources")}
    if isinstance(dataset, DatasetUnion):
        rounds = []
        for k, part in enumerate(dataset.parts[1:], start=1):
            inside = np.arange(dataset.offsets[k], dataset.offsets[k + 1])
            rounds.append({"path": str(part.path), **part.meta["dagger"], "samples": len(part),
                           "train_samples": int(np.isin(inside, train).sum()),
                           "driven_scenes": len(part.meta["scenes"])})
        meta["dagger"] = rounds
    return meta


class Resume:
    """Training state saved beside the checkpoint being made (`<out>.resume/`): each finished stage, and the last
    finished epoch of the running one, with the random generators, so that a run interrupted (a session ends and
    ends what it runs) and started again with the same arguments goes on from there and ends with the same
    weights. A state saved by other arguments (`key`) is ignored; the folder goes once the checkpoint is saved."""

    def __init__(self, out, key: dict):
        self.folder = Path(out).with_name(Path(out).name + ".resume")
        self.key = json.dumps(key, sort_keys=True, default=str)

    def load(self, name: str) -> dict | None:
        path = self.folder / f"{name}.pt"
        if not path.is_file():
            return None
        state = torch.load(path, map_location="cpu", weights_only=False)  # our own file, written below
        return state if state.get("key") == self.key else None

    def save(self, name: str, state: dict) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        partial = self.folder / f"{name}.pt.partial"
        torch.save({**state, "key": self.key}, partial)
        os.replace(partial, self.folder / f"{name}.pt")

    def finish(self) -> None:
        if self.folder.is_dir():
            for path in self.folder.iterdir():
                path.unlink()
            self.folder.rmdir()


class Trainer:
    def __init__(self, data_dir, config: DiffVLAConfig, threads: int = 2, progress: bool = True, dagger=(),
                 resume: Resume | None = None):
        """`dagger`: the folders of DAgger rounds (`dagger.collect_round`) to aggregate with `data_dir`;
        `resume`: where to keep the state an interrupted run goes on from (none: not kept)."""
        self.resume, self.seconds = resume, {}
        self.base = DiffVLADataset(data_dir)  # the collected data, without the DAgger rounds
        self.dataset = DatasetUnion(self.base, [DiffVLADataset(path) for path in dagger]) if dagger else self.base
        self.data_dir = data_dir
        self.config = config
        self.progress = progress
        torch.set_num_threads(threads)
        self.threads = threads
        self.train_idx, self.val_idx = self.dataset.held_out(HELD_OUT, seed=config.seed)
        self.reseed()
        self.commit = _commit()  # the code at the start: the tree may change during a long run

    def reseed(self) -> None:
        self.rng = np.random.default_rng(self.config.seed)
        torch.manual_seed(self.config.seed)

    def _generators(self) -> dict:
        return {"numpy": self.rng.bit_generator.state, "torch": torch.get_rng_state()}

    def _restore_generators(self, state: dict) -> None:
        self.rng.bit_generator.state = state["numpy"]
        torch.set_rng_state(state["torch"])

    def stage(self, name: str, model: DiffVLA, run):
        """`run()`'s result, or a finished stage's saved result (`resume`) with the model's weights and the
        generators as they were after it; `seconds[name]`: how long the stage took."""
        saved = self.resume.load(name) if self.resume else None
        if saved is not None:
            model.load_state_dict(saved["model"])
            self._restore_generators(saved["generators"])
            self.seconds[name] = saved["seconds"]
            if self.progress:
                tqdm.write(f"{name}: finished before, resumed from {self.resume.folder}")
            return saved["result"]
        started = time.time()
        result = run()
        self.seconds[name] = round(time.time() - started, 1)
        if self.resume:
            self.resume.save(name, {"model": model.state_dict(), "generators": self._generators(), "result": result,
                                    "seconds": self.seconds[name]})
            (self.resume.folder / f"{name}-epoch.pt").unlink(missing_ok=True)  # the stage's epochs: in it now
        return result

    def _bar(self, total: int, desc: str):
        return tqdm(total=total, desc=desc, unit="sample", dynamic_ncols=True, disable=not self.progress)

    def _labels(self, key: str, indices: np.ndarray) -> np.ndarray:
        return self.dataset.batch(indices, keys=(), label_keys=(key,))[1][key]

    # -- stage 1 ---------------------------------------------------------------------------------
    def train_vlm(self, model: DiffVLA) -> dict:
        config, vlm = self.config, model.vlm
        longitudinal = self._labels("longitudinal", self.train_idx)
        lateral = self._labels("lateral", self.train_idx)
        vlm.class_weights.copy_(answer_class_weights(longitudinal, lateral))  # rare decisions count more
        optimizer = torch.optim.AdamW(vlm.parameters(), lr=config.vlm_lr, weight_decay=config.weight_decay)
        steps = config.vlm_epochs * math.ceil(len(self.train_idx) / config.vlm_batch)
        scheduler = _cosine(optimizer, steps)
        curve = []
        for epoch in range(config.vlm_epochs):
            vlm.train()
            total, count = 0.0, 0
            with self._bar(len(self.train_idx), f"vlm epoch {epoch + 1}/{config.vlm_epochs}") as bar:
                for indices in _batches(self.train_idx, config.vlm_batch, self.rng):
                    inputs, labels = self.dataset.batch(indices, keys=VLM_KEYS, label_keys=("longitudinal", "lateral"))
                    inputs, labels = _tensors(inputs), _tensors(labels)
                    loss = vlm.loss(inputs["camera"], inputs["prompt"], labels["longitudinal"], labels["lateral"])
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(vlm.parameters(), 1.0)
                    optimizer.step()
                    scheduler.step()
                    total += float(loss.detach()) * len(indices)
                    count += len(indices)
                    bar.update(len(indices))
                    bar.set_postfix(loss=f"{total / count:.4f}")
            curve.append({"epoch": epoch + 1, "train_loss": total / count})
        _freeze(vlm)
        return {"curve": curve, "val_f1": self.vlm_f1(model)}

    def decisions(self, model: DiffVLA, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The frozen VLM's predicted decisions for `indices` (what stage 2 trains on)."""
        longitudinal, lateral = [], []
        with torch.no_grad():
            for batch in _batches(indices, 1024, None):
                inputs = _tensors(self.dataset.batch(batch, keys=VLM_KEYS, label_keys=())[0])
                lon, lat = model.vlm.decide(inputs["camera"], inputs["prompt"])
                longitudinal.append(lon.numpy())
                lateral.append(lat.numpy())
        return np.concatenate(longitudinal), np.concatenate(lateral)

    def vlm_f1(self, model: DiffVLA) -> dict:
        """Per-class F1 of the VLM's answers on the held-out scenes."""
        predicted = self.decisions(model, self.val_idx)
        result = {}
        for name, classes, guess in (("longitudinal", LONGITUDINAL, predicted[0]), ("lateral", LATERAL, predicted[1])):
            truth = self._labels(name, self.val_idx)
            scores = f1_score(truth, guess, labels=list(range(len(classes))), average=None, zero_division=0)
            support = np.bincount(truth, minlength=len(classes))
            result[name] = {c: {"f1": round(float(s), 4), "support": int(n)}
                            for c, s, n in zip(classes, scores, support, strict=True)}
            result[name + "_accuracy"] = round(float(np.mean(truth == guess)), 4)
        return result

    # -- stages 2 and 3 --------------------------------------------------------------------------
    def _predicted(self, model: DiffVLA) -> np.ndarray:
        """(2, N) the frozen VLM's decisions for every sample."""
        decided = np.zeros((2, len(self.dataset)), np.int64)
        for part in (self.train_idx, self.val_idx):
            decided[0, part], decided[1, part] = self.decisions(model, part)
        return decided

    def train_planner(self, model: DiffVLA) -> dict:
        """Stage 2: every sample once per epoch, conditioned on the VLM's predicted decisions."""
        config = self.config
        epochs = [self.rng.permutation(self.train_idx) for _ in range(config.planner_epochs)]
        return self._fit(model, epochs, config.planner_lr, label_rate=0.0, stage="planner")

    def train_guidance(self, model: DiffVLA) -> dict:
        """Stage 3: as many draws per epoch as training samples, weighted by `decision_weights`; a share
        `guidance_label_rate` of them conditioned on their decision labels, the rest on the VLM's."""
        config = self.config
        longitudinal = self._labels("longitudinal", self.train_idx)
        lateral = self._labels("lateral", self.train_idx)
        source = self.dataset.sources[self.train_idx]
        weights = decision_weights(longitudinal, lateral, config.guidance_balance, config.guidance_max_weight)
        weights = with_shares(weights, {"pdm_closed": (source == SOURCES.index("pdm_closed"),
                                                       config.guidance_recovery_share),
                                        "dagger": (source == SOURCES.index("dagger"), config.guidance_dagger_share)})
        epochs = [self.rng.choice(self.train_idx, size=len(self.train_idx), p=weights / weights.sum())
                  for _ in range(config.guidance_epochs)]
        result = self._fit(model, epochs, config.guidance_lr, config.guidance_label_rate, stage="guidance",
                           lateral_weight=config.guidance_lateral_weight)
        drawn = np.bincount(np.searchsorted(self.train_idx, np.concatenate(epochs)), minlength=len(self.train_idx))
        result["drawn"] = {"lateral": _shares(lateral, drawn, LATERAL), "longitudinal": _shares(longitudinal, drawn,
                                                                                                   LONGITUDINAL),
                           "source": _shares(source, drawn, SOURCES)}
        return result

    def _fit(self, model: DiffVLA, epochs: list[np.ndarray], lr: float, label_rate: float, stage: str,
             lateral_weight: float = 1.0) -> dict:
        """Train everything but the VLM over `epochs` (each an order of sample indices) at peak `lr`, cosine
        decay; each sample conditioned on its labels with probability `label_rate`, else on the VLM's answer;
        `lateral_weight`: see `DiffVLA.loss`."""
        config = self.config
        decided = self._predicted(model)
        parameters = [p for name, p in model.named_parameters() if not name.startswith("vlm.")]
        optimizer = torch.optim.AdamW(parameters, lr=lr, weight_decay=config.weight_decay)
        scheduler = _cosine(optimizer, sum(math.ceil(len(order) / config.planner_batch) for order in epochs))
        curve, first = [], 0
        saved = self.resume.load(f"{stage}-epoch") if self.resume else None
        if saved is not None:  # the epochs before this one finished in an interrupted run
            model.load_state_dict(saved["model"])
            optimizer.load_state_dict(saved["optimizer"])
            scheduler.load_state_dict(saved["scheduler"])
            self._restore_generators(saved["generators"])
            curve, first = saved["curve"], saved["epoch"]
            if self.progress:
                tqdm.write(f"{stage}: epochs 1-{first} finished before, resumed from {self.resume.folder}")
        for epoch, order in enumerate(epochs):
            if epoch < first:
                continue
            model.train()
            model.vlm.eval()
            sums, count = {}, 0
            with self._bar(len(order), f"{stage} epoch {epoch + 1}/{len(epochs)}") as bar:
                for indices in _batches(order, config.planner_batch, None):
                    inputs, labels = (_tensors(part) for part in self.dataset.batch(indices))
                    decisions = (torch.from_numpy(decided[0, indices]), torch.from_numpy(decided[1, indices]))
                    if label_rate > 0:
                        use_labels = torch.from_numpy(self.rng.random(len(indices)) < label_rate)
                        decisions = (torch.where(use_labels, labels["longitudinal"], decisions[0]),
                                     torch.where(use_labels, labels["lateral"], decisions[1]))
                    loss, parts = model.loss(inputs, labels, decisions, lateral_weight=lateral_weight)
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(parameters, 1.0)
                    optimizer.step()
                    scheduler.step()
                    count += len(indices)
                    for key, value in {"loss": loss.detach(), **parts}.items():
                        sums[key] = sums.get(key, 0.0) + float(value) * len(indices)
                    bar.update(len(indices))
                    bar.set_postfix(loss=f"{sums['loss'] / count:.3f}")
            row = {"epoch": epoch + 1, **{f"train_{k}": v / count for k, v in sums.items()}}
            row.update(self.validate(model, decided))
            curve.append(row)
            if self.progress:
                tqdm.write(" ".join(f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
            if self.resume and epoch + 1 < len(epochs):
                self.resume.save(f"{stage}-epoch", {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                                                    "scheduler": scheduler.state_dict(), "epoch": epoch + 1,
                                                    "curve": curve, "generators": self._generators()})
        return {"curve": curve}

    def validate(self, model: DiffVLA, decided: np.ndarray) -> dict:
        """Held-out loss and the inference plan's displacement errors (predicted decisions, 2 DDIM steps)."""
        indices = self.val_idx[np.linspace(0, len(self.val_idx) - 1, min(VAL_SAMPLES, len(self.val_idx))).astype(int)]
        losses, ade, fde, count = 0.0, 0.0, 0.0, 0
        with torch.no_grad():
            for batch in _batches(np.unique(indices), 256, None):
                inputs, labels = (_tensors(part) for part in self.dataset.batch(batch))
                decisions = (torch.from_numpy(decided[0, batch]), torch.from_numpy(decided[1, batch]))
                model.train()  # the training loss (noised anchors) on held-out data
                model.vlm.eval()
                generator = torch.Generator().manual_seed(self.config.seed)  # the global one is training's
                losses += float(model.loss(inputs, labels, decisions, generator)[0]) * len(batch)
                model.eval()
                plan = model.plan(inputs, decisions)
                error = torch.linalg.norm(plan[..., :2] - labels["target"][..., :2], dim=-1)
                ade += float(error.mean(dim=1).sum())
                fde += float(error[:, -1].sum())
                count += len(batch)
        return {"val_loss": losses / count, "val_ade": ade / count, "val_fde": fde / count}

    def metadata(self, extra: dict) -> dict:
        return {"data": _data_meta(self.dataset, self.train_idx, self.val_idx, self.data_dir),
                "seed": self.config.seed, "commit": self.commit, "torch": torch.__version__, "threads": self.threads,
                **extra}


def decision_weights(longitudinal: np.ndarray, lateral: np.ndarray, balance: float, max_weight: float) -> np.ndarray:
    """Per-sample draw weights: (frequency of the sample's (longitudinal, lateral) decision pair) ** -balance,
    relative to the commonest pair's (weight 1), at most `max_weight`."""
    pair = np.asarray(longitudinal) * len(LATERAL) + np.asarray(lateral)
    counts = np.bincount(pair, minlength=len(LONGITUDINAL) * len(LATERAL))
    weight = (counts.max() / np.maximum(counts, 1)) ** balance
    return np.minimum(weight, max_weight)[pair]


def with_share(weights: np.ndarray, chosen: np.ndarray, share: float) -> np.ndarray:
    """`weights` with those of the `chosen` samples scaled so that they hold `share` of the total (unchanged
    when either side is empty)."""
    return with_shares(weights, {"chosen": (chosen, share)})


def with_shares(weights: np.ndarray, groups: dict[str, tuple[np.ndarray, float]]) -> np.ndarray:
    """`weights` with each group's (disjoint masks) scaled so that it holds its share of the total, the rest
    keeping theirs relative to each other; an empty group is left out, and with no samples outside the groups
    the weights are unchanged."""
    present = {name: (mask, share) for name, (mask, share) in groups.items() if weights[mask].sum() > 0}
    for name, (_, share) in groups.items():
        if not 0.0 <= share < 1.0:
            raise ValueError(f"the share of draws of {name!r} must lie in [0, 1), got {share}")
    total_share = sum(share for _, share in present.values())
    if total_share >= 1.0:
        raise ValueError(f"the shares of {', '.join(present)} add up to {total_share}, not below 1")
    inside = np.zeros(len(weights), bool)
    for mask, _ in present.values():
        inside |= mask
    outside = weights[~inside].sum()
    if not present or outside == 0:
        return weights
    scaled = weights.astype(np.float64, copy=True)
    for mask, share in present.values():  # the total becomes outside / (1 - total_share)
        scaled[mask] = weights[mask] * (share / (1.0 - total_share) * outside / weights[mask].sum())
    return scaled


def _shares(labels: np.ndarray, drawn: np.ndarray, classes: tuple[str, ...]) -> dict:
    """Each class's share of the samples and of the draws."""
    data = np.bincount(labels, minlength=len(classes)) / len(labels)
    draws = np.bincount(labels, weights=drawn, minlength=len(classes)) / drawn.sum()
    return {c: {"samples": round(float(a), 4), "drawn": round(float(b), 4)}
            for c, a, b in zip(classes, data, draws, strict=True)}


def build_model(config: DiffVLAConfig, anchors: np.ndarray, normaliser: TrajectoryNormaliser) -> DiffVLA:
    if config.sensors:
        from simdrive.agents.diffvla.sensor_model import SensorDiffVLA

        return SensorDiffVLA(config, torch.as_tensor(anchors, dtype=torch.float32), normaliser,
                             prompt_vocab_size=len(PROMPT_VOCAB))
    return DiffVLA(config, torch.as_tensor(anchors, dtype=torch.float32), normaliser,
                   prompt_vocab_size=len(PROMPT_VOCAB))


VLM_FIELDS = ("vlm_epochs", "vlm_lr", "vlm_batch")  # stage 1's training settings (not its architecture)
GROWN_FIELDS = ("lane_token",)  # inputs a model without them gains, zero-initialised, when stage 3 goes on from it
GUIDANCE_FIELDS = ("guidance_epochs", "guidance_lr", "guidance_label_rate", "guidance_balance", "guidance_max_weight",
                   "guidance_recovery_share", "guidance_dagger_share", "guidance_lateral_weight")


def train_diffvla(data_dir, out, config: DiffVLAConfig | None = None, threads: int = 2, progress: bool = True,
                  init=None, relabel: bool = False, dagger=()) -> Path:
    """All three stages; or, with `init` (a DiffVLA checkpoint trained on this data), stage 3 alone on top of
    it: its architecture, anchors, VLM and stage-2 weights and metadata are kept, `config` gives stage 3's
    settings (`GUIDANCE_FIELDS`). `relabel` (with `init`): for decision labels made anew on the same samples,
    stage 1 runs again first (`config` gives its `VLM_FIELDS` too), from the same fresh VLM and draws as a run
    from scratch; stage 2 is kept. `dagger`: DAgger rounds' folders aggregated with `data_dir` (`Trainer`)."""
    config = config or DiffVLAConfig()
    if relabel and init is None:
        raise ValueError("relabel retrains stage 1 under a kept stage 2: it needs `init`")
    adds_guidance = config.guidance_epochs > 0  # with `init`, else its stage 3 and their settings are kept
    if init is not None:
        from simdrive.agents.diffvla.agent import load_diffvla  # the agent module imports this one's build_model

        model, stored = load_diffvla(init)
        grown = [name for name in GROWN_FIELDS if getattr(config, name) and not getattr(stored, name)]
        asked = (GUIDANCE_FIELDS if adds_guidance else ()) + (VLM_FIELDS if relabel else ()) + tuple(grown)
        config = stored.replace(**{name: getattr(config, name) for name in asked})
        model = _grown(model, config) if grown else model
        model.config = config
        _freeze(model.vlm)
        base = checkpoint.read(init, "diffvla")["metadata"]
        anchors, normaliser = model.anchors.numpy(), model.normaliser
    resume = Resume(out, {"data": str(data_dir), "dagger": [str(path) for path in dagger], "config": config.to_dict(),
                          "init": None if init is None else [str(init), Path(init).stat().st_size],
                          "relabel": relabel})
    trainer = Trainer(data_dir, config, threads, progress, dagger, resume)
    if init is None:
        targets = trainer._labels("target", trainer.train_idx)
        anchors = fit_anchors(targets, k=config.anchors, seed=config.seed)
        normaliser = TrajectoryNormaliser.fit(targets)
        model = build_model(config, anchors, normaliser)
        vlm = trainer.stage("vlm", model, lambda: trainer.train_vlm(model))
        _freeze(model.vlm)
        planner = trainer.stage("planner", model, lambda: trainer.train_planner(model))
        seconds = {"vlm": trainer.seconds["vlm"], "planner": trainer.seconds["planner"]}
        earlier = {}
    else:
        if base["data"]["samples"] != len(trainer.base):
            raise checkpoint.CheckpointError(f"{init}: trained on {base['data']['samples']} samples, but {data_dir} "
                                             f"holds {len(trainer.base)}: not the same data")
        vlm, planner, seconds = base["vlm"], base["planner"], dict(base["seconds"])
        earlier = {"init": {"path": str(init), "commit": base.get("commit"), "final": base.get("final"),
                            "relabel": relabel, "grown": grown}}
        if relabel:
            fresh = build_model(config, anchors, normaliser)  # the VLM a run from scratch starts from
            vlm = trainer.stage("vlm", fresh, lambda: trainer.train_vlm(fresh))
            _freeze(fresh.vlm)
            model.vlm.load_state_dict(fresh.vlm.state_dict())
            seconds["vlm"] = trainer.seconds["vlm"]
    trainer.reseed()  # stage 3 draws the same from here as on top of a saved checkpoint (`init`)
    if adds_guidance:
        guidance = trainer.stage("guidance", model, lambda: trainer.train_guidance(model))
        seconds["guidance"] = trainer.seconds["guidance"]
    else:  # a run on top of a checkpoint that adds no stage 3 (a VLM-only relabel) keeps the parent's
        guidance = None if init is None else base.get("guidance")
        seconds.setdefault("guidance", 0.0)
    final = (guidance or planner)["curve"][-1]
    metadata = trainer.metadata({
        "parameters": {"total": sum(p.numel() for p in model.parameters()),
                       "vlm": sum(p.numel() for p in model.vlm.parameters())},
        "anchors_digest": checkpoint.array_digest(anchors), "seconds": seconds,
        "vlm": vlm, "planner": planner, "guidance": guidance, **earlier,
        "final": {k: v for k, v in final.items() if k != "epoch"},
    })
    extra = {"anchors": torch.as_tensor(anchors, dtype=torch.float32), "normaliser": normaliser.to_dict(),
             "prompt_vocab": list(PROMPT_VOCAB)}
    path = checkpoint.save(out, "diffvla", config.to_dict(), model, extra, metadata)
    resume.finish()
    plot_training(path.with_suffix(".json"))
    return path


def _freeze(vlm) -> None:
    for parameter in vlm.parameters():
        parameter.requires_grad_(False)
    vlm.eval()


def _grown(model: DiffVLA, config: DiffVLAConfig) -> DiffVLA:
    """`model` rebuilt with the inputs `config` adds (`GROWN_FIELDS`), every weight it had kept, the new ones as
    initialised (zero where they enter, so that the grown model plans the same)."""
    grown = build_model(config, model.anchors.numpy(), model.normaliser)
    result = grown.load_state_dict(model.state_dict(), strict=False)
    if result.unexpected_keys:
        raise ValueError(f"growing lost weights: {result.unexpected_keys}")
    return grown.train(model.training)


def train_ego_mlp(data_dir, out, seed: int = 0, epochs: int = 20, batch: int = 256, lr: float = 1e-3,
                  threads: int = 2, progress: bool = True) -> Path:
    config = DiffVLAConfig(seed=seed)
    trainer = Trainer(data_dir, config, threads, progress)
    model = EgoStatusMLP()
    load = trainer.dataset.batch
    train_status, train_target = (_tensors(d) for d in load(trainer.train_idx, keys=("ego_status",),
                                                            label_keys=("target",)))
    val_status, val_target = (_tensors(d) for d in load(trainer.val_idx, keys=("ego_status",), label_keys=("target",)))
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=config.weight_decay)
    scheduler = _cosine(optimizer, epochs * math.ceil(len(trainer.train_idx) / batch))
    positions = np.arange(len(trainer.train_idx))
    curve = []
    started = time.time()
    for epoch in tqdm(range(epochs), desc="ego_mlp", unit="epoch", disable=not progress):
        model.train()
        total = 0.0
        for rows in _batches(positions, batch, trainer.rng):
            loss = model.loss(train_status["ego_status"][rows], train_target["target"][rows])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
            total += float(loss.detach()) * len(rows)
        model.eval()
        with torch.no_grad():
            plan = model(val_status["ego_status"])
            error = torch.linalg.norm(plan[..., :2] - val_target["target"][..., :2], dim=-1)
            val = float(torch.nn.functional.l1_loss(plan, val_target["target"]))
        curve.append({"epoch": epoch + 1, "train_loss": total / len(positions), "val_loss": val,
                      "val_ade": float(error.mean()), "val_fde": float(error[:, -1].mean())})
    metadata = trainer.metadata({"parameters": {"total": sum(p.numel() for p in model.parameters())},
                                 "seconds": round(time.time() - started, 1), "epochs": epochs, "batch": batch,
                                 "lr": lr, "curve": curve, "final": curve[-1]})
    path = checkpoint.save(out, "ego_mlp", {"hidden": 512}, model, {}, metadata)
    plot_training(path.with_suffix(".json"))
    return path
