"""Time EPDMS scoring: one frame (41 ego states, 30 objects) and one two-stage scene.

Run: python benchmarks/bench_metrics.py [--repeat N]. Pins itself to one CPU core where the OS allows.
Prints the median and the best of N timings (milliseconds). No assertions: this is a measurement.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from simdrive.metrics import (  # noqa: E402
    EgoStates,
    FrameInputs,
    MapGeometry,
    Objects,
    Reference,
    epdms_scene,
    report_rows,
    score_frame,
    score_pair,
    stage_two_weights,
)

T, DT, N_OBJECTS = 41, 0.1, 30


def build_world(rng: np.random.Generator):
    """A 4-lane road (one oncoming), a junction area with a signalled connector, 30 vehicles / obstacles."""
    lanes = [[[-200, -2 + 4 * i], [600, -2 + 4 * i], [600, 2 + 4 * i], [-200, 2 + 4 * i]] for i in range(4)]
    centerlines = [[[-200, 4 * i], [600, 4 * i]] if i < 3 else [[600, 4 * i], [-200, 4 * i]] for i in range(4)]
    world = MapGeometry(
        lanes=lanes,
        centerlines=centerlines,
        lane_on_route=[True, True, True, False],
        route_centerline=[[-200, 0], [600, 0]],
        intersections=[[[80, -2], [100, -2], [100, 14], [80, 14]]],
        connectors=[[[82, -2], [98, -2], [98, 2], [82, 2]], [[82, 2], [98, 2], [98, 6], [82, 6]]],
        connector_on_route=[True, False],
    )
    t = np.arange(T) * DT
    lane = rng.integers(0, 4, N_OBJECTS)
    x0 = rng.uniform(-40, 120, N_OBJECTS)
    speed = np.where(lane == 3, -1.0, 1.0) * rng.uniform(0, 14, N_OBJECTS)
    speed[:3] = 0.0
    x = x0[None] + speed[None] * t[:, None]
    objects = Objects(
        x=x,
        y=np.broadcast_to(4.0 * lane, (T, N_OBJECTS)).copy(),
        heading=np.broadcast_to(np.where(speed < 0, np.pi, 0.0), (T, N_OBJECTS)).copy(),
        length=np.full((T, N_OBJECTS), 4.5),
        width=np.full((T, N_OBJECTS), 1.8),
        vx=np.broadcast_to(speed, (T, N_OBJECTS)).copy(),
        vy=np.zeros((T, N_OBJECTS)),
        valid=np.ones((T, N_OBJECTS), bool),
        ids=[f"v{i}" for i in range(N_OBJECTS)],
        types=["static"] * 3 + ["vehicle"] * (N_OBJECTS - 3),
    )
    red = np.zeros((T, 2), bool)
    red[25:] = True
    return world, objects, red


def ego(v0: float, acc: float, y0: float = 0.0, x0: float = 0.0, t0: float = 0.0, n: int = T,
        dt: float = DT) -> EgoStates:
    t = t0 + np.arange(n) * dt
    v = np.maximum(v0 + acc * t, 0.0)
    x = x0 + v0 * t + 0.5 * acc * t**2
    return EgoStates(x=x, y=np.full(n, y0), heading=np.zeros(n), v_lon=v, a_lon=np.full(n, acc))


def timed(fn, repeat: int) -> tuple[float, float]:
    fn()  # warm-up (caches, imports)
    samples = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples) * 1e3, min(samples) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=300)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    rng = np.random.default_rng(0)
    world, objects, red = build_world(rng)
    history = ego(8.0, 0.5, t0=-1.5, n=4, dt=0.5)  # NAVSIM's 2 Hz past, interpolated by history comfort
    agent = FrameInputs(ego=ego(8.0, 0.5), objects=objects, map=world, red=red, history=history)
    human = agent.with_ego(ego(8.0, 0.0, y0=0.3))
    partner = ego(8.0, 0.6, x0=-4.0)
    reference = Reference(36.0, 1.0)
    trajectory = agent.with_ego(ego(9.0, 0.5, y0=0.1))  # a reference scored against the frame's objects

    frame_ms = timed(lambda: score_frame(agent, reference=reference, partner=partner), args.repeat)
    frame_r_ms = timed(lambda: score_frame(agent, reference=trajectory, partner=partner), args.repeat)
    frame_h_ms = timed(lambda: score_frame(agent, reference=trajectory, human=human, partner=partner), args.repeat)

    starts = [(dx, dy) for dx in (-10.0, -5.0, 0.0, 5.0, 10.0) for dy in (-0.5, 0.0, 0.5)][:12]
    stage_two = [
        (FrameInputs(ego=ego(8.0, 0.0, y0=dy, x0=dx), objects=objects, map=world, red=red, history=history),
         FrameInputs(ego=ego(8.0, 0.1, y0=dy, x0=dx - 4.0), objects=objects, map=world, red=red, history=history))
        for dx, dy in starts
    ]

    def scene():  # every frame's reference a trajectory, as `simdrive eval` scores it
        orig, prev = score_pair(agent, agent.with_ego(partner), reference_later=trajectory,
                                reference_earlier=trajectory, human_later=human, human_earlier=human)
        pairs = [score_pair(now, before, reference_later=now.with_ego(trajectory.ego),
                            reference_earlier=before.with_ego(trajectory.ego), human_filter_on=False)
                 for now, before in stage_two]
        w = stage_two_weights([34.0, 0.0], np.array(starts) + [34.0, 0.0])
        result = epdms_scene("bench", orig, prev, [a for a, _ in pairs], [b for _, b in pairs], w, w)
        return report_rows([result])

    scene_ms = timed(scene, max(20, args.repeat // 10))
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}, one core")
    print(f"frame (41 states, {N_OBJECTS} objects), agent only: median {frame_ms[0]:.3f} ms, best {frame_ms[1]:.3f} ms")
    print(f"frame with a reference trajectory (scored against the frame's objects): median {frame_r_ms[0]:.3f} ms, "
          f"best {frame_r_ms[1]:.3f} ms")
    print(f"frame with reference trajectory and human filter (agent, reference, human scored): median "
          f"{frame_h_ms[0]:.3f} ms, best {frame_h_ms[1]:.3f} ms")
    n2 = 2 * len(stage_two)
    print(
        f"scene, both stages (2 stage-one frames with human + {n2} stage-two frames + aggregation): "
        f"median {scene_ms[0]:.2f} ms, best {scene_ms[1]:.2f} ms"
    )


if __name__ == "__main__":
    main()
