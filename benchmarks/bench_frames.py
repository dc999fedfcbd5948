"""Batched against sequential frames: `simdrive eval` wall time with a warm cache, both modes alternating in one
run (the machine is shared: compare the ratio), reports compared byte for byte, peak worker memory; and the frames
alone (every two-stage frame of the split executed with a constant-velocity plan in this process, both ways,
the states compared bit for bit).

    python benchmarks/bench_frames.py [--split navtest-mini] [--agents constant_velocity pdm_closed]
                                      [--workers 2] [--rounds 2] [--protocol two-stage] [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("SIMDRIVE_NO_PROGRESS", "1")

import numpy as np  # noqa: E402
from simdrive.scenarios import split_scenes  # noqa: E402

from simdrive.eval.cache import cache_dir, get_or_build  # noqa: E402
from simdrive.eval.execute import PREV_STEP, run_frames  # noqa: E402
from simdrive.eval.protocol import stage_two_worlds  # noqa: E402
from simdrive.eval.runner import build_cache, run_eval  # noqa: E402
from simdrive.eval.settings import EvalSettings  # noqa: E402
from simdrive.types import Trajectory  # noqa: E402


def _constant_velocity(world) -> Trajectory:
    t = np.arange(1, 9) * 0.5
    return Trajectory(np.stack([world.ego.state[3] * t, 0 * t, 0 * t], axis=1))


def _same(a, b) -> bool:
    """The two frames' metric inputs hold the same executed states and objects, bit for bit."""
    def arrays(frame):
        return [value for value in vars(frame.inputs.ego).values() if isinstance(value, np.ndarray)] + [
            value for value in vars(frame.inputs.objects).values() if isinstance(value, np.ndarray)] + [
            frame.inputs.red]

    return all(x is None and y is None or np.array_equal(x, y, equal_nan=True)
               for x, y in zip(arrays(a), arrays(b), strict=True))


def frames_alone(split: str, settings: EvalSettings, cache_root: str, rounds: int) -> dict:
    """Seconds to execute every frame of every scene of `split` (one scene's frames a batch), both ways."""
    caches = [get_or_build(cache_dir(Path(cache_root), settings), scene, settings) for scene in split_scenes(split)]
    caches = [cache for cache in caches if not cache.dropped]
    seconds, identical, frames = {"sequential": [], "batched": []}, True, 0
    for _ in range(rounds):
        for mode in ("sequential", "batched"):
            elapsed, done = 0.0, []
            for cache in caches:
                worlds = [cache.world(0), cache.world(PREV_STEP), *stage_two_worlds(cache)]
                plans = [_constant_velocity(world) for world in worlds]
                start = time.perf_counter()
                done.append(run_frames(worlds, plans, batched=mode == "batched"))
                elapsed += time.perf_counter() - start
            seconds[mode].append(elapsed)
            if mode == "sequential":
                reference = done
            else:
                pairs = [(a, b) for x, y in zip(reference, done, strict=True) for a, b in zip(x, y, strict=True)]
                identical &= all(_same(a, b) for a, b in pairs)
                frames = sum(len(x) for x in done)
    return {"frames": frames, "sequential_s": seconds["sequential"], "batched_s": seconds["batched"],
            "speedup": statistics.median(seconds["sequential"]) / statistics.median(seconds["batched"]),
            "states_identical": identical}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", default="navtest-mini")
    parser.add_argument("--agents", nargs="+", default=["constant_velocity", "pdm_closed"])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--protocol", default="two-stage")
    parser.add_argument("--cache-dir", default="cache", help="scene cache root (built first where missing)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    base = EvalSettings(protocol=args.protocol)
    start = time.perf_counter()
    build_cache(args.split, base, cache_root=args.cache_dir, workers=args.workers)
    results = {"split": args.split, "protocol": args.protocol, "workers": args.workers, "cpus": os.cpu_count(),
               "cache_s": time.perf_counter() - start, "agents": {}}
    for agent in args.agents:
        seconds, reports = {"sequential": [], "batched": []}, {}
        for _ in range(args.rounds):
            for mode in ("sequential", "batched"):
                out = Path(tempfile.mkdtemp(prefix="simdrive-bench-frames-"))
                start = time.perf_counter()
                run_eval(agent, args.split, dataclasses.replace(base, frames=mode), out=out, workers=args.workers,
                         cache_root=args.cache_dir)
                seconds[mode].append(time.perf_counter() - start)
                reports.setdefault(mode, (out / "report.csv").read_bytes())
                shutil.rmtree(out)
        sequential, batched = (statistics.median(seconds[m]) for m in ("sequential", "batched"))
        results["agents"][agent] = {"sequential_s": seconds["sequential"], "batched_s": seconds["batched"],
                                    "speedup": sequential / batched,
                                    "reports_identical": reports["sequential"] == reports["batched"]}
    results["peak_worker_rss_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    if args.protocol == "two-stage":
        results["frames_alone"] = frames_alone(args.split, base, args.cache_dir, args.rounds)
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print(f"{args.split} {args.protocol}, {args.workers} workers, {results['cpus']} CPUs "
              f"(cache {results['cache_s']:.1f} s)")
        for agent, run in results["agents"].items():
            print(f"  {agent:<20} sequential {' / '.join(f'{s:.1f}' for s in run['sequential_s'])} s, batched "
                  f"{' / '.join(f'{s:.1f}' for s in run['batched_s'])} s: {run['speedup']:.2f}x, reports "
                  f"{'identical' if run['reports_identical'] else 'DIFFER'}")
        print(f"  peak worker RSS {results['peak_worker_rss_mb']:.0f} MB")
        alone = results.get("frames_alone")
        if alone:
            print(f"  frames alone ({alone['frames']} frames, one process): sequential "
                  f"{' / '.join(f'{s:.1f}' for s in alone['sequential_s'])} s, batched "
                  f"{' / '.join(f'{s:.1f}' for s in alone['batched_s'])} s: {alone['speedup']:.2f}x, states "
                  f"{'identical' if alone['states_identical'] else 'DIFFER'}")
    identical = all(run["reports_identical"] for run in results["agents"].values())
    return 0 if identical and results.get("frames_alone", {}).get("states_identical", True) else 1


if __name__ == "__main__":
    sys.exit(main())
