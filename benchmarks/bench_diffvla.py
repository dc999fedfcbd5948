"""Time DiffVLA on ground truth (diffvla_gt): features per frame, one plan at batch 1 on one thread (2 DDIM steps,
VLM included; traced, as the agent runs it, and eager) and batched throughput; then the sensor DiffVLA's (diffvla)
whole agent call (its inputs from NAVSIM's AgentInput, perception, VLM, planner) with the rendering timed apart.

Run: python benchmarks/bench_diffvla.py [--repeat N] [--checkpoint PATH] [--sensor-checkpoint PATH]. Prints
milliseconds (median and best) and plans per second. No assertions: this is a measurement.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch
from simdrive.agents.diffvla.agent import DiffVLAAgent, DiffVLASensorAgent, _stack, load_diffvla
from simdrive.agents.diffvla.features import features_from_snapshot
from simdrive.agents.diffvla.sensing import model_inputs
from simdrive.scenarios import split_scenes

from simdrive.sensors import render_sensors, to_agent_input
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
    parser.add_argument("--sensor-checkpoint", default=None)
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
    sensor_agent(frames, args)


def sensor_agent(frames, args) -> None:
    """The sensor DiffVLA: rendering (the harness's, not the agent's), its inputs, and the whole plan call."""
    agent = DiffVLASensorAgent(args.sensor_checkpoint)
    config = agent.sensors
    inputs = [to_agent_input(s, render_sensors(s, config)) for s in frames]
    print(f"\nsensor DiffVLA, {sum(p.numel() for p in agent.model.parameters()) / 1e6:.2f} M parameters\n")
    print("| what | median ms | best ms | per second |\n| --- | ---: | ---: | ---: |")
    torch.set_num_threads(1)
    report("rendering its sensors (3 cameras at 160 x 90, LiDAR now and 0.5 s ago), one frame",
           timed(lambda: [render_sensors(s, config) for s in frames], max(3, args.repeat // 10)), per=len(frames))
    report("its inputs from the AgentInput (LiDAR channels, ego status), one frame",
           timed(lambda: [model_inputs(i) for i in inputs], max(3, args.repeat // 10)), per=len(frames))
    for threads in (1, 2):
        torch.set_num_threads(threads)
        with torch.inference_mode():
            for k in (0, len(inputs) // 2):
                observation = [{"agent_input": inputs[k]}]
                report(f"agent plan (inputs, perception, VLM, planner), batch 1, {threads} thread(s), frame {k}",
                       timed(lambda o=observation: agent.plan_batch(o), args.repeat))
            observations = [{"agent_input": i} for i in inputs]
            report(f"agent plan, batch {len(inputs)}, {threads} thread(s), per plan",
                   timed(lambda o=observations: agent.plan_batch(o), max(5, args.repeat // 5)), per=len(inputs))


if __name__ == "__main__":
    main()
