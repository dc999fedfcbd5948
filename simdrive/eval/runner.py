"""The evaluation runner: scenes over workers (a local process pool or Ray), results written per scene as
they finish (so `--resume` redoes nothing finished, even after SIGKILL), then the report files.

Outputs in the run directory:
    scenes/<token>.json   one result per scene (written atomically)
    report.csv            NAVSIM's per-scene rows and summary rows, then simdrive's columns (byte-stable)
    metadata.json         command, commit, versions, machine, settings, timings (everything that varies)
    summary.md            the results table and the per-family breakdown
"""

from __future__ import annotations

import csv
import fcntl
import hashlib
import inspect
import json
import logging
import math
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from simdrive import metrics
from simdrive.agents.registry import agent_label
from simdrive.eval import workers as supervised
from simdrive.eval.cache import (
    StaleCache,
    build_scene_cache,
    cache_dir,
    get_or_build,
    save_if_writable,
    scene_path,
    write_atomically,
)
from simdrive.eval.settings import EvalSettings, code_version, source_version
from simdrive.eval.states import SUFFIX as STATES_SUFFIX
from simdrive.eval.states import digest, states_path
from simdrive.scenarios import SceneRef, split_scenes

log = logging.getLogger(__name__)

# [s] building one scene's cache: simdrive's own code, which takes 2-10 s; the bound only catches a hang
CACHE_TIME_LIMIT = 1800.0


class EvalSetupError(ValueError):
    """The evaluation cannot start; the message is one line naming what is wrong."""


class EvalInterrupted(Exception):
    """Ctrl-C or SIGTERM: the workers were stopped; finished scenes are kept for `--resume`."""

    def __init__(self, out: Path, finished: int, total: int, signal_number: int):
        super().__init__(f"interrupted: {finished} of {total} scenes finished in {out} (`--resume` goes on from there)")
        self.signal_number = signal_number


_AGENTS: dict[str, object] = {}


def _agent(name: str, arguments: dict | None = None):
    """The agent, constructed once per process with its `--agent-arg` keyword arguments."""
    key = json.dumps([name, arguments or {}], sort_keys=True)
    if key not in _AGENTS:
        from simdrive.agents import load_agent

        _AGENTS[key] = load_agent(name, **(arguments or {}))
    return _AGENTS[key]


def safe_name(name: str) -> str:
    """A folder name for an agent label or split name (`pkg.mod:Class` -> `pkg.mod-Class`; an agent label's
    `@key=value,...` is kept)."""
    return "".join(c if c.isalnum() or c in "-_.@=," else "-" for c in name)


def default_out(split: str, agent: str, settings: EvalSettings, agent_args: dict | None = None) -> Path:
    """`runs/<split>/<agent label>` for the two-stage protocol, `runs/<split>-<protocol>/<agent label>` for the
    others, so that runs of one agent under other protocols or arguments do not replace each other."""
    folder = split if settings.protocol == "two-stage" else f"{split}-{settings.protocol}"
    return Path("runs") / safe_name(folder) / safe_name(agent_label(agent, agent_args))


def split_label(split: str) -> str:
    """A split's name: a packaged split's own, or the `name` inside a split file given by path."""
    from simdrive.scenarios import load_split

    return load_split(split).name


def select_scenes(scenes: list[SceneRef], split: str, tokens=None, families=None, limit: int | None = None
                  ) -> list[SceneRef]:
    """The scenes of a split to run: those named in `tokens`, of `families`, then the first `limit`."""
    if tokens:
        known = {scene.token for scene in scenes}
        missing = [token for token in tokens if token not in known]
        if missing:
            raise EvalSetupError(f"--scenes: {missing[0]!r} is not a scene of split {split!r}")
        scenes = [scene for scene in scenes if scene.token in set(tokens)]
    if families:
        present = {scene.family for scene in scenes}
        missing = [family for family in families if family not in present]
        if missing:
            raise EvalSetupError(f"--families: split {split!r} has no scene of family {missing[0]!r} (families: "
                                 f"{', '.join(sorted(present))})")
        scenes = [scene for scene in scenes if scene.family in set(families)]
    if limit is not None:
        if limit < 1:
            raise EvalSetupError(f"--limit must be at least 1, got {limit}")
        scenes = scenes[:limit]
    return scenes


def _encoded(payload: dict) -> bytes:
    return json.dumps(payload, indent=1, sort_keys=True, allow_nan=True).encode()


def _write_json(path: Path, payload: dict) -> None:
    write_atomically(path, _encoded(payload))


MANIFEST = "manifest.json"  # in --out: the digest of every scene result the runner itself wrote


def _result_payload(result: metrics.SceneResult) -> dict:
    return {"token": result.token, "valid": result.valid, "stage_one": dict(result.stage_one),
            "stage_two": dict(result.stage_two), "stage_one_score": result.stage_one_score,
            "stage_two_score": result.stage_two_score, "score": result.score, "error": result.error,
            "extra": dict(result.extra), "detail": dict(result.detail),
            "forensics": [dict(entry) for entry in result.forensics]}


def _result_from(payload: dict) -> metrics.SceneResult:
    return metrics.SceneResult(token=payload["token"], valid=payload["valid"], stage_one=payload["stage_one"],
                               stage_two=payload["stage_two"], stage_one_score=payload["stage_one_score"],
                               stage_two_score=payload["stage_two_score"], score=payload["score"],
                               error=payload["error"], extra=payload["extra"], detail=payload.get("detail", {}))


def evaluate_task(agent_name: str, scene: SceneRef, settings: EvalSettings, cache_root: str,
                  agent_args: dict | None = None, keep_states: bool = False) -> dict:
    """One scene, in whichever process runs it: build or load its cache, evaluate; the parent writes the result
    (and, with `keep_states`, the scored frames' states: `frame_states`, the bytes of simdrive.eval.states).
    The agent's part has its own hard limit (the worker is killed past it)."""
    from simdrive.eval.protocol import evaluate_scene

    started = time.perf_counter()
    cache = get_or_build(Path(cache_root), scene, settings)
    cached = time.perf_counter()
    if cache.dropped:
        payload = {"token": scene.token, "dropped": cache.dropped}
    else:
        supervised.limit(settings.scene_time_limit, "agent")
        traces: list[str] = []
        unsaved_rebuild = False
        try:
            states: dict | None = {} if keep_states else None
            result = evaluate_scene(_agent(agent_name, agent_args), cache, settings, traces, states)
        except StaleCache as stale:  # rebuilt here rather than failing this scene on every run
            log.warning("%s: rebuilding it", stale)
            supervised.limit(CACHE_TIME_LIMIT + settings.scene_time_limit, "cache")
            cache = build_scene_cache(scene, settings)
            unsaved_rebuild = not save_if_writable(cache, Path(cache_root))  # read-only here: the runner removes it
            supervised.limit(settings.scene_time_limit, "agent")
            traces, states = [], {} if keep_states else None
            result = evaluate_scene(_agent(agent_name, agent_args), cache, settings, traces, states)
        payload = _result_payload(result)
        if states and result.valid:
            from simdrive.eval.states import encode

            payload["frame_states"] = encode(states)
        if unsaved_rebuild:
            payload["stale_cache"] = True
        payload["extra"]["agent"] = agent_name  # the run's one name for the agent (not the class's `name`)
        if traces:
            payload["traceback"] = traces[0]
    payload["timing"] = {"cache_s": cached - started, "evaluate_s": time.perf_counter() - cached}
    return payload


def build_cache_task(scene: SceneRef, settings: EvalSettings, cache_root: str) -> dict:
    cache = get_or_build(Path(cache_root), scene, settings)
    return {"token": scene.token, "dropped": cache.dropped}


def _nothing() -> None:
    return None


@dataclass
class RunSummary:
    out: Path
    scenes: int
    evaluated: int
    dropped: int
    invalid: int
    combined: float
    seconds: float
    internal: int = 0  # scenes that failed inside simdrive, not because of the agent (a run to distrust)
    first_internal_error: str = ""


def _ray(function, tasks, workers: int, address: str | None, limits: list[float], info: dict):
    """Ray tasks, at most as many in flight as there are CPUs (so a task's limit runs from about its start);
    one past its limit is cancelled with its worker. Without an address: a fresh local instance with
    `workers` CPUs (never a stray cluster named by RAY_ADDRESS or Ray's state file), shut down at the end;
    with one: that cluster, all of its CPUs. A caller that has already connected Ray keeps its connection."""
    import ray
    from ray.exceptions import RayTaskError, TaskCancelledError, WorkerCrashedError

    ours = not ray.is_initialized()
    if ours and address:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    elif ours:  # metrics collection off: a second less to start (nothing here reads Ray's metrics)
        ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False,
                 configure_logging=False, _system_config={"enable_metrics_collection": False})
    try:
        cpus = int(ray.cluster_resources().get("CPU", workers))
        info.update(nodes=sum(node["Alive"] for node in ray.nodes()), cpus=cpus)
        remote = ray.remote(max_retries=0)(function)
        queue = list(enumerate(tasks))[::-1]
        running: dict = {}
        while queue or running:
            while queue and len(running) < max(1, cpus):
                index, task = queue.pop()
                running[remote.remote(*task)] = [index, time.monotonic() + limits[index]]
            deadline = min(deadline for _, deadline in running.values())
            done, _ = ray.wait(list(running), num_returns=1,
                               timeout=None if deadline == math.inf else max(0.0, deadline - time.monotonic()))
            for ref in done:
                index, _ = running.pop(ref)
                try:
                    yield tasks[index], ray.get(ref)
                except TaskCancelledError:
                    yield tasks[index], supervised.WorkerLost(f"took longer than {limits[index]:g} s: cancelled",
                                                              "agent")
                except WorkerCrashedError as error:
                    yield tasks[index], supervised.WorkerLost(f"worker process died ({error})", "agent")
                except RayTaskError as error:
                    cause = error.cause if isinstance(error.cause, BaseException) else error
                    yield tasks[index], supervised.TaskFailed(type(cause).__name__, str(cause), str(error))
            for ref, entry in running.items():
                if time.monotonic() > entry[1]:
                    ray.cancel(ref, force=True)  # its result (TaskCancelledError) arrives through ray.wait
                    entry[1] = math.inf
    finally:
        if ours:
            ray.shutdown()


def _run(function, tasks, workers, backend, ray_address, description, initializer=None, initargs=(),
         task_limit=CACHE_TIME_LIMIT, start_limit=300.0, ray_limits=None, ray_info=None, output=None, protect=()):
    progress = tqdm(total=len(tasks), desc=description, unit="scene", dynamic_ncols=True,
                    disable=not tasks or os.environ.get("SIMDRIVE_NO_PROGRESS") == "1")
    try:
        if backend == "ray":
            runner = _ray(function, tasks, workers, ray_address, ray_limits or [task_limit] * len(tasks),
                          {} if ray_info is None else ray_info)
        else:
            runner = supervised.run_tasks(function, tasks, workers, task_limit, initializer, initargs, start_limit,
                                          output, protect)
        for item in runner:
            yield item
            progress.update(1)
    finally:
        progress.close()


def _writable_folder(path: Path, option: str) -> None:
    if path.exists() and not path.is_dir():
        raise EvalSetupError(f"{option} {path} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as error:
        raise EvalSetupError(f"{option} {path} is not writable: {error.strerror or error}") from None


def _ray_reachable(address: str | None) -> None:
    try:
        import ray  # noqa: F401
    except ImportError:
        raise EvalSetupError("--backend ray needs Ray: pip install 'simdrive[ray]'") from None
    if not address or address == "auto":
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise EvalSetupError(f"--ray-address {address!r} is not of the form host:port")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as error:
        raise EvalSetupError(f"--ray-address {address}: cannot connect ({error.strerror or error})") from None


@contextmanager
def _import_limit(agent: str, seconds: float):
    """The main process imports the agent's module (to check it and hash its package) under the scene time limit,
    as a worker runs it: a module that sleeps or loops at import is a set-up error, not a hang (a hang in native
    code holding the GIL is not stopped here; the workers' limit, from outside, stops that)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    class Expired(BaseException):  # not an Exception: the registry's net for a failing import lets it through
        pass

    def expired(signum, frame):
        raise Expired

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    except Expired:
        raise EvalSetupError(f"agent {agent!r}: importing it took longer than {seconds:g} s "
                             "(the scene time limit)") from None
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _protected(out: Path, cache: Path) -> tuple[str, ...]:
    """What the agent's workers get read-only: `--out`, where the runner alone writes the results, and the scene
    cache, built before by workers without the agent."""
    return (str(out.resolve()), str(cache.resolve()))


def _check_setup(split: str, settings: EvalSettings, cache_root: str, workers: int, backend: str,
                 ray_address: str | None, agent: str | None = None) -> list[SceneRef]:
    """Everything that can be checked before any work; raises with one line (and costs well under a second)."""
    from simdrive.agents import agent_class
    from simdrive.world.traffic import DEFAULT_ENGINE, traffic_engine

    if not isinstance(workers, int) or workers < 1:
        raise EvalSetupError(f"--workers must be at least 1, got {workers!r}")
    scenes = split_scenes(split)
    if agent is not None:
        with _import_limit(agent, settings.scene_time_limit):
            agent_class(agent)
    traffic_engine(settings.traffic or DEFAULT_ENGINE)
    _writable_folder(Path(cache_root), "--cache-dir")
    if backend == "ray":
        _ray_reachable(ray_address)
    elif backend != "local":
        raise EvalSetupError(f"--backend must be local or ray, got {backend!r}")
    return scenes


def build_cache(split: str, settings: EvalSettings, cache_root: str = "cache", workers: int = 1,
                backend: str = "local", ray_address: str | None = None, tokens=None, families=None,
                limit: int | None = None) -> tuple[Path, int, int]:
    every_scene = _check_setup(split, settings, cache_root, workers, backend, ray_address)
    directory = cache_dir(Path(cache_root), settings)
    scenes = select_scenes(every_scene, split, tokens, families, limit)
    tasks = [(scene, settings, str(directory)) for scene in scenes]
    dropped = 0
    for task, result in _run(build_cache_task, tasks, workers, backend, ray_address, f"cache {split}"):
        if isinstance(result, Exception):
            raise RuntimeError(f"scene cache of {task[0].token} failed: {result}") from result
        dropped += bool(result["dropped"])
    return directory, len(scenes), dropped


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def _agent_package(cls) -> dict:
    """The distribution that provides the agent's module, with its version (empty if not installed)."""
    from importlib.metadata import packages_distributions, version

    top = cls.__module__.split(".")[0]
    names = packages_distributions().get(top, [])
    return {"name": names[0], "version": version(names[0])} if names else {}


def _is_library(path: Path) -> bool:
    """Whether `path` belongs to the interpreter or an installed library (versioned by `_versions`, not hashed)."""
    roots = {Path(p).resolve() for p in (sys.prefix, sys.base_prefix, sys.exec_prefix)}
    return any(part in ("site-packages", "dist-packages") for part in path.parts) or any(
        root in path.parents for root in roots if root != Path("/"))


def agent_tree(cls) -> dict:
    """Digest of every file the agent's plans may depend on beyond simdrive's own source (`simdrive_source`): all
    files of the agent's own top-level package, its modules, data and weights kept there at default paths (for a
    built-in agent the `simdrive.agents` folder, checkpoints included); for an agent module outside any package,
    that module and every module it has loaded from its folder. A changed helper module or a checkpoint retrained
    in place changes it, so `--resume` redoes the scenes. Files outside (a checkpoint elsewhere) enter through
    the `--agent-arg` that names them (`agent_files`)."""
    module = sys.modules[cls.__module__]
    top = cls.__module__.split(".")[0]
    package = sys.modules["simdrive.agents" if top == "simdrive" else top]
    if getattr(package, "__path__", None):  # a package: all of its files
        root = Path(next(iter(package.__path__))).resolve()
        paths = [p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    else:  # a lone module: itself and the modules loaded from beside it
        file = getattr(module, "__file__", None)
        if not file:
            return {"root": "", "files": 0, "digest": ""}
        root = Path(file).resolve().parent
        paths = {Path(f).resolve() for m in list(sys.modules.values())
                 if isinstance(f := getattr(m, "__file__", None), str) and Path(f).resolve().parent == root}
    if top != "simdrive" and _is_library(root):  # an installed distribution: its version says it (`agent_package`)
        return {"root": root.name, "files": 0, "digest": ""}
    digest = hashlib.sha256()
    paths = sorted(paths)
    for path in paths:
        digest.update(str(path.relative_to(root)).encode() + b"\0" + hashlib.sha256(path.read_bytes()).digest())
    return {"root": root.name, "files": len(paths), "digest": digest.hexdigest()[:16]}


def run_identity(agent: str, settings: EvalSettings, cache_directory: Path, agent_args: dict | None = None,
                 keep_states: bool = False) -> dict:
    """What a scene result depends on; `--resume` keeps a finished scene only if its identity is this one.
    The agent enters by its class's source, its package's files (`agent_tree`: helper modules, default
    checkpoints) and its arguments; arguments that name files (checkpoints) by their contents' digest.
    `keep_states` too: a scene file of a run that kept states names a states file, one without does not."""
    from simdrive.agents import agent_class

    cls = agent_class(agent)
    try:
        source = _digest(Path(inspect.getsourcefile(cls) or ""))
    except (OSError, TypeError):
        source = ""
    arguments = agent_args or {}
    files = {key: _digest(Path(value)) for key, value in arguments.items()
             if isinstance(value, str) and Path(value).is_file()}
    identity = {"agent": agent, "agent_class": f"{cls.__module__}:{cls.__qualname__}", "agent_source": source,
                "agent_tree": agent_tree(cls),
                "agent_args": arguments, "agent_files": files, "agent_package": _agent_package(cls),
                "settings": settings.result_fields(), "scene_cache": cache_directory.name,
                "simdrive_source": source_version(), "keep_states": keep_states}
    return json.loads(json.dumps(identity))  # as it reads back from a scene file (tuples become lists)


def _finished(path: Path, identity: dict, manifest: dict) -> tuple[dict | None, str]:
    """A finished scene result that this run can keep, or None with the reason to redo it."""
    try:
        data = path.read_bytes()
        payload = json.loads(data)
    except FileNotFoundError:
        return None, "missing"
    except (OSError, ValueError):
        return None, "unreadable"
    if not isinstance(payload, dict) or payload.get("token") != path.stem:
        return None, "unreadable"
    if manifest.get(path.stem) != hashlib.sha256(data).hexdigest():
        return None, "not as the runner wrote it (not in its manifest)"
    if payload.get("identity") != identity:
        return None, "of another agent, settings or code"
    if payload.get("internal"):
        return None, "failed inside simdrive"
    return payload, ""


def _read_manifest(out: Path) -> dict:
    try:
        manifest = json.loads((out / MANIFEST).read_text())
    except (OSError, ValueError):
        return {}
    return manifest if isinstance(manifest, dict) else {}


def _kept(out: Path, scenes: list[SceneRef], identity: dict, manifest: dict) -> dict[str, dict]:
    """The finished scenes `--resume` keeps (by token); the others' files are removed, to be redone. A scene is
    kept only if its file is byte for byte what the runner wrote (its digest in `manifest`): a file written by
    anything else, an agent included, is redone."""
    kept, redo = {}, Counter()
    for scene in scenes:
        path = out / "scenes" / f"{scene.token}.json"
        payload, reason = _finished(path, identity, manifest)
        if payload is None:
            path.unlink(missing_ok=True)
            redo[reason] += 1
        else:
            kept[scene.token] = payload
    log.info("resume: keeping %d finished scenes, redoing %d (%s)", len(kept), len(scenes) - len(kept),
             ", ".join(f"{n} {why}" for why, n in redo.items()) or "none")
    return kept


def _write_errors(path: Path, payloads: list[dict]) -> None:
    """errors.log: every failed scene's reason and, where there is one, its traceback (scene order)."""
    blocks = [f"== {p['token']}: {p['error']}\n{p.get('traceback', '').rstrip()}\n" for p in payloads if p.get("error")]
    if blocks:
        path.write_text("\n".join(blocks))
    else:
        path.unlink(missing_ok=True)


@contextmanager
def _run_lock(out: Path):
    """One evaluation per run folder at a time (a second one would interleave its scenes with the first's). A POSIX
    record lock: held by this process only (not by forked workers), released the moment it dies."""
    with (out / ".lock").open("a+") as handle:
        try:
            fcntl.lockf(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.seek(0)
            raise EvalSetupError(f"--out {out} is in use by another evaluation (pid {handle.read().strip() or '?'})"
                                 ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(str(os.getpid()))
        handle.flush()
        yield


@contextmanager
def _interruptible():
    """SIGTERM stops the run like Ctrl-C does (workers killed, finished scenes kept); records which came."""
    received = [signal.SIGINT]
    if threading.current_thread() is not threading.main_thread():
        yield received
        return

    def terminate(signum, frame):
        received[0] = signum
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        yield received
    finally:
        signal.signal(signal.SIGTERM, previous)


def _failed_scene(scene: SceneRef, agent: str, failure: Exception) -> dict:
    """The result of a scene whose task did not return: the agent's failure (its worker died or ran past the
    limit while the agent ran) or simdrive's own (an exception out of the cache or the simulation)."""
    extra = {"scenario": scene.family, "seed": scene.seed, "agent": agent}
    if isinstance(failure, supervised.WorkerLost) and failure.phase == "agent" and not failure.outside:
        return _result_payload(metrics.invalid_scene(scene.token, f"scene {failure}", extra=extra))
    payload = _result_payload(metrics.invalid_scene(scene.token, f"internal error: {failure}", extra=extra))
    payload.update(internal=True, traceback=getattr(failure, "traceback", ""))
    return payload


def _format(value) -> str:
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.6f}"
    return str(value)


def write_report(rows: list[dict], path: Path) -> None:
    columns = list(rows[0]) if rows else list(metrics.REPORT_COLUMNS)
    for row in rows:
        columns += [key for key in row if key not in columns]
    with path.open("w", newline="") as stream:
        writer = csv.writer(stream, lineterminator="\n")
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_format(row.get(column, "")) for column in columns])


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                              cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    found = {"python": platform.python_version()}
    for package in ("simdrive", "highway-env", "gymnasium", "numpy", "shapely", "scipy", "torch"):
        try:
            found[package] = version(package)
        except PackageNotFoundError:
            pass
    return found


def run_eval(agent: str, split: str, settings: EvalSettings, out: str | Path | None = None,
             workers: int = 1, backend: str = "local", resume: bool = False, cache_root: str = "cache",
             ray_address: str | None = None, agent_args: dict | None = None, tokens=None, families=None,
             limit: int | None = None, keep_states: bool = False) -> RunSummary:
    """Evaluate `agent` (constructed with `agent_args`) on `split` (a name or a split file), or on the scenes of
    it that `tokens`, `families` and `limit` select; results, report and metadata in `out`. `keep_states` also
    keeps each scene's scored states beside its result (simdrive.eval.states)."""
    started = time.time()
    every_scene = _check_setup(split, settings, cache_root, workers, backend, ray_address, agent)
    label = split_label(split)
    scenes = select_scenes(every_scene, split, tokens, families, limit)
    agent_args = dict(agent_args or {})
    out = Path(out or default_out(label, agent, settings, agent_args))
    _writable_folder(out, "--out")
    directory = cache_dir(Path(cache_root), settings)  # a subset shares the split's cache
    identity = run_identity(agent, settings, directory, agent_args, keep_states)
    with _run_lock(out), _interruptible() as received:
        scene_dir = out / "scenes"
        scene_dir.mkdir(exist_ok=True)
        for stale in scene_dir.glob("*.tmp"):  # left by a writer that was killed
            stale.unlink()
        manifest = _read_manifest(out) if resume else {}
        if not resume:
            (out / MANIFEST).unlink(missing_ok=True)
            earlier = list(scene_dir.glob("*.json"))
            if earlier:
                log.info("replacing the %d scene results of the earlier run in %s (--resume would keep what "
                         "matches)", len(earlier), out)
            for path in earlier + list(scene_dir.glob(f"*{STATES_SUFFIX}")):
                path.unlink()
        payloads = _kept(out, scenes, identity, manifest) if resume else {}
        manifest = {token: digest for token, digest in manifest.items() if token in payloads}
        tasks = [(agent, scene, settings, str(directory), agent_args, keep_states) for scene in scenes
                 if scene.token not in payloads]
        for task in tasks:  # a scene redone leaves no states of its earlier result behind
            states_path(scene_dir, task[1].token).unlink(missing_ok=True)
        ray_info = {"address": ray_address or "local"} if backend == "ray" else None
        cached = [scene_path(directory, task[1]).is_file() for task in tasks]
        ray_limits = [settings.scene_time_limit + (0.0 if hit else CACHE_TIME_LIMIT) for hit in cached]
        try:
            # The agent is constructed once first where a cache is missing (no cache is built for an agent that
            # cannot be: the local agent workers start only after the cache phase) and on Ray (its workers
            # construct the agent as they go).
            if backend == "ray" or not all(cached):
                for _ in supervised.run_tasks(_nothing, [()], 1, 60.0, _agent, (agent, agent_args),
                                              settings.scene_time_limit):
                    pass
            if backend == "local" and tasks:  # the cache first, by workers without the agent: its own only read it
                for _ in _run(build_cache_task, [(task[1], settings, str(directory)) for task in tasks], workers,
                              backend, ray_address, f"scene cache for {label}"):
                    pass  # a scene whose cache cannot be built fails in its own evaluation, with the reason
            for task, result in _run(evaluate_task, tasks, workers, backend, ray_address,
                                     f"{agent_label(agent, agent_args)} on {label}",
                                     initializer=_agent, initargs=(agent, agent_args),
                                     start_limit=settings.scene_time_limit, ray_limits=ray_limits,
                                     ray_info=ray_info, output=str(out / "agents.log"),
                                     protect=_protected(out, directory)):
                scene = task[1]
                payload = result if isinstance(result, dict) else _failed_scene(scene, agent, result)
                if payload.pop("stale_cache", False):  # rebuilt in a worker that could not keep it: next time
                    scene_path(directory, scene).unlink(missing_ok=True)
                payload["identity"] = identity
                states = payload.pop("frame_states", None)
                if states is not None:  # before the result that names it, as the result before the manifest
                    write_atomically(states_path(scene_dir, scene.token), states)
                    payload["states"] = {"file": states_path(scene_dir, scene.token).name, "sha256": digest(states)}
                data = _encoded(payload)
                manifest[scene.token] = hashlib.sha256(data).hexdigest()
                _write_json(out / MANIFEST, manifest)  # first: a scene file on disk is always in the manifest
                write_atomically(scene_dir / f"{scene.token}.json", data)
                payloads[scene.token] = payload
        except supervised.WorkerStartFailed as error:
            raise EvalSetupError(f"agent {agent!r} could not be constructed: {error}") from None
        except KeyboardInterrupt:
            raise EvalInterrupted(out, len(payloads), len(scenes), received[0]) from None

    results, dropped, timings, internal = [], [], {}, []
    for scene in scenes:
        payload = payloads[scene.token]
        timings[scene.token] = payload.get("timing")
        if "dropped" in payload:
            dropped.append({"token": scene.token, "reason": payload["dropped"]})
        else:
            results.append(_result_from(payload))
            if payload.get("internal"):
                internal.append(payload["error"])
    rows = metrics.report_rows(results)
    write_report(rows, out / "report.csv")
    _write_errors(out / "errors.log", [payloads[scene.token] for scene in scenes])
    combined = next(float(r["score"]) for r in rows if r["token"] == metrics.COMBINED_TOKEN) if results else math.nan
    invalid = sum(not r.valid for r in results)
    seconds = time.time() - started
    _write_json(out / "metadata.json", {
        "agent": agent, "agent_args": agent_args, "split": label, "split_file": "" if split == label else split,
        "subset": {"tokens": list(tokens or []), "families": list(families or []), "limit": limit}
        if (tokens or families or limit) else None,
        "protocol": settings.protocol, "human_filter": settings.human_filter,
        "scenes": len(results), "valid_scenes": len(results) - invalid, "dropped_scenes": dropped,
        "internal_failures": len(internal), "identity": identity,
        "settings": settings.as_dict(), "command": " ".join(sys.argv), "commit": _git_commit(),
        "code_version": code_version(), "versions": _versions(), "machine": {
            "platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count()},
        "workers": workers, "backend": backend, "ray": ray_info, "resumed": resume, "seconds": seconds,
        "scene_timings": timings, "cache": str(directory),
    })
    try:
        from simdrive.report.tables import write_summary

        write_summary(out)
    except ImportError:  # the report module is optional for the runner
        pass
    return RunSummary(out, len(scenes), len(results), len(dropped), invalid, combined, seconds, len(internal),
                      internal[0] if internal else "")
