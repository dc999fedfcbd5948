"""Differential test: simdrive's EPDMS (``simdrive.metrics``) against NAVSIM's own code on random scenes.

    python tests/metrics/navsim_differential.py --navsim DIR --nuplan DIR --n 500 --seed 0 [--out DIR]
    python tests/metrics/navsim_differential.py --navsim DIR --nuplan DIR --golden tests/metrics/golden
    NAVSIM_ROOT=DIR NUPLAN_DEVKIT_ROOT=DIR pytest tests/metrics/navsim_differential.py   # NAVSIM_PARITY_N=100

:func:`random_scene` draws a scene in the metric-scene format (docs/metric-scene-format.md) from a seeded numpy RNG:
a straight road along +x with 1-3 on-route lanes, an oncoming lane on their left, sometimes a junction (an
intersection polygon laid over the lanes or cutting them, with red/green connectors on and off the route), sometimes
an explicit drivable area with a shoulder; an ego path of random speed, acceleration wave, stop, creep (around the
stopped-speed thresholds), reverse, lane change, lateral offset, wrong-way start and heading wobble, sized to
straddle the comfort, lane-keeping and direction bounds; vehicles and static objects ahead, behind, beside and
oncoming (stopped near 0.05 m/s, cutting in, appearing late, some overlapping the ego at t = 0); sometimes a
reference, a human and a partner plan; a 4-state 0.5 s history.
Both scorers get the same file; NAVSIM's side is navsim_reference.py. Tolerance: exact for the {0, 0.5, 1} metrics,
1e-9 for EP and the scores.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import navsim_reference as ref  # noqa: E402

T, DT = 41, 0.1
TOL = {"ego_progress": 1e-9, "score": 1e-9, "raw_score": 1e-9, "progress_m": 1e-9}


# --------------------------------------------------------------------------- scene generator


def _rect(x0, x1, y0, y1) -> list:
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u)


def _path(rng: np.random.Generator, lane_w: float, n_lanes: int, x0: float, y0: float) -> dict:
    """Parameters of a planned path (see _sample)."""
    kind = rng.choice(["keep", "keep", "change", "offset", "wobble", "stop", "creep", "reverse"])
    p = {
        "x0": x0,
        "y0": y0,
        "v0": 0.0 if kind == "stop" and rng.random() < 0.3 else float(rng.uniform(0.0, 20.0)),
        "a0": float(rng.choice([0.0, rng.uniform(-4.5, 2.7)])),
        "a_amp": float(rng.choice([0.0, rng.uniform(0.0, 3.0)])),
        "a_freq": float(rng.uniform(0.1, 1.5)),
        "a_phase": float(rng.uniform(0, 2 * np.pi)),
        "dy": 0.0,
        "x_change": float(rng.uniform(0.0, 40.0)),
        "l_change": float(rng.uniform(8.0, 60.0)),
        "y_amp": 0.0,
        "y_wave": float(rng.uniform(10.0, 80.0)),
        "h_amp": float(rng.choice([0.0, 0.0, rng.uniform(0.0, 0.12)])),
        "h_freq": float(rng.uniform(0.2, 2.0)),
        "reverse": kind == "reverse",
    }
    if kind == "change":
        p["dy"] = float(lane_w * rng.choice([-1.0, 1.0, 2.0]) * rng.uniform(0.8, 1.1))
    elif kind == "offset":
        p["y0"] += float(rng.uniform(-0.9, 0.9))
    elif kind == "wobble":
        p["y_amp"] = float(rng.uniform(0.0, 1.2))
    elif kind == "stop":
        p["a0"] = float(rng.uniform(-5.0, -1.0))
    elif kind == "creep":  # around the stopped-ego thresholds of NC (0.05 m/s) and TTC (0.005 m/s)
        p.update(v0=float(rng.choice([0.0, 0.004, 0.006, 0.04, 0.06])), a0=0.0, a_amp=0.0)
    return p


def _sample(p: dict, times: np.ndarray, length=5.0, width=2.0, rear=1.5) -> dict:
    """Ego states (rear axle) of path ``p`` at ``times``: speed from an acceleration wave (clipped at a stop), the
    lateral profile a function of the distance travelled, heading along the path plus a wobble."""
    fine = np.arange(-2.5, 5.0 + 1e-9, 0.005)
    accel = p["a0"] + p["a_amp"] * np.sin(2 * np.pi * p["a_freq"] * fine + p["a_phase"])
    i0 = int(round(2.5 / 0.005))
    speed = np.empty_like(fine)
    speed[i0] = p["v0"]
    for i in range(i0 + 1, len(fine)):
        speed[i] = max(0.0, speed[i - 1] + accel[i - 1] * 0.005)
    for i in range(i0 - 1, -1, -1):
        speed[i] = max(0.0, speed[i + 1] - accel[i] * 0.005)
    sign = -1.0 if p["reverse"] else 1.0
    s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * 0.005)])
    s = sign * (s - s[i0])
    x = p["x0"] + s
    y = (
        p["y0"]
        + p["dy"] * _smooth((s - p["x_change"]) / p["l_change"])
        + p["y_amp"] * np.sin(2 * np.pi * s / p["y_wave"])
    )
    dydx = np.gradient(y, x) if np.ptp(x) > 1e-6 else np.zeros_like(x)
    dydx = np.nan_to_num(dydx)
    heading = np.arctan(dydx) + p["h_amp"] * np.sin(2 * np.pi * p["h_freq"] * fine)
    v_lon = sign * speed * np.sqrt(1.0 + dydx**2)
    yaw_rate = np.gradient(heading, fine)
    out = {
        "x": x,
        "y": y,
        "heading": heading,
        "v_lon": v_lon,
        "a_lon": np.gradient(v_lon, fine),
        "a_lat": v_lon * yaw_rate,
        "yaw_rate": yaw_rate,
        "yaw_acc": np.gradient(yaw_rate, fine),
    }
    return {k: [float(v) for v in np.interp(times, fine, a)] for k, a in out.items()} | {
        "length": length,
        "width": width,
        "rear_axle_to_center": rear,
    }


def _object(rng, i: int, ego: dict, lane_w: float, n_lanes: int, times: np.ndarray) -> dict:
    """A vehicle or static object somewhere around the ego."""
    static = rng.random() < 0.2
    where = rng.choice(["ahead", "ahead", "behind", "beside", "oncoming", "overlap"])
    lane = {"beside": int(rng.integers(1, n_lanes)) if n_lanes > 1 else 1, "oncoming": n_lanes}.get(where, 0)
    ex = ego["x"][0] + 1.5
    x0 = (
        ex
        + {
            "ahead": rng.uniform(6.0, 45.0),
            "behind": -rng.uniform(6.0, 25.0),
            "beside": rng.uniform(-8.0, 8.0),
            "oncoming": rng.uniform(10.0, 70.0),
            "overlap": rng.uniform(-3.0, 3.0),
        }[where]
    )
    y0 = lane * lane_w + rng.uniform(-0.4, 0.4)
    speed = 0.0
    if not static:
        speed = float(rng.choice([0.0, 0.04, 0.06, rng.uniform(0.0, 5.0), rng.uniform(3.0, 18.0)]))
    vx = -speed if where == "oncoming" else speed
    dy = float(rng.choice([0.0, 0.0, -lane * lane_w if lane else rng.choice([-1, 1]) * lane_w]))
    t_c, dur = rng.uniform(0.0, 3.0), rng.uniform(1.5, 4.0)
    y = y0 + dy * _smooth((times - t_c) / dur)
    vy = dy * np.pi / (2 * dur) * np.sin(np.pi * np.clip((times - t_c) / dur, 0, 1))
    heading = np.arctan2(vy, vx) if speed > 0 else np.full(T, np.pi if where == "oncoming" else 0.0)
    heading = heading + (rng.uniform(-0.3, 0.3) if static else 0.0)
    obj = {
        "id": f"o{i}" if rng.random() < 0.7 else i,
        "type": "static" if static else "vehicle",
        "length": float(rng.uniform(0.8, 2.0) if static else rng.uniform(3.8, 5.2)),
        "width": float(rng.uniform(0.5, 1.5) if static else rng.uniform(1.7, 2.1)),
        "x": [float(v) for v in x0 + vx * times],
        "y": [float(v) for v in y],
        "heading": [float(v) for v in heading],
        "vx": [float(vx if not static else 0.0)] * T,
        "vy": [float(v) if not static else 0.0 for v in vy],
    }
    if rng.random() < 0.2:
        first, last = sorted(rng.integers(0, T, 2))
        obj["valid"] = [bool(first <= t <= max(last, first + 3)) for t in range(T)]
    return obj


def random_scene(rng: np.random.Generator, name: str = "random") -> dict:
    """One scene dict in the metric-scene format."""
    times = np.arange(T) * DT
    lane_w = float(rng.uniform(3.2, 3.9))
    n_lanes = int(rng.integers(1, 4))
    xa, xb = -60.0, 170.0
    half = lane_w / 2
    junction = rng.random() < 0.35
    jx0, jx1 = (float(rng.uniform(5.0, 45.0)), 0.0) if junction else (0.0, 0.0)
    jx1 = jx0 + float(rng.uniform(12.0, 25.0))
    cut = junction and rng.random() < 0.5  # lanes end at the junction (else the junction lies over them)
    spans = [(xa, jx0), (jx1, xb)] if cut else [(xa, xb)]
    lanes = []
    for k in range(n_lanes + 1):
        yc, oncoming = k * lane_w, k == n_lanes
        on_route = bool(not oncoming and (k == 0 or rng.random() < 0.85))
        for x0, x1 in spans:
            line = [[x0, yc], [x1, yc]] if not oncoming else [[x1, yc], [x0, yc]]
            lanes.append({"polygon": _rect(x0, x1, yc - half, yc + half), "centerline": line, "on_route": on_route})
    top = n_lanes * lane_w + half
    route = [[float(x), 0.0] for x in np.linspace(xa, xb, 24)]
    if rng.random() < 0.2:  # the route moves one lane left
        xs = float(rng.uniform(10.0, 60.0))
        route = [[x, lane_w * float(_smooth((x - xs) / 30.0))] for x, _ in route]
    m = {"lanes": lanes, "route_centerline": route}
    if junction:
        m["intersections"] = [_rect(jx0, jx1, -half - 0.5, top + 0.5)]
        red_from, red_to = sorted(rng.integers(0, T + 10, 2))
        m["connectors"] = [
            {
                "polygon": _rect(jx0, jx1, k * lane_w - half, k * lane_w + half),
                "on_route": bool(k == 0 or rng.random() < 0.6),
                "red": [bool(red_from <= t <= red_to and (k == 0 or rng.random() < 0.5)) for t in range(T)],
            }
            for k in range(n_lanes)
        ]
    if rng.random() < 0.25:
        shoulder = float(rng.uniform(0.5, 3.0))
        m["drivable_area"] = [_rect(xa, xb, -half - shoulder, top)]

    start_lane = n_lanes if rng.random() < 0.08 else 0  # wrong way: starting in the oncoming lane
    params = _path(rng, lane_w, n_lanes, float(rng.uniform(-5.0, 5.0)), start_lane * lane_w)
    dims = {"length": float(rng.choice([5.0, rng.uniform(4.2, 5.5)])), "width": float(rng.choice([2.0, 1.9]))}
    dims["rear"] = float(rng.choice([1.5, rng.uniform(1.0, 1.8)]))
    ego = _sample(params, times, **dims)
    history = _sample(params, np.array([-1.5, -1.0, -0.5, 0.0]), **dims)
    scene = {
        "format": "simdrive-metric-scene/1",
        "name": name,
        "dt": DT,
        "history_dt": 0.5,
        "ego": ego,
        "history": {k: history[k] for k in ("x", "y", "heading", "v_lon", "a_lon", "a_lat", "yaw_rate", "yaw_acc")},
        "objects": [_object(rng, i, ego, lane_w, n_lanes, times) for i in range(int(rng.integers(0, 6)))],
        "map": m,
    }

    def variant(strength: float) -> dict:
        q = dict(params)
        q["v0"] = max(0.0, q["v0"] + rng.normal(0.0, 4.0 * strength))
        q["a0"] += rng.normal(0.0, 1.0 * strength)
        q["a_amp"] *= rng.uniform(0.0, 1.0 + strength)
        q["dy"] = q["dy"] if rng.random() < 0.7 else 0.0
        q["h_amp"] *= rng.uniform(0.0, 1.0)
        q["reverse"] = False if rng.random() < 0.8 else q["reverse"]
        return q

    if rng.random() < 0.3:
        scene["reference"] = {"ego": _sample(variant(1.0), times, **dims)}
    if rng.random() < 0.4:
        scene["human"] = {"ego": _sample(variant(1.0), times, **dims)}
    if rng.random() < 0.4:
        earlier = bool(rng.random() < 0.7)
        q = variant(float(rng.choice([0.05, 0.3, 1.0])))
        scene["partner"] = {"ego": _sample(q, times + (-0.5 if earlier else 0.5), **dims), "earlier": earlier}
    return scene


# --------------------------------------------------------------------------- comparison


def simdrive_scores(scene: dict) -> dict:
    """simdrive's values through the scene-file loader (a temporary file)."""
    from simdrive.metrics.scene_file import load_scene

    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as handle:
        json.dump(scene, handle)
    try:
        s = load_scene(handle.name).score()
    finally:
        os.unlink(handle.name)

    def clean(d):
        return {k: None if math.isnan(v) else float(v) for k, v in d.items()}

    return {
        "raw": clean(s.raw.as_dict()),
        "filtered": clean(s.filtered.as_dict()),
        "score": s.score,
        "raw_score": s.raw_score,
        "progress_m": s.progress_m,
    }


def differences(scene: dict) -> dict[str, tuple]:
    """{'raw.<metric>' | 'filtered.<metric>' | 'score' | ...: (simdrive, navsim)} where they differ."""
    nav, sim = ref.navsim_scores(json.loads(json.dumps(scene))), simdrive_scores(scene)
    pairs = {f"{part}.{m}": (sim[part][m], nav[part][m]) for part in ("raw", "filtered") for m in ref.METRICS}
    pairs.update({k: (sim[k], nav[k]) for k in ("score", "raw_score", "progress_m")})
    out = {}
    for key, (a, b) in pairs.items():
        if a is None or b is None:
            same = a is None and b is None
        else:
            same = abs(a - b) <= TOL.get(key.split(".")[-1], 0.0)
        if not same:
            out[key] = (a, b)
    return out


def run(n: int, seed: int, out_dir: str | None = None, show: int = 5) -> Counter:
    rng = np.random.default_rng(seed)
    counts: Counter = Counter()
    shown = 0
    for i in range(n):
        scene = random_scene(rng, name=f"diff_{seed}_{i}")
        try:
            diff = differences(scene)
        except Exception as exc:  # a crash on either side is a difference too
            diff = {"error": (type(exc).__name__, str(exc)[:200])}
        counts.update(diff.keys())
        counts["scenes"] += 1
        counts["scenes_differing"] += bool(diff)
        if diff and shown < show:
            shown += 1
            print(f"{scene['name']}: " + "; ".join(f"{k} simdrive={a} navsim={b}" for k, (a, b) in diff.items()))
        if diff and out_dir:
            Path(out_dir).mkdir(parents=True, exist_ok=True)
            (Path(out_dir) / f"{scene['name']}.json").write_text(json.dumps(scene, indent=1) + "\n")
    return counts


def golden(directory: str) -> int:
    """NAVSIM vs each golden file's ``expected`` and vs simdrive; prints one line per differing file."""
    from simdrive.metrics.scene_file import load_scene  # noqa: F401  (fail early without simdrive)

    bad = 0
    for path in sorted(Path(directory).glob("*.json")):
        scene = json.loads(path.read_text())
        nav = ref.navsim_scores(json.loads(json.dumps(scene)))
        notes = []
        if scene.get("kind") == "aggregation":
            expected = scene.get("expected_weights", scene.get("expected_score"))
            got = nav.get("weights", nav.get("score"))
            if not np.allclose(expected, got, atol=1e-9, rtol=0):
                notes.append(f"expected={expected} navsim={got}")
        else:
            notes += [f"vs simdrive {k}: simdrive={a} navsim={b}" for k, (a, b) in differences(scene).items()]
            expected = dict(scene.get("expected") or {})
            flat = {f"filtered.{k}": v for k, v in expected.items() if not isinstance(v, dict)}
            for part in ("raw", "filtered"):
                flat.update({f"{part}.{k}": v for k, v in (expected.get(part) or {}).items()})
            for key, value in flat.items():
                part, name = key.split(".")
                got = nav["score"] if name == "score" else nav[part].get(name)
                if (got is None) != (value is None) or (got is not None and abs(got - value) > 1e-9):
                    notes.append(f"vs expected {key.removeprefix('filtered.')}: expected={value} navsim={got}")
        if notes:
            bad += 1
            print(f"{path.name}: " + "; ".join(notes))
    return bad


def test_navsim_parity():
    if not (os.environ.get("NAVSIM_ROOT") and os.environ.get("NUPLAN_DEVKIT_ROOT")):
        pytest.skip("set NAVSIM_ROOT and NUPLAN_DEVKIT_ROOT to NAVSIM / nuplan-devkit source trees to run")
    counts = run(int(os.environ.get("NAVSIM_PARITY_N", "100")), seed=0, show=3)
    assert counts["scenes_differing"] == 0, dict(counts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="simdrive vs NAVSIM on random metric scenes.")
    parser.add_argument("--navsim", default=os.environ.get("NAVSIM_ROOT"))
    parser.add_argument("--nuplan", default=os.environ.get("NUPLAN_DEVKIT_ROOT"))
    parser.add_argument("--n", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="save differing scenes here")
    parser.add_argument("--show", type=int, default=5, help="print this many differing scenes")
    parser.add_argument("--golden", metavar="DIR", help="instead: compare the golden files of DIR")
    args = parser.parse_args(argv)
    ref.setup(args.navsim, args.nuplan)
    if args.golden:
        return 1 if golden(args.golden) else 0
    counts = run(args.n, args.seed, args.out, args.show)
    print(f"\n{counts.pop('scenes')} scenes, {counts.pop('scenes_differing')} differing")
    for key, count in sorted(counts.items()):
        print(f"  {key:45s} {count}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
