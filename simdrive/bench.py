"""`simdrive bench traffic`: frames per second of the stock and the fast traffic engines on the same scenes.

    simdrive bench traffic --vehicles 10 25 50 100 200 [--seconds 10] [--seeds 2] [--repeat 1] [--json]

Each vehicle count gets a straight four-lane highway scene family (highway_dense's drivers and density)
whose spawn window is sized for about N vehicles; both engines build the same scenes (same seeds) in this
process and step them for `--seconds` of simulated time at 10 Hz. Only `World.step` is timed (decisions,
motion, collisions, departures), not the scene build or warm-up. Reported per count: the actual number of
vehicles (mean over the seeds at the start of timing), frames/s of each engine, the speedup and the wall
time per frame. `--json` prints one JSON object: {"results": [{"vehicles_requested": N, "vehicles": ...,
"stock_fps": ..., "fast_fps": ..., "speedup": ..., ...}, ...]} with one entry per requested count, in the
order given; with a single count the entry's fields are also repeated at the top level (so `speedup` is
always a top-level field when one count is asked for).
"""

from __future__ import annotations

import argparse
import json
import time

from simdrive.scenarios import load_family
from simdrive.scenarios.schema import FamilySpec

LANES = 4
VEHICLES_PER_METRE = 0.065  # highway_dense's gap process on four lanes: about 26 vehicles per 400 m of window
# (the ego clearance makes small windows hold fewer: ask for 13 to get about 10; counts are reported)
SPAWN_BEHIND = 100.0


def traffic_family(vehicles: int, seconds: float = 10.0) -> FamilySpec:
    """A highway_dense-like family whose scenes hold about `vehicles` vehicles (the ego included)."""
    base = load_family("highway_dense")
    window = max(vehicles / VEHICLES_PER_METRE, 60.0)
    ahead = max(window - SPAWN_BEHIND, 10.0)
    length = 300.0 + ahead + 40.0 * (seconds + base.warmup) + 200.0
    road_params = base.road_params.model_copy(update={"lanes": LANES, "length": length})
    traffic = base.traffic.model_copy(update={"spawn_behind": SPAWN_BEHIND, "spawn_ahead": ahead})
    return base.model_copy(update={"name": f"bench_traffic_{vehicles}", "road_params": road_params,
                                   "traffic": traffic})


def time_engine(family: FamilySpec, seeds: list[int], engine: str, frames: int, repeat: int = 1
                ) -> tuple[float, float]:
    """(frames per second, mean vehicle count) of `engine` over the seeds' scenes; per scene the best of
    `repeat` runs (shared machines are noisy)."""
    from simdrive.world.world import World

    wall, counts = 0.0, []
    for seed in seeds:
        best = float("inf")
        for _ in range(repeat):
            world = World.build(family, seed, traffic=engine)
            start = time.perf_counter()
            for _ in range(frames):
                world.step()
            best = min(best, time.perf_counter() - start)
        counts.append(len(World.build(family, seed, traffic=engine).road.vehicles))
        wall += best
    return frames * len(seeds) / wall, sum(counts) / len(counts)


def bench_traffic(vehicles: list[int], seconds: float = 10.0, seeds: int = 2, repeat: int = 1) -> list[dict]:
    frames = int(round(seconds * 10))
    results = []
    for n in vehicles:
        family = traffic_family(n, seconds)
        seed_list = list(range(seeds))
        stock_fps, count = time_engine(family, seed_list, "stock", frames, repeat)
        fast_fps, fast_count = time_engine(family, seed_list, "fast", frames, repeat)
        assert fast_count == count
        results.append({"vehicles_requested": n, "vehicles": count, "frames": frames, "seeds": seeds, "repeat": repeat,
                        "stock_fps": stock_fps, "fast_fps": fast_fps, "speedup": fast_fps / stock_fps,
                        "stock_ms_per_frame": 1000.0 / stock_fps, "fast_ms_per_frame": 1000.0 / fast_fps})
    return results


def traffic_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="simdrive bench traffic",
                                     description="frames/s of the stock and fast traffic engines, same scenes")
    parser.add_argument("--vehicles", type=int, nargs="+", default=[50], help="vehicle counts (about)")
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per scene (10 Hz)")
    parser.add_argument("--seeds", type=int, default=2, help="scenes (seeds) per vehicle count")
    parser.add_argument("--repeat", type=int, default=1, help="best of this many runs per scene and engine")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if any(n < 1 for n in args.vehicles) or args.seconds <= 0 or args.seeds < 1 or args.repeat < 1:
        parser.error("--vehicles, --seconds, --seeds and --repeat must be positive")
    results = bench_traffic(args.vehicles, args.seconds, args.seeds, args.repeat)
    if args.json:
        payload: dict = {"results": results}
        if len(results) == 1:
            payload.update(results[0])
        print(json.dumps(payload, indent=2))
        return 0
    print(f"{'vehicles':>8} {'stock fps':>10} {'fast fps':>10} {'speedup':>8} {'stock ms':>9} {'fast ms':>8}")
    for r in results:
        print(f"{r['vehicles']:>8.1f} {r['stock_fps']:>10.1f} {r['fast_fps']:>10.1f} {r['speedup']:>7.1f}x "
              f"{r['stock_ms_per_frame']:>9.2f} {r['fast_ms_per_frame']:>8.2f}")
    return 0


def bench_closed_loop(split: str = "navtest-mini", agent_name: str = "constant_velocity",
                      engines: tuple[str, ...] = ("stock", "fast")) -> dict[str, dict]:
    """Scenes/s of `simdrive sim --split SPLIT --agent AGENT` (its `run_closed_loop` per scene) per engine.

    Both engines in this process, over the same scenes; `World.from_scene` is pointed at each engine in
    turn (only here: the command itself uses the default engine). Returns {engine: {"scenes", "seconds",
    "scenes_per_s", "collisions"}}; equal engines give equal outcomes, so the collision counts agree.
    """
    from unittest import mock

    from simdrive.agents import load_agent
    from simdrive.rollout import run_closed_loop
    from simdrive.scenarios import split_scenes
    from simdrive.world.world import World

    scenes = split_scenes(split)
    original = World.from_scene.__func__
    results = {}
    for engine in engines:
        def from_scene(cls, scene, traffic=engine):
            return original(cls, scene, traffic)

        agent = load_agent(agent_name)
        with mock.patch.object(World, "from_scene", classmethod(from_scene)):
            start = time.perf_counter()
            outcomes = [run_closed_loop(ref, agent) for ref in scenes]
            seconds = time.perf_counter() - start
        results[engine] = {"scenes": len(scenes), "seconds": seconds, "scenes_per_s": len(scenes) / seconds,
                           "collisions": sum(r.collision_step is not None for r in outcomes),
                           "progress": [round(r.progress, 9) for r in outcomes]}
    return results
