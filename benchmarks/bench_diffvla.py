"""Time DiffVLA's inference: features per frame, one plan at batch 1 on one thread (2 DDIM steps, VLM
included; traced, as the agent runs it, and eager) and batched throughput.

Run: python benchmarks/bench_diffvla.py [--repeat N] [--checkpoint PATH]. Prints milliseconds (median and
best) and plans per second. No assertions: this is a measurement.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch
from simdrive.agents.diffvla.agent import DiffVLAAgent, _stack, load_diffvla
from simdrive.agents.diffvla.features import features_from_snapshot
from simdrive.scenarios import split_scenes

from simdrive.world import World


def snapshots(count: int = 24) -> list:
    """Snapshots every 0.5 s of the first navtest-mini scenes (a mix of families)."""
    found = []
    for scene in split_scenes("navtest-mini"):
        world = World.from_scene(scene)
        while not world.done and len(found) < count:
            found.append(world.snapshot())
            for _ in range(5):
                world.step()
        if len(found) >= count:
            return found
    return found


def timed(function, repeat: int) -> list[float]:
    function()  # warm-up
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return times


def report(label: str, times: list[float], per: int = 1) -> None:
    median, best = statistics.median(times) / per, min(times) / per
    print(f"| {label} | {median * 1e3:.2f} | {best * 1e3:.2f} | {1 / median:.0f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=50)
    parser.add_argument("--checkpoint", default=None)
    args = parser.parse_args()
    eager, _ = load_diffvla(args.checkpoint)
    model = load_diffvla(args.checkpoint)[0].trace_inference()  # as the agent runs it
    frames = snapshots()
    features = [features_from_snapshot(s) for s in frames]
    print(f"DiffVLA inference, {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"{sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters\n")
    print("| what | median ms | best ms | per second |\n| --- | ---: | ---: | ---: |")
    report("features_from_snapshot, one frame", timed(lambda: [features_from_snapshot(s) for s in frames],
                                                      max(3, args.repeat // 10)), per=len(frames))
    one = _stack(features[:1])
    agent = DiffVLAAgent(args.checkpoint)  # the whole plan call: features, VLM, guidance, re-distribution
    observation = [{"snapshot": frames[0]}]
    for threads in (1, 2):
        torch.set_num_threads(threads)
        with torch.inference_mode():
            report(f"agent plan (features, guidance), batch 1, {threads} thread(s)",
                   timed(lambda: agent.plan_batch(observation), args.repeat))
            report(f"plan, batch 1, {threads} thread(s)", timed(lambda: model.plan(one), args.repeat))
            report(f"plan, batch 1, {threads} thread(s), eager (not traced)", timed(lambda: eager.plan(one),
                                                                                    args.repeat))
            for size in (24, 64):
                batch = _stack([features[i % len(features)] for i in range(size)])
                report(f"plan, batch {size}, {threads} thread(s), per plan",
                       timed(lambda b=batch: model.plan(b), max(5, args.repeat // 5)), per=size)


if __name__ == "__main__":
    main()
