"""Time EPDMS frame scoring where the evaluation does it: ``metrics.score_pair`` (and the forensics'
``metrics.score_findings``) inside a two-stage evaluation of one agent on a split.

Both functions are wrapped with a timer (and, with ``--profile``, a cProfile of just their calls); everything else
of the evaluation (the agent, the rollouts) runs as usual and is not counted. Each repetition evaluates every
scene of the split once; the scene caches are built (or loaded) first, outside the timing.

    .venv/bin/python benchmarks/bench_scoring.py --split navtest-mini --agent constant_velocity --repeat 3
    .venv/bin/python benchmarks/bench_scoring.py --scenes 8 --profile 25

Prints ms per ``score_pair`` call (two frames each) per repetition, and the best and median over repetitions.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time
from pathlib import Path

from simdrive.agents.registry import agent_class
from simdrive.scenarios import split_scenes

from simdrive import metrics
from simdrive.eval.cache import cache_dir, get_or_build
from simdrive.eval.protocol import evaluate_scene
from simdrive.eval.settings import EvalSettings


class Timed:
    """Replaces ``metrics.<name>`` (the attribute the protocol calls) with a wrapper that sums its time."""

    def __init__(self, name: str, profiler: cProfile.Profile | None):
        self.name = name
        self.original = getattr(metrics, name)
        self.profiler = profiler
        self.seconds = 0.0
        self.calls = 0

    def __call__(self, *args, **kwargs):
        if self.profiler is not None:
            self.profiler.enable()
        start = time.perf_counter()
        try:
            return self.original(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start
            self.calls += 1
            if self.profiler is not None:
                self.profiler.disable()

    def __enter__(self):
        setattr(metrics, self.name, self)
        return self

    def __exit__(self, *exc):
        setattr(metrics, self.name, self.original)


def run_once(agent, caches, settings, profiler) -> tuple[Timed, Timed, float]:
    with Timed("score_pair", profiler) as pairs, Timed("score_findings", profiler) as findings:
        start = time.perf_counter()
        for cache in caches:
            evaluate_scene(agent, cache, settings)
        total = time.perf_counter() - start
    return pairs, findings, total


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", default="navtest-mini")
    parser.add_argument("--agent", default="constant_velocity")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--scenes", type=int, default=None, help="only the first N scenes of the split")
    parser.add_argument("--cache", type=Path, default=Path("cache"), help="scene cache root (as `simdrive eval`)")
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="cProfile the scoring calls of the last repetition and print the top N by cumulative time")
    args = parser.parse_args(argv)

    settings = EvalSettings()
    scenes = split_scenes(args.split)[: args.scenes]
    start = time.perf_counter()
    caches = [get_or_build(cache_dir(args.cache, settings), scene, settings) for scene in scenes]
    print(f"{len(caches)} scenes of {args.split}, caches ready in {time.perf_counter() - start:.1f} s")
    agent = agent_class(args.agent)()
    run_once(agent, caches[:1], settings, None)  # warm-up: imports, lru caches

    per_pair = []
    for rep in range(args.repeat):
        profiler = cProfile.Profile() if args.profile and rep == args.repeat - 1 else None
        pairs, findings, total = run_once(agent, caches, settings, profiler)
        per_pair.append(1e3 * pairs.seconds / max(pairs.calls, 1))
        print(f"rep {rep}: score_pair {pairs.calls} calls {pairs.seconds:.3f} s = {per_pair[-1]:.3f} ms/pair; "
              f"score_findings {findings.calls} calls {findings.seconds:.3f} s; evaluation {total:.2f} s")
    print(f"score_pair ms/pair: best {min(per_pair):.3f}, median {statistics.median(per_pair):.3f}")
    if profiler is not None:
        pstats.Stats(profiler).sort_stats("cumulative").print_stats(args.profile)


if __name__ == "__main__":
    main()
