"""Env steps per second: simdrive's env against stock highway-env on the same road and traffic.

Both envs simulate at 10 Hz and take one action per 0.5 s (5 frames), on a straight highway with the
same lane count and the same number of IDM + MOBIL vehicles; simdrive's step also runs the LQR
tracker and builds its observation, stock highway-env builds its Kinematics observation. Run in one
process so that the ratio is measured under the same load: `python benchmarks/bench_env.py [--json]`.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import warnings

import gymnasium
import numpy as np

import simdrive  # noqa: F401  (registers simdrive/SimDrive-v0)
from simdrive.env import SimDriveEnv
from simdrive.tracker import LQRTracker, interpolate_plan, propagate

STEPS = 24  # env steps (12 s) per episode


def _time(fn, repeats, setup=None):
    """Best of `repeats` wall times of fn(), each after an untimed setup()."""
    best = []
    for _ in range(repeats):
        if setup:
            setup()
        start = time.perf_counter()
        fn()
        best.append(time.perf_counter() - start)
    return min(best)


def simdrive_episode(token):
    env = SimDriveEnv(scene=token)
    obs, info = env.reset(seed=0)
    vehicles = len(env.unwrapped.world.road.vehicles)
    lanes = env.unwrapped.world.family.road_params.lanes

    def run():
        for _ in range(STEPS):
            speed = float(env.unwrapped.world.ego.speed)
            plan = np.c_[speed * 0.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)].astype(np.float32)
            env.step(plan)
    return run, vehicles, lanes, lambda: env.reset(seed=0)


def stock_episode(vehicles, lanes):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gymnasium.make("highway-v0", config={
            "lanes_count": lanes, "vehicles_count": vehicles - 1, "controlled_vehicles": 1,
            "simulation_frequency": 10, "policy_frequency": 2, "duration": 1000,
            "action": {"type": "ContinuousAction"}, "observation": {"type": "Kinematics"},
        })
    def run():
        for _ in range(STEPS):
            env.step(np.zeros(2, np.float32))
    return run, lambda: env.reset(seed=0)


def tracker_step_cost():
    tracker = LQRTracker()
    state = np.array([0.0, 0.0, 0.0, 10.0, 0.0, 0.0])
    plan = np.c_[10.0 * 0.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)]
    reference = interpolate_plan(plan, state[:3])
    tracker.set_reference(reference)
    count = 4000
    start = time.perf_counter()
    for k in range(count):
        accel, rate = tracker.command(state, reference, k % 40)
        propagate(state, accel, rate)
    return (time.perf_counter() - start) / count


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    rows = []
    for token in ("highway_sparse-001000", "highway_dense-001000"):
        ours, vehicles, lanes, our_reset = simdrive_episode(token)
        stock, stock_reset = stock_episode(vehicles, lanes)
        our_time = _time(ours, args.repeats, our_reset)
        stock_time = _time(stock, args.repeats, stock_reset)
        rows.append({
            "scene": token, "lanes": lanes, "vehicles": vehicles,
            "simdrive_steps_per_s": STEPS / our_time, "stock_steps_per_s": STEPS / stock_time,
            "ratio": stock_time / our_time,
            "simdrive_reset_ms": 1e3 * _time(our_reset, 3), "stock_reset_ms": 1e3 * _time(stock_reset, 3),
        })
    result = {"machine": platform.processor() or platform.machine(), "python": platform.python_version(),
              "rows": rows, "tracker_step_us": 1e6 * tracker_step_cost()}
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print("env steps/s (one step = 0.5 s simulated at 10 Hz; resets timed apart), same process:")
    print(f"{'scene':<24}{'lanes':>6}{'veh':>5}{'simdrive':>10}{'stock':>10}{'ratio':>8}{'reset ms':>18}")
    for r in rows:
        print(f"{r['scene']:<24}{r['lanes']:>6}{r['vehicles']:>5}{r['simdrive_steps_per_s']:>10.1f}"
              f"{r['stock_steps_per_s']:>10.1f}{r['ratio']:>8.2f}"
              f"{r['simdrive_reset_ms']:>9.0f} /{r['stock_reset_ms']:>6.0f}")
    print(f"LQR tracker command + bicycle step: {result['tracker_step_us']:.1f} us")


if __name__ == "__main__":
    main()
