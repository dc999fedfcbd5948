"""The scene cache (NAVSIM's metric cache): everything about a scene that no agent changes.

Per scene: the worlds at the frame starts (t = -0.5, 0, 3.5, 4 s of the human rollout), the human log,
the human's stage-one sub-metrics (for the filter, scored alone as NAVSIM does), the stage-two start
points (pairs: the same offset around the human at 4 s and at 3.5 s), and the executed PDM-Closed
reference of every frame start (for ego progress: its ego states, which a frame scores against its own
objects; the start points' references only for the two-stage protocol). A scene with fewer than
`min_start_points` valid start-point pairs is dropped, deterministically, and counted. Caches live under
`<root>/scenes-<key>/<family>-<hash of the family's file>/<token>.pkl`, where the key hashes the code
version and the settings, so a stale cache is never used.
"""

from __future__ import annotations

import errno
import functools
import hashlib
import logging
import os
import pickle
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from simdrive import metrics
from simdrive.eval.execute import FRAME_STEPS, PREV_STEP, call_agent, run_frame, run_frames
from simdrive.eval.settings import EvalSettings, cache_key
from simdrive.eval.startpoints import StartPoint, paired_start_points, start_points
from simdrive.scenarios import SceneRef, load_family
from simdrive.world import World
from simdrive.world.human import HumanLog, record_human
from simdrive.world.traffic import DEFAULT_ENGINE

CACHE_FORMAT = 2
REFERENCE_AGENT = "pdm_closed"
log = logging.getLogger(__name__)


class StaleCache(RuntimeError):
    """A cached world no longer unpickles (a class layout, e.g. of an upgraded library, changed under it)."""


@dataclass
class SceneCache:
    token: str
    family: str
    seed: int
    worlds: dict[int, bytes]  # step -> pickled World (the human-driven world at that step)
    human_log: HumanLog
    human_scores: tuple[metrics.SubMetrics, metrics.SubMetrics]  # orig, prev: for the human filter
    starts_now: list[StartPoint] = field(default_factory=list)  # starts_now[i] pairs with starts_prev[i]
    starts_prev: list[StartPoint] = field(default_factory=list)
    references: dict[str, metrics.EgoStates] = field(default_factory=dict)  # label -> PDM-Closed's states
    dropped: str = ""  # why the scene is left out of the split ("" if kept)

    def world(self, step: int) -> World:
        """A fresh copy of the human-driven world at `step`; `StaleCache` if it no longer unpickles."""
        try:
            return pickle.loads(self.worlds[step])
        except Exception as error:  # noqa: BLE001 - a class layout that changed under the cache raises anything
            raise StaleCache(f"scene cache of {self.token}: its world at step {step} does not unpickle "
                             f"({type(error).__name__}: {error})") from None

    def reference(self, label: str, frame: metrics.FrameInputs) -> metrics.FrameInputs | None:
        """The EP reference of the frame `label`: PDM-Closed's executed states in `frame`'s world (its objects,
        map and lights), as NAVSIM scores the reference together with the agent's proposal."""
        states = self.references.get(label)
        return None if states is None else frame.with_ego(states)


_REFERENCE_AGENT = None


def reference_agent():
    global _REFERENCE_AGENT
    if _REFERENCE_AGENT is None:
        from simdrive.agents import load_agent

        _REFERENCE_AGENT = load_agent(REFERENCE_AGENT)
    return _REFERENCE_AGENT


def reference(world: World) -> metrics.EgoStates:
    """PDM-Closed's plan from this world, executed: the ego states of the EP reference of a frame starting here."""
    return references([world])[0]


def references(worlds: list[World]) -> list[metrics.EgoStates]:
    """`reference` of each world, the plans executed as one batch (the worlds are left as they are)."""
    from simdrive.rollout import agent_observation

    agent = reference_agent()
    plans = [call_agent(agent, agent_observation(world.snapshot(), agent), time_limit=0) for world in worlds]
    return [frame.inputs.ego for frame in run_frames([world.copy() for world in worlds], plans)]


def build_scene_cache(scene: SceneRef, settings: EvalSettings) -> SceneCache:
    traffic = settings.traffic or DEFAULT_ENGINE
    world = World.from_scene(scene, traffic=traffic, until_step=PREV_STEP, radius=settings.traffic_radius)
    past_end = FRAME_STEPS  # the log runs from t = -0.5 s to 4 s past the scene's end, or past the long drive's
    if settings.human_log_seconds is not None:
        past_end = max(past_end, round(settings.human_log_seconds * 10) - world.end_step)
    log = record_human(world, extra_steps=past_end)
    worlds: dict[int, bytes] = {}
    driven = world.copy()
    for step in (PREV_STEP, 0, FRAME_STEPS + PREV_STEP, FRAME_STEPS):
        while driven.step_count < step:
            driven.step()
        worlds[step] = pickle.dumps(driven)
    cache = SceneCache(scene.token, scene.family, scene.seed, worlds, log, human_scores=None)  # type: ignore[arg-type]

    for label, step in (("orig", 0), ("prev", PREV_STEP)):
        cache.references[label] = reference(cache.world(step))
    cache.human_scores = tuple(  # type: ignore[assignment]
        metrics.human_sub_metrics(run_frame(cache.world(step), log.future(step)).inputs)
        for step in (0, PREV_STEP))

    rng = np.random.default_rng([scene.seed, 4])  # start-point choice: its own stream of the scene's seed
    candidates = {}
    for label, step in (("now", FRAME_STEPS), ("prev", FRAME_STEPS + PREV_STEP)):
        base = cache.world(step)
        candidates[label] = start_points(log.states(step - 1, step + 1), base.objects(), base.map, base.route,
                                         settings)
    cache.starts_now, cache.starts_prev = paired_start_points(candidates["now"], candidates["prev"],
                                                              settings.max_start_points, rng)
    if len(cache.starts_now) < settings.min_start_points:
        cache.dropped = f"{len(cache.starts_now)} valid stage-two start-point pairs (< {settings.min_start_points})"
        return cache
    if not settings.stage_two_references:  # the start points still decide `dropped`: every protocol, one scene set
        return cache
    labels, placed = [], []
    for label, step in (("now", FRAME_STEPS), ("prev", FRAME_STEPS + PREV_STEP)):
        base = cache.world(step)
        for index, start in enumerate(getattr(cache, f"starts_{label}")):
            world = base.copy()
            world.place_ego(start.pose, start.speed, start.acceleration)
            labels.append(f"{label}_{index}")
            placed.append(world)
    cache.references.update(zip(labels, references(placed), strict=True))
    return cache


@functools.cache
def family_digest(name: str) -> str:
    """A hash of a family's file: the folder of its scenes in a cache, so that editing a family rebuilds its
    scenes and no other family's."""
    from importlib import resources

    load_family(name)
    text = resources.files("simdrive.scenarios").joinpath(f"families/{name}.toml").read_bytes()
    return hashlib.sha256(text).hexdigest()[:12]


def cache_dir(root: Path, settings: EvalSettings) -> Path:
    """Named by the code version and the settings, not by the split: every split (a curated one, the pool it
    was screened from, its subsets) shares the scenes it has in common, each built once."""
    return Path(root) / f"scenes-{cache_key(settings, settings.traffic or DEFAULT_ENGINE)}"


def scene_path(directory: Path, scene: SceneRef) -> Path:
    return Path(directory) / f"{scene.family}-{family_digest(scene.family)}" / f"{scene.token}.pkl"


def write_atomically(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file beside it: a killed writer leaves no half file, and a failed
    one (a full disk) no temporary file either; the OSError then names `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
        os.replace(temporary, path)
    except OSError as error:
        Path(temporary).unlink(missing_ok=True)
        raise OSError(error.errno, error.strerror or str(error), str(path)) from None
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def save(cache: SceneCache, directory: Path) -> None:
    """Atomically (a killed writer leaves no half file)."""
    path = scene_path(directory, SceneRef(cache.token, cache.family, cache.seed))
    write_atomically(path, pickle.dumps({"format": CACHE_FORMAT, "cache": cache}, protocol=pickle.HIGHEST_PROTOCOL))


def load(directory: Path, scene: SceneRef) -> SceneCache | None:
    """The cached scene, or None if there is none usable: missing, of another format, or unreadable (a
    truncated or corrupt file is a miss, rebuilt and overwritten)."""
    path = scene_path(directory, scene)
    if not path.is_file():
        return None
    try:
        with path.open("rb") as stream:
            payload = pickle.load(stream)
        cache = payload["cache"] if payload.get("format") == CACHE_FORMAT else None
    except Exception as error:  # noqa: BLE001 - unpickling garbage can raise almost anything
        log.warning("scene cache %s is unreadable (%s: %s): rebuilding it", path, type(error).__name__, error)
        return None
    return cache if isinstance(cache, SceneCache) and cache.token == scene.token else None


def get_or_build(directory: Path, scene: SceneRef, settings: EvalSettings) -> SceneCache:
    cache = load(directory, scene)
    if cache is None:
        cache = build_scene_cache(scene, settings)
        save_if_writable(cache, directory)
    return cache


def save_if_writable(cache: SceneCache, directory: Path) -> bool:
    """`save`, except where the cache is read-only to this process (an agent's worker): then the cache built here
    serves this scene only, and False says so."""
    try:
        save(cache, directory)
    except OSError as error:
        if error.errno != errno.EROFS:
            raise
        log.warning("scene cache %s is read-only here: the entry built for %s is not kept", directory, cache.token)
        return False
    return True
