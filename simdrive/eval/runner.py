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
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from simdrive import metrics
from simdrive.eval.cache import cache_dir, get_or_build
from simdrive.eval.settings import EvalSettings, code_version
from simdrive.scenarios import SceneRef, split_scenes

_AGENTS: dict[str, object] = {}


def _agent(name: str):
    if name not in _AGENTS:
        from simdrive.agents import load_agent

        _AGENTS[name] = load_agent(name)
    return _AGENTS[name]


def _write_json(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(handle, "w") as stream:
        json.dump(payload, stream, indent=1, sort_keys=True, allow_nan=True)
    os.replace(temporary, path)


def _result_payload(result: metrics.SceneResult) -> dict:
    return {"token": result.token, "valid": result.valid, "stage_one": dict(result.stage_one),
            "stage_two": dict(result.stage_two), "stage_one_score": result.stage_one_score,
            "stage_two_score": result.stage_two_score, "score": result.score, "error": result.error,
            "extra": dict(result.extra)}


def _result_from(payload: dict) -> metrics.SceneResult:
    return metrics.SceneResult(token=payload["token"], valid=payload["valid"], stage_one=payload["stage_one"],
                               stage_two=payload["stage_two"], stage_one_score=payload["stage_one_score"],
                               stage_two_score=payload["stage_two_score"], score=payload["score"],
                               error=payload["error"], extra=payload["extra"])


def evaluate_task(agent_name: str, scene: SceneRef, settings: EvalSettings, cache_root: str, out: str) -> dict:
    """One scene, in whichever process runs it: build or load its cache, evaluate, write the result."""
    from simdrive.eval.protocol import evaluate_scene

    started = time.perf_counter()
    cache = get_or_build(Path(cache_root), scene, settings)
    cached = time.perf_counter()
    if cache.dropped:
        payload = {"token": scene.token, "dropped": cache.dropped}
    else:
        payload = _result_payload(evaluate_scene(_agent(agent_name), cache, settings))
    payload["timing"] = {"cache_s": cached - started, "evaluate_s": time.perf_counter() - cached}
    _write_json(Path(out) / "scenes" / f"{scene.token}.json", payload)
    return payload


def build_cache_task(scene: SceneRef, settings: EvalSettings, cache_root: str) -> dict:
    cache = get_or_build(Path(cache_root), scene, settings)
    return {"token": scene.token, "dropped": cache.dropped}


@dataclass
class RunSummary:
    out: Path
    scenes: int
    evaluated: int
    dropped: int
    invalid: int
    combined: float
    seconds: float


def _pool(function, tasks, workers: int):
    """Yields (task, result or exception) from a process pool; stops at the first dead worker and then
    returns the tasks left unfinished (a dead worker breaks the whole pool, so which task killed it is
    not known)."""
    unfinished = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(function, *task): task for task in tasks}
        while futures:
            done, _ = wait(futures, return_when=FIRST_COMPLETED)
            for future in done:
                task = futures.pop(future)
                try:
                    yield task, future.result()
                except BrokenProcessPool:
                    unfinished.append(task)
                except Exception as error:  # noqa: BLE001 - reported as the scene's error
                    yield task, error
    return unfinished


def _local(function, tasks, workers: int, progress):
    """Run `function(*task)` for each task, yielding (task, result or exception). With several workers, a
    worker that dies (an agent that crashed the interpreter) costs only its own scene: the scenes left
    unfinished by the broken pool are rerun one per process, and the one that dies again is reported."""
    if workers <= 1:
        for task in tasks:
            try:
                yield task, function(*task)
            except Exception as error:  # noqa: BLE001
                yield task, error
            progress.update(1)
        return
    suspects = []
    runner = _pool(function, tasks, workers)
    while True:
        try:
            task, result = next(runner)
        except StopIteration as stop:
            suspects = stop.value or []
            break
        yield task, result
        progress.update(1)
    for task in suspects:
        alone = _pool(function, [task], 1)
        try:
            while True:
                yield next(alone)
        except StopIteration as stop:
            if stop.value:
                yield task, RuntimeError("worker process died")
        progress.update(1)


def _ray(function, tasks, workers: int, progress, address: str | None):
    import ray

    if not ray.is_initialized():
        ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
                 log_to_driver=False, configure_logging=False)
    remote = ray.remote(function)
    refs = {remote.remote(*task): task for task in tasks}
    while refs:
        done, _ = ray.wait(list(refs), num_returns=1)
        task = refs.pop(done[0])
        try:
            yield task, ray.get(done[0])
        except Exception as error:  # noqa: BLE001
            yield task, error
        progress.update(1)


def _run(function, tasks, workers, backend, ray_address, description):
    progress = tqdm(total=len(tasks), desc=description, unit="scene", dynamic_ncols=True,
                    disable=not tasks or os.environ.get("SIMDRIVE_NO_PROGRESS") == "1")
    try:
        runner = _ray(function, tasks, workers, progress, ray_address) if backend == "ray" else _local(
            function, tasks, workers, progress)
        yield from runner
    finally:
        progress.close()


def build_cache(split: str, settings: EvalSettings, cache_root: str = "cache", workers: int = 1,
                backend: str = "local", ray_address: str | None = None) -> tuple[Path, int, int]:
    scenes = split_scenes(split)
    directory = cache_dir(Path(cache_root), split, scenes, settings)
    tasks = [(scene, settings, str(directory)) for scene in scenes]
    dropped = 0
    for _, result in _run(build_cache_task, tasks, workers, backend, ray_address, f"cache {split}"):
        if isinstance(result, Exception):
            raise result
        dropped += bool(result["dropped"])
    return directory, len(scenes), dropped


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
             ray_address: str | None = None) -> RunSummary:
    started = time.time()
    scenes = split_scenes(split)
    out = Path(out or Path("runs") / split / agent)
    scene_dir = out / "scenes"
    if not resume and scene_dir.exists():
        for stale in scene_dir.glob("*.json"):
            stale.unlink()
    done = {path.stem for path in scene_dir.glob("*.json")} if resume else set()
    directory = cache_dir(Path(cache_root), split, scenes, settings)
    tasks = [(agent, scene, settings, str(directory), str(out)) for scene in scenes if scene.token not in done]
    for task, result in _run(evaluate_task, tasks, workers, backend, ray_address, f"{agent} on {split}"):
        if isinstance(result, Exception):  # not the agent's failure: the simulation or the cache failed
            scene = task[1]
            failed = metrics.invalid_scene(scene.token, f"internal error: {type(result).__name__}: {result}",
                                           extra={"scenario": scene.family, "seed": scene.seed, "agent": agent})
            _write_json(scene_dir / f"{scene.token}.json", _result_payload(failed))

    results, dropped, timings = [], [], {}
    for scene in scenes:
        payload = json.loads((scene_dir / f"{scene.token}.json").read_text())
        timings[scene.token] = payload.pop("timing", None)
        if "dropped" in payload:
            dropped.append({"token": scene.token, "reason": payload["dropped"]})
        else:
            results.append(_result_from(payload))
    rows = metrics.report_rows(results)
    write_report(rows, out / "report.csv")
    combined = next(float(r["score"]) for r in rows if r["token"] == metrics.COMBINED_TOKEN) if results else math.nan
    invalid = sum(not r.valid for r in results)
    seconds = time.time() - started
    _write_json(out / "metadata.json", {
        "agent": agent, "split": split, "protocol": settings.protocol, "human_filter": settings.human_filter,
        "scenes": len(results), "valid_scenes": len(results) - invalid, "dropped_scenes": dropped,
        "settings": settings.as_dict(), "command": " ".join(sys.argv), "commit": _git_commit(),
        "code_version": code_version(), "versions": _versions(), "machine": {
            "platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count()},
        "workers": workers, "backend": backend, "resumed": resume, "seconds": seconds, "scene_timings": timings,
        "cache": str(directory),
    })
    try:
        from simdrive.report.tables import write_summary

        write_summary(out)
    except ImportError:  # the report module is optional for the runner
        pass
    return RunSummary(out, len(scenes), len(results), len(dropped), invalid, combined, seconds)
