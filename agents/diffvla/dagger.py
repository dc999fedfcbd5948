"""DAgger for DiffVLA: the model drives the closed loop itself, a privileged teacher labels the states it reaches.

A round (`collect_round`) drives training scenes of the base dataset's split as `closed-loop-long` does (from
the human's state at t = 0, replanning every 0.5 s for 16 s, the LQR tracker at 10 Hz, traffic reacting), with a
given DiffVLA checkpoint. Every `every` steps of that drive, while the ego has not collided and its centre is on
the drivable area, it stores the features DiffVLA saw and, as the sample's label, PDM-Closed's plan from that
state (the teacher of the recovery samples, used at collection only); the seg future and the decisions come from
the drive itself, as for the human's samples. The round is a dataset of `dataset.FIELDS` (`source` "dagger")
beside the base one; training aggregates them (`dataset.DatasetUnion`, `train_diffvla(..., dagger=[...])`), and
`run_rounds` repeats collection and training while the closed-loop score on a validation split rises.

The scenes of a round are a seeded draw from the base dataset's training scenes: its held-out scenes stay out of
every round, so the validation numbers stay on scenes no round drove.
"""

from __future__ import annotations

import functools
import hashlib
import json
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import shapely
from simdrive.scenarios import family_names, parse_token, split_scenes

from simdrive import frames
from simdrive.eval.settings import EvalSettings
from simdrive.world import World
from simdrive.world.traffic import DEFAULT_ENGINE
from simdrive.world.world import steps_of

from .dataset import (
    FIELDS,
    HELD_OUT,
    DiffVLADataset,
    _add_inputs,
    _add_labels,
    _teacher_plan,
    held_out_scene,
    write_dataset,
)
from .features import FUTURE_STEPS, features_from_snapshot


@dataclass(frozen=True)
class Round:
    """One DAgger round's collection: `scenes` training scenes of the base's split and `extra_scenes` of
    `extra_split` (draws seeded by `seed` and the round number), a sample every `every` steps of each drive;
    `families`, when given, restricts both draws to those families (a round aimed at where the model fails)."""

    number: int
    scenes: int = 600
    every: int = 5  # [steps] every plan (0.5 s)
    seed: int = 0
    extra_split: str = ""  # training scenes of families the base's split lacks (navtrain-long)
    extra_scenes: int = 0
    families: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        fields = asdict(self)
        if self.families:
            fields["families"] = list(self.families)
        else:
            del fields["families"]  # rounds recorded before there were aimed rounds compare equal
        return fields

    def draw_seed(self, name: str) -> list[int]:
        """The seed of a draw from split `name`: the round, and its families when it is aimed at some."""
        return [self.seed, self.number, zlib.crc32(name.encode())] + (
            [zlib.crc32(",".join(self.families).encode())] if self.families else [])

    def __post_init__(self):
        unknown = sorted(set(self.families) - set(family_names()))
        if unknown:
            raise ValueError(f"Round.families: unknown family {unknown[0]!r} (known: {', '.join(family_names())})")

    def wanted(self, token: str) -> bool:
        return not self.families or parse_token(token)[0] in self.families


def round_scenes(base: DiffVLADataset, spec: Round) -> list[int]:
    """Indices (into the base's scene list) of the training scenes the round drives, in scene order."""
    _, val = base.held_out(HELD_OUT, seed=spec.seed)
    held = set(np.unique(base.scene_index[val]).tolist())
    training = [k for k, token in enumerate(base.meta["scenes"]) if k not in held and spec.wanted(token)]
    rng = np.random.default_rng(spec.draw_seed("dagger"))
    chosen = rng.choice(len(training), size=min(spec.scenes, len(training)), replace=False)
    return sorted(training[k] for k in chosen)


def extra_round_scenes(spec: Round) -> list:
    """The round's scenes of `spec.extra_split`, none of them held out (`dataset.held_out_scene`), split order."""
    training = [scene for scene in split_scenes(spec.extra_split)
                if not held_out_scene(scene.token) and spec.wanted(scene.token)]
    rng = np.random.default_rng(spec.draw_seed(spec.extra_split))
    chosen = rng.choice(len(training), size=min(spec.extra_scenes, len(training)), replace=False)
    return [training[k] for k in sorted(chosen)]


@functools.cache
def _learner(checkpoint_path: str):
    from .agent import DiffVLAAgent  # torch and the model only in the collecting processes

    return DiffVLAAgent(checkpoint_path, threads=1)


def _on_road(world: World) -> bool:
    """The ego's centre on the drivable area: a state a corner has left still teaches the way back."""
    pose = world.ego.state[:3]
    centre = frames.center_from_rear_axle(pose[:2], float(pose[2]))
    return bool(shapely.contains_xy(world.map.drivable_area, *centre))


def drive_scene(scene, checkpoint_path: str, every: int = 5) -> dict[str, np.ndarray]:
    """The DAgger samples of one scene (field -> (K, ...) arrays per `FIELDS`, scene_index left 0): the model of
    `checkpoint_path` drives the scene as closed-loop-long does; every `every` steps (a multiple of the replanning
    interval) the state it reached is a sample labelled by PDM-Closed, until its centre leaves the drivable area
    or it collides."""
    settings = EvalSettings(protocol="closed-loop-long")
    replan = steps_of(settings.replan_interval)
    if every % replan:
        raise ValueError(f"every={every} steps is not a multiple of the replanning interval ({replan} steps)")
    learner = _learner(str(checkpoint_path))
    world = World.from_scene(scene, traffic=settings.traffic or DEFAULT_ENGINE, radius=settings.traffic_radius)
    last = steps_of(settings.drive_seconds)
    needed = {step + offset for step in range(0, last, every) for offset in FUTURE_STEPS}  # the seg futures' steps
    objects, rows, samples = {}, {name: [] for name in FIELDS}, []
    sampling = True
    while world.step_count < last + FUTURE_STEPS[-1]:
        step = world.step_count
        if step in needed:
            objects[step] = world.objects()
        if step < last and step % replan == 0:
            snapshot = world.snapshot()
            features = features_from_snapshot(snapshot)
            sampling = sampling and not world.crashed and _on_road(world)
            if sampling and step % every == 0:
                samples.append((step, world.ego.state[:3].copy(), float(world.ego.state[3]), features,
                                _teacher_plan(snapshot)))
            world.set_plan(learner.plan_snapshots([snapshot], [features])[0])
        world.step()
    for step, pose, speed, features, plan in samples:
        _add_inputs(rows, features, step, "dagger")
        _add_labels(rows, plan, speed, pose, world, objects, step)
    return {name: np.asarray(values, dtype=FIELDS[name][1]).reshape(-1, *FIELDS[name][0])
            for name, values in rows.items()}


def file_digest(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def _round_meta(spec: Round, base_dir, driver) -> dict:
    """What a round's data records of how it was made (a rerun collects again when any of it differs)."""
    return {**spec.to_dict(), "base": str(base_dir), "driver": str(driver), "driver_sha256": file_digest(driver),
            "teacher": "pdm_closed", "protocol": "closed-loop-long"}


def collect_round(base_dir, checkpoint_path, out_dir, spec: Round, workers: int = 2, extra: bool = False) -> Path:
    """Round `spec.number`'s samples, driven by `checkpoint_path`, into `out_dir` (a dataset beside the base): of
    the base's split, or (`extra`) of `spec.extra_split`."""
    base = DiffVLADataset(base_dir)
    if extra:
        scenes, indices, split = extra_round_scenes(spec), None, spec.extra_split
    else:
        indices, split = round_scenes(base, spec), base.meta["split"]
        by_token = {scene.token: scene for scene in split_scenes(split)}
        scenes = [by_token[base.meta["scenes"][k]] for k in indices]
    meta = {"split": split, "limit": None, "noise": base.meta.get("noise"), "recovery": None,
            "dagger": _round_meta(spec, base_dir, checkpoint_path)}
    work = functools.partial(drive_scene, checkpoint_path=str(checkpoint_path), every=spec.every)
    return write_dataset(out_dir, scenes, work, f"dagger round {spec.number} ({split})", workers, meta,
                         scene_indices=indices, made=("dagger",))


def validate(checkpoint_path, splits, out_dir, workers: int = 2) -> dict:
    """The checkpoint's closed-loop-long scores on `splits` (a name or several: validation splits, which choose
    between rounds): per split, and over all their scenes together (`epdms`, `episode_score`). The first split's
    run goes to `out_dir`, another's beside it (`<out_dir>-<split>`)."""
    from simdrive.eval.runner import run_eval
    from simdrive.report.leaderboard import episode_values, read_run

    names = [splits] if isinstance(splits, str) else list(splits)
    parts = []
    for k, split in enumerate(names):
        out = Path(out_dir) if k == 0 else Path(out_dir).with_name(f"{Path(out_dir).name}-{split}")
        summary = run_eval("diffvla_gt", split, EvalSettings(protocol="closed-loop-long"), out=out, workers=workers,
                           resume=True, agent_args={"checkpoint_path": str(checkpoint_path)})
        episode = episode_values(read_run(summary.out))["episode_score"]  # an invalid scene counts 0
        parts.append({"split": split, "epdms": round(float(summary.combined), 4),
                      "episode_score": round(float(episode.mean()), 4), "scenes": int(summary.evaluated),
                      "out": str(summary.out)})
    if len(parts) == 1:
        return parts[0]
    scenes = sum(part["scenes"] for part in parts)
    return {"split": "+".join(names), "scenes": scenes, "splits": parts,
            **{key: round(sum(part[key] * part["scenes"] for part in parts) / scenes, 4)
               for key in ("epdms", "episode_score")}}


def run_rounds(base_dir, init, root, rounds: int = 3, scenes: int = 600, epochs: int = 2, workers: int = 2,
               threads: int = 2, validation="navholdout", config=None, progress: bool = True,
               extra_split: str = "", extra_scenes: int = 0, families=(), prior=()) -> dict:
    """DAgger from `init`: round k collects the states the round k-1 model (round 0: `init`) reaches driving
    `scenes` training scenes (and `extra_scenes` of `extra_split`: families the base lacks), aggregates every
    round so far with the base data and trains stage 3 for `epochs` on top of the round k-1 model; then scores
    the new model closed-loop-long on `validation` (one split or several, `validate`). It stops after `rounds`,
    or earlier at the first round whose validation EPDMS does not rise. `families`: rounds aimed at these
    families (`Round.families`); `prior`: earlier rounds' data folders (of another root) aggregated too.
    Everything lands in `root` (round k: `round{k}/` and `round{k}-<extra_split>/` data, `round{k}.pt`,
    `eval-round{k}/`) and `root/rounds.json` records it. A rerun skips what is finished; a round whose data had to
    be collected again (another driver, other settings) is trained again. Returns the record, whose `best` names
    the checkpoint with the highest validation EPDMS."""
    from .config import DiffVLAConfig
    from .train import train_diffvla

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    config = (config or DiffVLAConfig()).replace(guidance_epochs=epochs)
    record = {"init": str(init), "base": str(base_dir), "validation": validation, "rounds": []}
    if families or prior:
        record.update(families=list(families), prior=[str(folder) for folder in prior])
    record["init_validation"] = validate(init, validation, root / "eval-round0", workers)
    driver, best = Path(init), (record["init_validation"]["epdms"], str(init))
    folders = [Path(folder) for folder in prior]
    for number in range(1, rounds + 1):
        spec = Round(number, scenes=scenes, seed=config.seed, extra_split=extra_split, extra_scenes=extra_scenes,
                     families=tuple(families))
        parts = [(root / f"round{number}", False)] + ([(root / f"round{number}-{extra_split}", True)]
                                                       if extra_scenes else [])
        model = root / f"round{number}.pt"
        for data, extra in parts:
            meta = data / "meta.json"
            if not meta.is_file() or json.loads(meta.read_text())["dagger"] != _round_meta(spec, base_dir, driver):
                model.unlink(missing_ok=True)  # trained on other data
                collect_round(base_dir, driver, data, spec, workers, extra=extra)
            folders.append(data)
        if not model.is_file():
            train_diffvla(base_dir, model, config, threads=threads, progress=progress, init=driver, dagger=folders)
        scores = validate(model, validation, root / f"eval-round{number}", workers)
        samples = sum(int(json.loads((data / "meta.json").read_text())["count"]) for data, _ in parts)
        record["rounds"].append({"round": number, "data": [str(data) for data, _ in parts],
                                 "checkpoint": str(model), "samples": samples, "validation": scores})
        (root / "rounds.json").write_text(json.dumps(record, indent=1))
        if scores["epdms"] <= best[0]:
            break  # the closed-loop score stopped rising
        driver, best = model, (scores["epdms"], str(model))
    record["best"] = {"checkpoint": best[1], "validation_epdms": best[0]}
    (root / "rounds.json").write_text(json.dumps(record, indent=1))
    return record


__all__ = ["Round", "collect_round", "drive_scene", "extra_round_scenes", "round_scenes", "run_rounds", "validate"]
