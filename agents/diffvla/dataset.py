"""DiffVLA's training data: the human driver's drives through the scenes of a split, as memory-mappable arrays.

`collect` drives every scene's ego as the human (`World.step()`), takes a snapshot every 0.5 s from t = 0 to the
scene's end and stores the features (`features.features_from_snapshot`) and labels (the human's next 4 s, the
Senna decisions derived from it, and where the other vehicles are 1 s and 2 s later).

Recovery samples (`Recovery`): every 1.5 s it also puts the ego, in a copy of the world, at a perturbed state
like a stage-two start point (off the human's path by up to +-2 m, turned, faster or slower, shifted along) and
labels it with PDM-Closed's plan from there, a privileged teacher used at collection time only; the human's
drive never shows how to get back to a lane centre. `source` says which label each sample has. One `.npy` per field;
the BEV and the seg future are bit-packed along their last axis; `meta.json` is written last, so a directory
without it is an unfinished collection. `DiffVLADataset` reads it back as `BATCH_SPEC` / `LABEL_SPEC` arrays.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import zlib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from numpy.lib import format as npy_format
from simdrive.agents.pdm_closed import PDMClosedAgent
from simdrive.scenarios import SceneRef, split_scenes
from tqdm import tqdm

from simdrive import frames
from simdrive.eval.settings import EvalSettings
from simdrive.frames import poses_to_local
from simdrive.rollout import agent_observation
from simdrive.types import PLAN_POSES, STEPS_PER_PLAN_POSE
from simdrive.world import World
from simdrive.world.traffic import DEFAULT_ENGINE

from .config import BATCH_SPEC, BEV_SIZE, LABEL_SPEC, SEG_SIZE
from .features import (
    FUTURE_STEPS,
    PerceptionNoise,
    decisions_from_future,
    features_from_snapshot,
    noise_rng,
    seg_future,
    seg_target,
)
from .sensing import SENSOR_SPEC, sensor_inputs

FORMAT_VERSION = 2
SOURCES = ("human", "pdm_closed", "dagger")  # `source` index -> where the sample's labels come from
SOURCE_LABELS = {
    "human": "the human driver's next 4 s from its own state",
    "pdm_closed": "PDM-Closed's plan from a perturbed state (privileged teacher, collection only)",
    "dagger": "PDM-Closed's plan from a state DiffVLA reached driving the closed loop itself (privileged teacher, "
              "collection only; agents/diffvla/dagger.py)",
}
SAMPLE_EVERY = STEPS_PER_PLAN_POSE  # a sample every 0.5 s
HELD_OUT = 0.1  # the share of a dataset's scenes training holds out (and DAgger rounds never drive)
HORIZON = PLAN_POSES * STEPS_PER_PLAN_POSE  # 40 steps of future labels

# Stored fields: name -> (per-sample shape, dtype). bev and seg_future are bit-packed along the last axis.
FIELDS = {
    "ego_status": (BATCH_SPEC["ego_status"][0], "float32"),
    "command": ((), "int8"),
    "agents": (BATCH_SPEC["agents"][0], "float32"),
    "map_points": (BATCH_SPEC["map_points"][0], "float16"),
    "map_types": (BATCH_SPEC["map_types"][0], "int8"),
    "map_mask": (BATCH_SPEC["map_mask"][0], "bool"),
    "bev": ((BATCH_SPEC["bev"][0][0], BEV_SIZE, BEV_SIZE // 8), "uint8"),
    "camera": (BATCH_SPEC["camera"][0], "uint8"),
    "prompt": (BATCH_SPEC["prompt"][0], "int16"),
    "target": (LABEL_SPEC["target"][0], "float32"),
    "longitudinal": ((), "int8"),
    "lateral": ((), "int8"),
    "seg_future": ((len(FUTURE_STEPS), SEG_SIZE, SEG_SIZE // 8), "uint8"),
    "scene_index": ((), "int32"),
    "step": ((), "int32"),
    "source": ((), "int8"),  # index into SOURCES
}


# The rendered sensors (`sensing.py`), stored only by a collection with `sensors=True` (the sensor model's data; the
# ground-truth fields stay: they are its perception heads' targets). lidar is bit-packed along its last axis.
SENSOR_FIELDS = {
    "images": SENSOR_SPEC["images"],
    "lidar": ((SENSOR_SPEC["lidar"][0][0], BEV_SIZE, BEV_SIZE // 8), "uint8"),
}


def _fields(sensors: bool) -> dict:
    return {**FIELDS, **SENSOR_FIELDS} if sensors else FIELDS


@dataclass(frozen=True)
class Recovery:
    """Perturbed states labelled by PDM-Closed: one every `every` steps of the human's drive (a sample step).

    The ego is moved from the human's pose by a lateral and a longitudinal offset (uniform within the bounds, in
    the human's frame), turned by a uniform heading error and given the human's speed times a uniform factor;
    a draw that leaves the drivable area or overlaps an object is drawn again, at most `tries` times."""

    every: int = 15
    lateral: float = 2.0  # [m]
    longitudinal: float = 5.0  # [m]
    heading: float = 0.05  # [rad]: at 30 m/s, 0.05 rad drifts 1.5 m a second
    speed_scale: tuple[float, float] = (0.75, 1.15)
    tries: int = 4

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "speed_scale": list(self.speed_scale), "teacher": "pdm_closed"}


def _perturbed_world(world: World, recovery: Recovery, rng: np.random.Generator) -> World | None:
    """A copy of `world` with the ego at a valid perturbed state, or None when no draw was valid."""
    pose, speed = world.ego.state[:3], float(world.ego.state[3])
    drivable = world.map.drivable_area
    objects = world.objects()
    boxes = shapely.polygons(objects.corners()) if len(objects) else None
    for _ in range(recovery.tries):
        ds = rng.uniform(-recovery.longitudinal, recovery.longitudinal)
        dr = rng.uniform(-recovery.lateral, recovery.lateral)
        heading = float(pose[2] + rng.uniform(-recovery.heading, recovery.heading))
        scale = rng.uniform(*recovery.speed_scale)
        point = frames.to_world(np.array([ds, dr]), pose)
        corners = frames.box_corners(frames.center_from_rear_axle(point, heading), heading, frames.EGO_LENGTH,
                                     frames.EGO_WIDTH)
        if not shapely.contains_xy(drivable, corners).all():
            continue
        if boxes is not None and shapely.intersects(shapely.Polygon(corners), boxes).any():
            continue
        copy = world.copy()
        copy.place_ego((float(point[0]), float(point[1]), heading), max(0.0, speed * scale),
                       float(world.ego.state[4]))
        return copy
    return None


@functools.cache
def _teacher() -> PDMClosedAgent:
    return PDMClosedAgent()


def _teacher_plan(snapshot) -> np.ndarray:
    """PDM-Closed's plan (8, 3) from `snapshot`: the label of a recovery sample."""
    return np.asarray(_teacher().plan(agent_observation(snapshot, _teacher())).poses, dtype=np.float32)


def _add_inputs(rows: dict, features: dict, step: int, source: str, snapshot=None) -> None:
    """One sample's inputs; with `snapshot`, its rendered sensors too (a sensor collection)."""
    for name in ("ego_status", "command", "agents", "map_points", "map_types", "map_mask", "camera", "prompt"):
        rows[name].append(features[name])
    rows["bev"].append(np.packbits(features["bev"].astype(np.uint8), axis=-1))
    if snapshot is not None:
        sensors = sensor_inputs(snapshot)
        rows["images"].append(sensors["images"])
        rows["lidar"].append(np.packbits(sensors["lidar"], axis=-1))
    rows["step"].append(step)
    rows["source"].append(SOURCES.index(source))


def _add_labels(rows: dict, target: np.ndarray, speed: float, pose: np.ndarray, world, objects: dict,
                step: int) -> None:
    """The labels of a sample at `pose` whose next 4 s are `target`: decisions, the seg future, the target."""
    longitudinal, lateral = decisions_from_future(target, speed, world.map, world.route, pose)
    future = seg_future(objects[step + FUTURE_STEPS[0]], objects[step + FUTURE_STEPS[1]], pose)
    rows["target"].append(target)
    rows["longitudinal"].append(longitudinal)
    rows["lateral"].append(lateral)
    rows["seg_future"].append(np.packbits(future, axis=-1))
    rows["scene_index"].append(0)


def collect_scene(scene: SceneRef, noise: PerceptionNoise | None = None,
                  recovery: Recovery | None = None, sensors: bool = False) -> dict[str, np.ndarray]:
    """All samples of one scene: field -> (K, ...) arrays per `FIELDS` (and `SENSOR_FIELDS` with `sensors`;
    scene_index left 0): the human's samples in step order, then the recovery samples (when `recovery` is given)
    in step order."""
    # the world evaluation drives in: the same traffic engine and simulated radius as the scene cache
    settings = EvalSettings()
    world = World.from_scene(scene, traffic=settings.traffic or DEFAULT_ENGINE, radius=settings.traffic_radius)
    end = world.end_step
    sample_steps = list(range(0, end + 1, SAMPLE_EVERY))
    needed = {step + offset for step in sample_steps for offset in FUTURE_STEPS}
    fields = _fields(sensors)
    objects, rows = {}, {name: [] for name in fields}
    recovered = []  # (step, ego pose, speed, features, teacher plan, snapshot) of the recovery samples
    while True:
        step = world.step_count
        if step in needed:
            objects[step] = world.objects()
        if step >= 0 and step % SAMPLE_EVERY == 0 and step <= end:
            snapshot = world.snapshot()
            _add_inputs(rows, features_from_snapshot(snapshot, noise, noise_rng(scene.token, step) if noise else None),
                        step, "human", snapshot if sensors else None)
            if recovery is not None and step % recovery.every == 0:
                placed = _perturbed_world(world, recovery, np.random.default_rng([zlib.crc32(scene.token.encode()),
                                                                                  step, 1]))
                if placed is not None:
                    snapshot = placed.snapshot()
                    rng = noise_rng(scene.token, step + 1_000_000) if noise else None
                    recovered.append((step, placed.ego.state[:3].copy(), float(placed.ego.state[3]),
                                      features_from_snapshot(snapshot, noise, rng), _teacher_plan(snapshot),
                                      snapshot if sensors else None))
        if step >= end + HORIZON:
            break
        world.step()
    ego_steps = np.array(world.ego_record.steps)
    ego = world.ego_record.states()
    for step in sample_steps:
        here = int(np.searchsorted(ego_steps, step))
        future_rows = here + STEPS_PER_PLAN_POSE * np.arange(1, PLAN_POSES + 1)
        pose = ego.pose[here]
        target = poses_to_local(ego.pose[future_rows], pose)
        _add_labels(rows, target, ego.velocity[here, 0], pose, world, objects, step)
    for step, pose, speed, features, plan, snapshot in recovered:
        _add_inputs(rows, features, step, "pdm_closed", snapshot)
        _add_labels(rows, plan, speed, pose, world, objects, step)
    return {name: np.asarray(values, dtype=fields[name][1]).reshape(-1, *fields[name][0])
            for name, values in rows.items()}


class _NpyWriter:
    """An .npy file grown along axis 0; its header is rewritten in place at the end (numpy pads headers so that
    axis 0 can grow), then the file is renamed from `.partial` to its name."""

    def __init__(self, path: Path, shape: tuple, dtype: str):
        self.path, self.shape, self.dtype, self.count = path, tuple(shape), np.dtype(dtype), 0
        self.partial = path.with_name(path.name + ".partial")
        self.file = open(self.partial, "wb")  # noqa: SIM115 - closed in finish()
        self._header()

    def _header(self) -> None:
        self.file.seek(0)
        npy_format.write_array_header_1_0(self.file, {"descr": npy_format.dtype_to_descr(self.dtype),
                                                      "fortran_order": False, "shape": (self.count, *self.shape)})

    def append(self, values: np.ndarray) -> None:
        values = np.ascontiguousarray(values, dtype=self.dtype)
        assert values.shape[1:] == self.shape, (self.path.name, values.shape, self.shape)
        self.file.write(values.tobytes())
        self.count += len(values)

    def finish(self) -> None:
        end = self.file.tell()
        self._header()
        header_end = self.file.tell()
        if header_end + self.count * self.dtype.itemsize * int(np.prod(self.shape)) != end:
            raise RuntimeError(f"{self.path}: the .npy header changed length while growing")
        self.file.close()
        os.replace(self.partial, self.path)

    def abort(self) -> None:
        self.file.close()
        self.partial.unlink(missing_ok=True)


def collect(split: str, out_dir, workers: int = 2, limit: int | None = None,
            noise: PerceptionNoise | None = None, recovery: Recovery | None = Recovery(),
            sensors: bool = False) -> Path:
    """Collect the samples of `split` (its first `limit` scenes) into `out_dir`; returns the directory. The bytes
    written do not depend on `workers` (results are written in scene order). `recovery=None`: the human's
    samples alone; `sensors`: the rendered sensors of every sample too (`SENSOR_FIELDS`)."""
    scenes = split_scenes(split)
    if limit is not None:
        scenes = scenes[:limit]
    meta = {"split": split, "limit": limit, "noise": (noise or PerceptionNoise()).to_dict(),
            "recovery": recovery.to_dict() if recovery is not None else None, "sensors": sensors}
    return write_dataset(out_dir, scenes, functools.partial(collect_scene, noise=noise, recovery=recovery,
                                                            sensors=sensors),
                         f"diffvla data {split}", workers, meta)


def write_dataset(out_dir, scenes: list[SceneRef], collect_one, desc: str, workers: int, meta: dict,
                  scene_indices: list[int] | None = None, made: tuple[str, ...] = ("human", "pdm_closed")) -> Path:
    """Run `collect_one(scene) -> arrays` (a picklable function) over `scenes` in `workers` processes and write
    the samples in scene order to `out_dir` (`FIELDS`, and `SENSOR_FIELDS` where `meta["sensors"]`, then
    `meta.json` last with `meta` in it and the sample counts of the `made` sources). Each scene's samples get
    `scene_indices[k]` (default k) as their `scene_index`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "meta.json").unlink(missing_ok=True)  # the directory is incomplete until meta.json is back
    fields = _fields(bool(meta.get("sensors")))
    writers = {name: _NpyWriter(out / f"{name}.npy", shape, dtype) for name, (shape, dtype) in fields.items()}
    indices = list(range(len(scenes))) if scene_indices is None else list(scene_indices)
    tokens, steps, sources = [], [], np.zeros(len(SOURCES), np.int64)
    progress = tqdm(total=len(scenes), desc=desc, unit="scene", dynamic_ncols=True,
                    disable=os.environ.get("SIMDRIVE_NO_PROGRESS") == "1")
    try:
        if workers <= 1:
            results = (collect_one(scene) for scene in scenes)
            pool = None
        else:
            pool = ProcessPoolExecutor(max_workers=workers)
            results = pool.map(collect_one, scenes, chunksize=1)
        try:
            for index, scene, arrays in zip(indices, scenes, results, strict=True):
                arrays["scene_index"][:] = index
                for name, writer in writers.items():
                    writer.append(arrays[name])
                tokens.extend([scene.token] * len(arrays["step"]))
                steps.extend(int(s) for s in arrays["step"])
                sources += np.bincount(arrays["source"], minlength=len(SOURCES))
                progress.update(1)
        finally:
            if pool is not None:
                pool.shutdown(cancel_futures=True)
        for writer in writers.values():
            writer.finish()
    except BaseException:
        for writer in writers.values():
            if not writer.file.closed:
                writer.abort()
        raise
    finally:
        progress.close()
    meta = {
        "format_version": FORMAT_VERSION,
        **meta,
        "count": len(tokens),
        "scenes": [scene.token for scene in scenes],
        "fields": {name: {"shape": list(shape), "dtype": dtype} for name, (shape, dtype) in fields.items()},
        "packed": {"bev": BEV_SIZE, "seg_future": SEG_SIZE, **({"lidar": BEV_SIZE} if "lidar" in fields else {})},
        "label_sources": {  # where the labels of how many samples come from
            name: {"samples": int(count), "labels": SOURCE_LABELS[name]}
            for name, count in zip(SOURCES, sources, strict=True) if name in made},
        "tokens": tokens,
        "steps": steps,
    }
    temporary = out / "meta.json.partial"
    temporary.write_text(json.dumps(meta, indent=1))
    os.replace(temporary, out / "meta.json")
    return out


class DatasetError(RuntimeError):
    pass


class DiffVLADataset:
    """A collected dataset (memory-mapped). `batch(indices)` gives (inputs, labels) per BATCH_SPEC / LABEL_SPEC."""

    def __init__(self, path):
        self.path = Path(path)
        meta_path = self.path / "meta.json"
        if not meta_path.is_file():
            raise DatasetError(f"{meta_path}: missing (no dataset here, or its collection did not finish)")
        try:
            self.meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as error:
            raise DatasetError(f"{meta_path}: not valid JSON ({error})") from error
        version = self.meta.get("format_version")
        if version != FORMAT_VERSION:
            raise DatasetError(f"{meta_path}: format version {version!r}, this code reads {FORMAT_VERSION}; "
                               "collect the data again")
        self.count = int(self.meta["count"])
        self.sensors = bool(self.meta.get("sensors"))
        self.arrays = {}
        for name, (shape, dtype) in _fields(self.sensors).items():
            file = self.path / f"{name}.npy"
            expected = (self.count, *shape)
            if not file.is_file():
                raise DatasetError(f"{file}: missing")
            try:
                array = np.load(file, mmap_mode="r")
            except (ValueError, OSError, EOFError) as error:
                raise DatasetError(f"{file}: unreadable or truncated ({error}); expected {expected} {dtype}") \
                    from error
            if array.shape != expected or array.dtype != np.dtype(dtype):
                raise DatasetError(f"{file}: holds {array.shape} {array.dtype}, meta.json says {expected} {dtype}")
            if file.stat().st_size < array.offset + array.nbytes:
                raise DatasetError(f"{file}: truncated")
            self.arrays[name] = array
        self.tokens = list(self.meta["tokens"])
        self.steps = np.asarray(self.meta["steps"], dtype=np.int64)
        self.scene_index = np.asarray(self.arrays["scene_index"], dtype=np.int64)
        self.sources = np.asarray(self.arrays["source"], dtype=np.int64)

    def __len__(self) -> int:
        return self.count

    def batch(self, indices, keys=None, label_keys=None) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Inputs and labels of the samples `indices`, exactly per BATCH_SPEC / LABEL_SPEC (and SENSOR_SPEC for the
        `images` and `lidar` keys of a sensor collection); `keys` and `label_keys` restrict them to some fields
        (only what those need is read)."""
        keys = tuple(BATCH_SPEC) if keys is None else tuple(keys)
        label_keys = tuple(LABEL_SPEC) if label_keys is None else tuple(label_keys)
        stored = {key for key in keys if key != "bev"} | {key for key in label_keys if key != "seg"}
        if "bev" in keys or "seg" in label_keys:
            stored.add("bev")
        if "seg" in label_keys:
            stored.add("seg_future")
        index = np.asarray(indices, dtype=np.int64).reshape(-1)
        a = {name: np.asarray(self.arrays[name][index]) for name in sorted(stored)}
        if "bev" in a:
            a["bev"] = np.unpackbits(a["bev"], axis=-1, count=BEV_SIZE)
        if "seg" in label_keys:
            a["seg"] = seg_target(a["bev"], np.unpackbits(a["seg_future"], axis=-1, count=SEG_SIZE))
        if "lidar" in a:
            a["lidar"] = np.unpackbits(a["lidar"], axis=-1, count=BEV_SIZE)
        spec = {**BATCH_SPEC, **SENSOR_SPEC}
        inputs = {key: a[key].astype(spec[key][1], copy=False) for key in keys}
        labels = {key: a[key].astype(LABEL_SPEC[key][1], copy=False) for key in label_keys}
        return inputs, labels

    def held_out(self, fraction: float = HELD_OUT, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(train indices, validation indices), split by scene: about `fraction` of the scenes (at least one
        when there are two or more) go to validation, none of them in both."""
        scenes = np.unique(self.scene_index)
        count = int(round(fraction * len(scenes)))
        if fraction > 0 and len(scenes) > 1:
            count = min(max(count, 1), len(scenes) - 1)
        chosen = np.random.default_rng(seed).permutation(scenes)[:count]
        val = np.isin(self.scene_index, chosen)
        return np.flatnonzero(~val), np.flatnonzero(val)


def held_out_scene(token: str) -> bool:
    """Whether a scene outside the base dataset (a DAgger round's extra split) is held out: about one in ten, by
    its token alone, so that the choice never changes with what else was collected."""
    return zlib.crc32(token.encode()) % 10 == 0


class DatasetUnion:
    """A base dataset and the DAgger rounds aggregated with it, read as one (the `DiffVLADataset` interface the
    trainer uses). A round's scenes of the base's split take the base's index of their scene, so `held_out` holds
    out the same scenes of them as the base alone would; scenes of other splits (`held_out_scene`) take indices
    after the base's, in token order."""

    def __init__(self, base: DiffVLADataset, parts: list[DiffVLADataset]):
        self.base, self.parts = base, [base, *parts]
        self.meta = base.meta
        self.offsets = np.cumsum([0] + [len(part) for part in self.parts])
        self.count = int(self.offsets[-1])
        index_of = {token: k for k, token in enumerate(base.meta["scenes"])}
        for part in parts:
            missing = sorted(set(part.meta["scenes"]) - set(index_of))
            if part.meta["split"] == base.meta["split"] and missing:
                raise DatasetError(f"{part.path}: scene {missing[0]!r} of split {base.meta['split']!r} is not in the "
                                   f"base dataset {base.path}")
        self.foreign = sorted({token for part in parts for token in part.meta["scenes"]} - set(index_of))
        index_of.update({token: len(base.meta["scenes"]) + k for k, token in enumerate(self.foreign)})
        mapped = [base.scene_index]
        for part in parts:
            mapped.append(np.asarray([index_of[token] for token in part.tokens], dtype=np.int64))
        self.scene_index = np.concatenate(mapped)
        self.sources = np.concatenate([part.sources for part in self.parts])
        self.tokens = [token for part in self.parts for token in part.tokens]

    def __len__(self) -> int:
        return self.count

    def batch(self, indices, keys=None, label_keys=None):
        index = np.asarray(indices, dtype=np.int64).reshape(-1)
        owner = np.searchsorted(self.offsets, index, side="right") - 1
        pieces = [(k, index[owner == k] - self.offsets[k]) for k in np.unique(owner)]
        results = [self.parts[k].batch(local, keys, label_keys) for k, local in pieces]
        order = np.argsort(np.concatenate([np.flatnonzero(owner == k) for k, _ in pieces]), kind="stable")
        return tuple({key: np.concatenate([r[side][key] for r in results])[order] for key in results[0][side]}
                     for side in (0, 1))

    def held_out(self, fraction: float = HELD_OUT, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The base's held-out scenes (`DiffVLADataset.held_out`) and the other splits' `held_out_scene` ones."""
        base_scenes = len(self.base.meta["scenes"])
        _, base_val = self.base.held_out(fraction, seed)
        chosen = set(np.unique(self.base.scene_index[base_val]).tolist())
        chosen |= {base_scenes + k for k, token in enumerate(self.foreign) if held_out_scene(token)}
        val = np.isin(self.scene_index, sorted(chosen))
        return np.flatnonzero(~val), np.flatnonzero(val)


__all__ = ["collect", "collect_scene", "DiffVLADataset", "DatasetError", "DatasetUnion", "held_out_scene",
           "write_dataset",
           "SOURCE_LABELS", "FIELDS", "FORMAT_VERSION", "HELD_OUT", "Recovery",
           "SOURCES"]
