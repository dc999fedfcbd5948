"""Evaluation throughput: scenes/s of `simdrive eval` on a split, cold and warm cache, 1 and 2 workers,
peak memory per worker, and where the time goes (simulation, agent, scoring) from a profile.

    python benchmarks/bench_eval.py [--split navtest-mini] [--agents constant_velocity pdm_closed] [--json]
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("SIMDRIVE_NO_PROGRESS", "1")

from simdrive.scenarios import split_scenes  # noqa: E402

from simdrive.eval.cache import cache_dir  # noqa: E402
from simdrive.eval.runner import build_cache, evaluate_task, run_eval  # noqa: E402
from simdrive.eval.settings import EvalSettings  # noqa: E402


def _peak_child_mb() -> float:
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024


def _profile_shares(agent: str, split: str, cache_root: str, settings: EvalSettings) -> dict:
    """Share of evaluation time in the simulation, the agent, and the scoring (warm cache). The scenes run in
    this process: `run_eval` would run them in worker processes, out of the profiler's sight."""
    scenes = split_scenes(split)
    directory = str(cache_dir(Path(cache_root), settings))
    profiler = cProfile.Profile()
    profiler.enable()
    for scene in scenes:
        evaluate_task(agent, scene, settings, directory)
    profiler.disable()
    stats = pstats.Stats(profiler)
    total = max(value[3] for value in stats.stats.values())

    def cumulative(fragment: str, function: str) -> float:
        return max((v[3] for (path, _, name), v in stats.stats.items() if fragment in path and name == function),
                   default=0.0)

    simulation = cumulative("simdrive/eval/execute.py", "run_frames")
    planning = cumulative("simdrive/eval/execute.py", "call_agent_batch")
    scoring = cumulative("metrics/score.py", "score_frame")
    return {"total_s": total, "simulation": simulation / total, "agent": planning / total, "scoring": scoring / total}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", default="navtest-mini")
    parser.add_argument("--agents", nargs="+", default=["constant_velocity", "pdm_closed"])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    settings = EvalSettings()
    scenes = len(split_scenes(args.split))
    cache_root = tempfile.mkdtemp(prefix="simdrive-bench-cache-")
    results = {"split": args.split, "scenes": scenes, "cpus": os.cpu_count(), "runs": []}
    try:
        for workers in (1, 2):
            shutil.rmtree(cache_root, ignore_errors=True)
            start = time.perf_counter()
            build_cache(args.split, settings, cache_root=cache_root, workers=workers)
            results["runs"].append({"what": "cache build (cold)", "workers": workers,
                                    "seconds": time.perf_counter() - start})
        for agent in args.agents:
            for workers in (1, 2):
                out = tempfile.mkdtemp()
                start = time.perf_counter()
                run_eval(agent, args.split, settings, out=out, workers=workers, cache_root=cache_root)
                seconds = time.perf_counter() - start
                shutil.rmtree(out)
                results["runs"].append({"what": f"eval {agent} (warm cache)", "workers": workers, "seconds": seconds,
                                        "scenes_per_s": scenes / seconds})
        results["peak_worker_rss_mb"] = _peak_child_mb()
        results["peak_main_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        results["profile"] = {agent: _profile_shares(agent, args.split, cache_root, settings) for agent in args.agents}
    finally:
        shutil.rmtree(cache_root, ignore_errors=True)
    if args.json:
        print(json.dumps(results, indent=2))
        return
    print(f"{args.split}: {scenes} scenes, {results['cpus']} CPUs")
    for run in results["runs"]:
        rate = f"{run['scenes_per_s']:.2f} scenes/s" if "scenes_per_s" in run else ""
        print(f"  {run['what']:<36} workers {run['workers']}  {run['seconds']:7.1f} s  {rate}")
    print(f"  peak RSS: worker {results['peak_worker_rss_mb']:.0f} MB, main {results['peak_main_rss_mb']:.0f} MB")
    for agent, shares in results["profile"].items():
        print(f"  profile {agent}: simulation {shares['simulation']:.0%}, agent {shares['agent']:.0%}, "
              f"scoring {shares['scoring']:.0%} of {shares['total_s']:.1f} s")


if __name__ == "__main__":
    sys.exit(main())
