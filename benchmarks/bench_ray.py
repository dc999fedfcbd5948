"""Backends compared in one run, warm cache: the local process pool, Ray on its own local instance, and Ray
on a 2-node cluster on loopback (1 CPU per node); then the scaling of the local pool with workers.

    python benchmarks/bench_ray.py [--split navtest-mini] [--scaling-split navtest] [--agent constant_velocity] [--json]

Times are those of `run_eval` (start-up and shutdown of Ray's local instance included), reports compared
byte for byte.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("SIMDRIVE_NO_PROGRESS", "1")

from simdrive.eval.loopback import LoopbackCluster  # noqa: E402
from simdrive.eval.runner import build_cache, run_eval  # noqa: E402
from simdrive.eval.settings import EvalSettings  # noqa: E402


def _timed(agent, split, settings, **kwargs) -> tuple[float, bytes]:
    out = Path(tempfile.mkdtemp(prefix="simdrive-bench-ray-"))
    start = time.perf_counter()
    run_eval(agent, split, settings, out=out, **kwargs)
    return time.perf_counter() - start, (out / "report.csv").read_bytes()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", default="navtest-mini")
    parser.add_argument("--scaling-split", default="navtest", help="'' to skip the scaling runs")
    parser.add_argument("--agent", default="constant_velocity")
    parser.add_argument("--cache-dir", default="cache", help="scene cache root (built first where missing)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    settings = EvalSettings()
    common = {"cache_root": args.cache_dir}
    results = {"split": args.split, "agent": args.agent, "cpus": os.cpu_count(), "backends": [], "scaling": []}
    build_cache(args.split, settings, workers=2, **common)
    runs = [("local pool", {"workers": 2}), ("Ray, local instance", {"workers": 2, "backend": "ray"})]
    reports = []
    for what, kwargs in runs:
        seconds, report = _timed(args.agent, args.split, settings, **kwargs, **common)
        results["backends"].append({"what": what, "seconds": seconds})
        reports.append(report)
    with LoopbackCluster(nodes=2, cpus_per_node=1) as cluster:
        seconds, report = _timed(args.agent, args.split, settings, backend="ray", ray_address=cluster.address,
                                 **common)
    results["backends"].append({"what": "Ray, 2-node loopback cluster (1 CPU each)", "seconds": seconds})
    reports.append(report)
    results["reports_identical"] = len(set(reports)) == 1
    base = results["backends"][0]["seconds"]
    for run in results["backends"]:
        run["ratio"] = run["seconds"] / base
    if args.scaling_split:
        build_cache(args.scaling_split, settings, workers=2, **common)
        cpus = os.cpu_count() or 1
        for backend, workers in [("local", n) for n in range(1, cpus + 1)] + [("ray", cpus)]:
            seconds, _ = _timed(args.agent, args.scaling_split, settings, workers=workers, backend=backend, **common)
            results["scaling"].append({"split": args.scaling_split, "backend": backend, "workers": workers,
                                       "seconds": seconds})
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    print(f"{args.agent} on {args.split}, warm cache, {results['cpus']} CPUs; reports identical: "
          f"{results['reports_identical']}")
    for run in results["backends"]:
        print(f"  {run['what']:<44} {run['seconds']:6.1f} s  {run['ratio']:.2f}x")
    for run in results["scaling"]:
        print(f"  {run['split']} {run['backend']}, {run['workers']} workers: {run['seconds']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
