"""Score simdrive metric scene files with NAVSIM's own EPDMS code (a development-time reference).

    python tests/metrics/navsim_reference.py --navsim DIR --nuplan DIR FILE.json ... [--json] [--write-labels]

DIR are source trees (only their .py files are needed), also taken from NAVSIM_ROOT / NUPLAN_DEVKIT_ROOT:

- NAVSIM at 0a380a9063d7162ec93d0f51e9990ebac585f720: ``fetch github:autonomousvision/navsim`` (or git clone and
  check out that commit); DIR is the folder that holds the ``navsim`` package.
- nuplan-devkit at e9241677997dd86bfc0bcd44817ab04fe631405b: ``fetch github:motional/nuplan-devkit``; DIR holds
  the ``nuplan`` package.

Nothing of NAVSIM or nuPlan is copied here: their modules are imported at run time and the scene is fed through
NAVSIM's own scoring path, ``navsim.evaluate.pdm_score.pdm_score_from_interpolated_trajectory`` (agent scoring with
the PDM-Closed proposal as proposal 0, the human filter of stage one), the metric-cache observation builder
(``MetricCacheProcessor._build_pdm_observation``: red on-route connectors as traffic-light polygons),
``SceneAggregator._compute_two_frame_comfort`` (EC) and the two ``compute_final_scores`` of
``run_pdm_score.py`` (EC in the weights, /16) and ``run_pdm_score_one_stage.py`` (no partner: EC dropped, /14).
Aggregation files use ``SceneAggregator.calculate_pseudo_closed_loop_weights`` and
``run_pdm_score.calculate_individual_mapping_scores``.

Mapping (NAVSIM input <- scene): ego states at the rear axle (x, y, heading, v_lon/v_lat as VELOCITY_X/Y, a_lon/a_lat
as ACCELERATION_X/Y, yaw_rate, yaw_acc; steering 0) at TimePoints T0 + i dt; VehicleParameters with the scene's
length/width and ``rear_length = length/2 - rear_axle_to_center``; objects as nuPlan Agents (VEHICLE, world velocity)
or StaticObjects (BARRIER) per step where ``valid``; lanes as LANE polygons ("lane_i") plus a ROADBLOCK copy when
``drivable_area`` is absent, intersections as INTERSECTION, drivable_area parts as DRIVABLE_AREA; route_lane_ids =
on-route lanes; centerline = PDMPath(route_centerline) with nuPlan's discrete-polyline headings (see
``_centerline``); connectors only feed traffic lights (TrafficLightStatusData per step; only on-route connectors are
in the route lane dict, so off-route reds are dropped by PDMObservation._get_traffic_light_geometries, as in NAVSIM);
history = ``human_past_trajectory`` (InterpolatedTrajectory of the past states spaced ``history_dt``, last at t = 0).

Stand-ins (the scene holds post-simulation states and replayed objects, so these change no scored value):

- the PDM simulator (LQR + bicycle model) is ``_Replay.simulate_proposals``: it returns the scene's states
  (reference or, without one, a copy of the agent as proposal 0; the agent as 1; the human alone);
- the traffic-agents policy is ``_Replay.simulate_environment``: it replays the scene's (or human's) objects;
- ``reference: {progress, multiplicative}``: NAVSIM cannot take a reference as numbers, so ``_Scorer`` writes them
  into proposal 0's raw progress and multiplicative metrics just before NAVSIM's own ``_aggregate_pdm_scores`` runs
  (result flagged ``ep_derived``); with ``reference.ego`` the reference is really scored as proposal 0;
- ``sys.modules`` stubs (permissive empty modules, see ``STUBBED``) for imports that scoring never calls: geopandas
  (map-layer type hints), pyquaternion (sensor poses), nuplan.database (log/map DB, lidar loaders),
  nuplan.common.maps.nuplan_map (GPKG map loading), nuplan.common.utils.io_utils (S3/file IO for cache dumps),
  hydra/omegaconf (config), navsim.agents (agent models), navsim.common.dataloader (scene loaders), navsim and nuplan
  script builders and nuplan multithreading (ray worker pools).

The few lines re-stated here (not callable as functions) cite their source file and line.
"""

from __future__ import annotations

import argparse
import copy
import importlib
import importlib.abc
import importlib.machinery
import json
import math
import os
import sys
import types
from pathlib import Path

import numpy as np
import pandas as pd
import shapely
from simdrive.metrics import METRIC_NAMES

NAVSIM_COMMIT = "0a380a9063d7162ec93d0f51e9990ebac585f720"
NUPLAN_COMMIT = "e9241677997dd86bfc0bcd44817ab04fe631405b"
METRICS = METRIC_NAMES  # NAVSIM's PDMResults names, EC last
STUBBED = (
    "geopandas",
    "pyquaternion",
    "hydra",
    "omegaconf",
    "nuplan.database",
    "nuplan.common.maps.nuplan_map",
    "nuplan.common.utils.io_utils",
    "nuplan.planning.script.builders",
    "nuplan.planning.utils.multithreading",
    "navsim.agents",
    "navsim.common.dataloader",
    "navsim.planning.script.builders",
)
T0_US = 1_000_000_000  # t = 0 of a scene (TimePoints must be >= 0, the history lies before it)
MODULES = {
    "nav": "navsim.evaluate.pdm_score",
    "scorer": "navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer",
    "agg": "navsim.planning.simulation.planner.pdm_planner.scoring.scene_aggregator",
    "occ": "navsim.planning.simulation.planner.pdm_planner.observation.pdm_occupancy_map",
    "path": "navsim.planning.simulation.planner.pdm_planner.utils.pdm_path",
    "arr": "navsim.planning.simulation.planner.pdm_planner.utils.pdm_array_representation",
    "enums": "navsim.planning.simulation.planner.pdm_planner.utils.pdm_enums",
    "cache": "navsim.planning.metric_caching.metric_cache_processor",
    "dc": "navsim.common.dataclasses",
    "enum": "navsim.common.enums",
    "run2": "navsim.planning.script.run_pdm_score",
    "run1": "navsim.planning.script.run_pdm_score_one_stage",
    "sr": "nuplan.common.actor_state.state_representation",
    "vp": "nuplan.common.actor_state.vehicle_parameters",
    "box": "nuplan.common.actor_state.oriented_box",
    "agent": "nuplan.common.actor_state.agent",
    "static": "nuplan.common.actor_state.static_object",
    "so": "nuplan.common.actor_state.scene_object",
    "to": "nuplan.common.actor_state.tracked_objects",
    "tot": "nuplan.common.actor_state.tracked_objects_types",
    "md": "nuplan.common.maps.maps_datatypes",
    "obs": "nuplan.planning.simulation.observation.observation_type",
    "traj": "nuplan.planning.simulation.trajectory.interpolated_trajectory",
    "ts": "nuplan.planning.simulation.trajectory.trajectory_sampling",
    "conv": "nuplan.common.geometry.convert",
}


# --------------------------------------------------------------------------- imports


class _StubMeta(type):
    def __getattr__(cls, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return _stub_class(name)


def _stub_class(name: str) -> type:
    """A class that accepts any construction, call and attribute (enough for imports, annotations, decorators)."""
    return _StubMeta(
        name,
        (),
        {"__init__": lambda self, *a, **k: None, "__call__": lambda self, *a, **k: self, "__getattr__": _stub_attr},
    )


def _stub_attr(self, name):
    if name.startswith("__"):
        raise AttributeError(name)
    return _stub_class(name)


class _StubModule(types.ModuleType):
    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return _stub_class(name)


class _StubFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, name, path, target=None):
        if any(name == s or name.startswith(s + ".") for s in STUBBED):
            return importlib.machinery.ModuleSpec(name, self, is_package=True)
        return None

    def create_module(self, spec):
        module = _StubModule(spec.name)
        module.__path__ = []
        return module

    def exec_module(self, module):
        pass


_NS: types.SimpleNamespace | None = None


def setup(navsim_root: str | None = None, nuplan_root: str | None = None) -> types.SimpleNamespace:
    """Put the two source trees on sys.path, install the stubs and import NAVSIM's modules (once per process)."""
    global _NS
    if _NS is not None:
        return _NS
    navsim_root = navsim_root or os.environ.get("NAVSIM_ROOT")
    nuplan_root = nuplan_root or os.environ.get("NUPLAN_DEVKIT_ROOT")
    for root, package in ((navsim_root, "navsim"), (nuplan_root, "nuplan")):
        if not root or not (Path(root) / package / "__init__.py").is_file():
            raise RuntimeError(f"no {package} source tree at {root!r} (pass --{package} or set the env var)")
        if str(Path(root).resolve()) not in sys.path:
            sys.path.insert(0, str(Path(root).resolve()))
    finder = _StubFinder()
    sys.meta_path.insert(0, finder)
    try:
        _NS = types.SimpleNamespace(**{key: importlib.import_module(name) for key, name in MODULES.items()})
    finally:
        sys.meta_path.remove(finder)
    return _NS


# --------------------------------------------------------------------------- scene -> NAVSIM inputs


def _ego_array(ns, ego: dict) -> np.ndarray:
    """(T, StateIndex.size()) rear-axle state array."""
    si = ns.enums.StateIndex
    n = len(ego["x"])
    states = np.zeros((n, si.size()), dtype=np.float64)
    columns = {
        si.X: "x",
        si.Y: "y",
        si.HEADING: "heading",
        si.VELOCITY_X: "v_lon",
        si.VELOCITY_Y: "v_lat",
        si.ACCELERATION_X: "a_lon",
        si.ACCELERATION_Y: "a_lat",
        si.ANGULAR_VELOCITY: "yaw_rate",
        si.ANGULAR_ACCELERATION: "yaw_acc",
    }
    for index, key in columns.items():
        if ego.get(key) is not None:
            states[:, index] = np.asarray(ego[key], dtype=np.float64)
    return states


def _vehicle(ns, ego: dict):
    length, width = float(ego.get("length", 5.0)), float(ego.get("width", 2.0))
    offset = float(ego.get("rear_axle_to_center", 1.5))
    return ns.vp.VehicleParameters(
        width=width,
        front_length=length / 2 + offset,
        rear_length=length / 2 - offset,
        cog_position_from_rear_axle=offset,  # box centre; only the kinematic simulator (not run) reads it
        wheel_base=3.0,
        vehicle_name="simdrive_ego",
        vehicle_type="scene",
    )


def _time_points(ns, n: int, dt: float, last_at_zero: bool = False) -> list:
    start = -(n - 1) if last_at_zero else 0
    return [ns.sr.TimePoint(T0_US + int(round((start + i) * dt * 1e6))) for i in range(n)]


def _ego_states(ns, states: np.ndarray, time_points: list, vehicle) -> list:
    return ns.arr.state_array_to_ego_states(states, time_points, vehicle)


def _tracks(ns, objects: list, n: int, dt: float) -> list:
    """One DetectionsTracks per step: the objects valid at that step."""
    vehicle_type, static_type = ns.tot.TrackedObjectType.VEHICLE, ns.tot.TrackedObjectType.BARRIER
    out = []
    for t in range(n):
        tracked = []
        for obj in objects:
            if "valid" in obj and obj["valid"] is not None and not obj["valid"][t]:
                continue
            token = str(obj["id"])
            pose = ns.sr.StateSE2(float(obj["x"][t]), float(obj["y"][t]), float(obj["heading"][t]))
            box = ns.box.OrientedBox(pose, float(obj["length"]), float(obj["width"]), 1.5)
            meta = ns.so.SceneObjectMetadata(T0_US + int(round(t * dt * 1e6)), f"{token}_{t}", None, token)
            if obj["type"] == "vehicle":
                velocity = ns.sr.StateVector2D(float(obj["vx"][t]), float(obj["vy"][t]))
                tracked.append(ns.agent.Agent(vehicle_type, box, velocity, meta))
            else:
                tracked.append(ns.static.StaticObject(static_type, box, meta))
        out.append(ns.obs.DetectionsTracks(ns.to.TrackedObjects(tracked)))
    return out


def _polygon(points) -> shapely.Polygon:
    return shapely.Polygon(np.asarray(points, dtype=np.float64))


def _centerline(ns, points):
    """PDMPath of the route centerline. Headings as nuPlan's extract_discrete_polyline gives a map polyline
    (nuplan/common/maps/nuplan_map/utils.py:436-450: atan2 to the next point, the last repeats the one before);
    they feed only PDMPath's interpolator, never the scored projections (PDMPath.project uses the linestring)."""
    xy = np.asarray(points, dtype=np.float64)
    d = np.diff(xy, axis=0)
    headings = np.append(np.arctan2(d[:, 1], d[:, 0]), np.arctan2(d[-1, 1], d[-1, 0]))
    return ns.path.PDMPath([ns.sr.StateSE2(x, y, h) for (x, y), h in zip(xy, headings, strict=True)])


def _map(ns, scene: dict, n: int, dt: float):
    """(PDMDrivableMap, centerline, route_lane_ids, route_lane_dict, traffic-light data per step)."""
    layer = ns.md.SemanticMapLayer
    m = scene["map"]
    tokens, types_, polygons = [], [], []

    def add(token, kind, polygon):
        tokens.append(token)
        types_.append(kind)
        polygons.append(polygon)

    route_lane_ids, route_lane_dict = [], {}
    drivable = m.get("drivable_area")
    for i, lane in enumerate(m["lanes"]):
        polygon = _polygon(lane["polygon"])
        if drivable is None:
            add(f"roadblock_{i}", layer.ROADBLOCK, polygon)
        add(f"lane_{i}", layer.LANE, polygon)
        if lane["on_route"]:
            route_lane_ids.append(f"lane_{i}")
            route_lane_dict[f"lane_{i}"] = types.SimpleNamespace(id=f"lane_{i}", polygon=polygon)
    for i, points in enumerate(m.get("intersections") or []):
        add(f"intersection_{i}", layer.INTERSECTION, _polygon(points))
    for i, points in enumerate(drivable or []):
        add(f"drivable_area_{i}", layer.DRIVABLE_AREA, _polygon(points))
    drivable_map = ns.occ.PDMDrivableMap(tokens, types_, np.array(polygons, dtype=np.object_))

    connectors = m.get("connectors") or []
    for k, conn in enumerate(connectors):
        if conn["on_route"]:  # NAVSIM's route lane dict holds the route roadblocks' lanes and connectors only
            route_lane_dict[str(k)] = types.SimpleNamespace(id=str(k), polygon=_polygon(conn["polygon"]))
    status = ns.md.TrafficLightStatusType
    lights = [
        [
            ns.md.TrafficLightStatusData(status.RED if conn["red"][t] else status.GREEN, k, T0_US + int(t * dt * 1e6))
            for k, conn in enumerate(connectors)
        ]
        for t in range(n)
    ]
    return drivable_map, _centerline(ns, m["route_centerline"]), route_lane_ids, route_lane_dict, lights


class _Replay:
    """Stands in for NAVSIM's PDMSimulator and traffic-agents policy: returns the scene's (post-simulation) ego
    states and replays its objects. pdm_score_from_interpolated_trajectory calls simulator then policy, first for
    [PDM, agent] and then (human filter) for [human]."""

    def __init__(self, proposals, proposal_tracks, human, human_tracks):
        self._states = {2: proposals, 1: human}
        self._tracks = [proposal_tracks, human_tracks]

    def simulate_proposals(self, states, initial_ego_state):
        out = self._states[states.shape[0]]
        assert out is not None and out.shape[:2] == states.shape[:2], "replay: unexpected proposals"
        return out

    def simulate_environment(self, ego_states, metric_cache):
        return self._tracks.pop(0)


def _scorer_class(ns):
    class _Scorer(ns.scorer.PDMScorer):
        """NAVSIM's PDMScorer, recording each score_proposals result before pdm_score's human filter edits it,
        and optionally taking the reference (proposal 0 of two) as given numbers (see module docstring)."""

        reference_override: tuple[float, float] | None = None

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.calls = []

        def _aggregate_pdm_scores(self):
            if self.reference_override is not None and self._num_proposals == 2:
                progress, multiplicative = self.reference_override
                self._progress_raw[0] = max(progress, 0.0)  # _calculate_progress clips at 0 (pdm_scorer.py:490)
                self._multi_metrics[:, 0] = 1.0
                self._multi_metrics[0, 0] = multiplicative
            return super()._aggregate_pdm_scores()

        def score_proposals(self, *args, **kwargs):
            results = super().score_proposals(*args, **kwargs)
            self.calls.append(([r.copy(deep=True) for r in results], self._progress_raw.copy()))
            return results

    return _Scorer


def _metric_row(df: pd.DataFrame, ec: float) -> dict:
    row = {name: float(df[name].iloc[0]) for name in METRICS[:-1]}
    row["two_frame_extended_comfort"] = None if math.isnan(ec) else float(ec)
    return row


def _final_score(ns, df: pd.DataFrame, ec: float) -> float:
    df = df.copy()
    df["two_frame_extended_comfort"] = ec
    final = (ns.run1 if math.isnan(ec) else ns.run2).compute_final_scores(df)
    return float(final["score"].iloc[0])


def _two_frame_comfort(ns, sampling, this_states, partner_states, partner_earlier: bool, dt: float) -> float:
    """EC of the pair through SceneAggregator._compute_two_frame_comfort (later frame states[:-5] vs the earlier
    frame's states[5:]), the two frames' start times 0.5 s apart."""
    later, earlier = ("this", "partner") if partner_earlier else ("partner", "this")
    t0 = T0_US * 1e-6
    score_df = pd.DataFrame(
        {
            "ego_simulated_states": [this_states, partner_states],
            "start_time": [t0 if later == "this" else t0 - 0.5, t0 - 0.5 if later == "this" else t0],
        },
        index=["this", "partner"],
    )
    aggregator = ns.agg.SceneAggregator(later, earlier, score_df, sampling)
    return float(aggregator._compute_two_frame_comfort(later, earlier))


def navsim_scores(scene: dict | str | Path, navsim_root: str | None = None, nuplan_root: str | None = None) -> dict:
    """NAVSIM's values for a frame scene (a dict in the scene-file format or a path): ``raw`` (agent before the
    human filter), ``filtered``, ``human`` (or None), ``score``, ``raw_score``, ``progress_m``, ``ep_derived``."""
    ns = setup(navsim_root, nuplan_root)
    if not isinstance(scene, dict):
        scene = json.loads(Path(scene).read_text(encoding="utf-8"))
    if scene.get("kind") == "aggregation":
        return navsim_aggregation(scene)
    dt = float(scene.get("dt", 0.1))
    ego = scene["ego"]
    n = len(ego["x"])
    vehicle = _vehicle(ns, ego)
    times = _time_points(ns, n, dt)
    sampling = ns.ts.TrajectorySampling(num_poses=n - 1, interval_length=dt)

    agent = _ego_array(ns, ego)
    ref = scene.get("reference") or {}
    override = None
    if "ego" in ref:
        reference, ref_objects = _ego_array(ns, ref["ego"]), ref.get("objects")
    else:
        reference, ref_objects = agent.copy(), None  # EP's maximum over the agent alone
        if "progress" in ref:
            override = (float(ref["progress"]), float(ref["multiplicative"]))
    # NAVSIM scores both proposals against one set of objects; a reference with its own objects cannot be mapped.
    if ref_objects is not None and ref_objects != scene["objects"]:
        raise ValueError("reference.objects differ from the scene's objects: NAVSIM scores proposals together")
    proposals = np.stack([reference, agent])
    tracks = _tracks(ns, scene["objects"], n, dt)
    drivable_map, centerline, route_lane_ids, route_lane_dict, lights = _map(ns, scene, n, dt)

    # metric-cache observation: NAVSIM's builder with the traffic lights of every step
    cache_ns = types.SimpleNamespace(_proposal_sampling=sampling, _map_radius=100)
    observation = ns.cache.MetricCacheProcessor._build_pdm_observation(cache_ns, tracks, lights, route_lane_dict)

    history = scene.get("history")
    past = None
    if history is not None and len(history["x"]) >= 2:
        h_dt = float(scene.get("history_dt", 0.5))
        h_states = _ego_array(ns, history)
        h_times = _time_points(ns, len(h_states), h_dt, last_at_zero=True)
        past = ns.traj.InterpolatedTrajectory(_ego_states(ns, h_states, h_times, _vehicle(ns, history)))

    human = scene.get("human")
    use_filter = human is not None and scene.get("human_filter", True)
    human_states = _ego_array(ns, human["ego"]) if human is not None else None
    human_tracks = None
    if use_filter:
        objects = human.get("objects")
        human_tracks = tracks if objects is None else _tracks(ns, objects, n, dt)
        relative = ns.conv.absolute_to_relative_poses([ns.sr.StateSE2(*s[:3]) for s in human_states])[1:]
        human_trajectory = ns.dc.Trajectory(np.array([p.serialize() for p in relative]), sampling)
    else:
        human_trajectory = None

    initial = _ego_states(ns, agent[:1], times[:1], vehicle)[0]
    metric_cache = types.SimpleNamespace(
        ego_state=initial,
        trajectory=ns.traj.InterpolatedTrajectory(_ego_states(ns, reference, times, vehicle)),
        human_trajectory=human_trajectory,
        past_human_trajectory=past,
        observation=observation,
        centerline=centerline,
        route_lane_ids=route_lane_ids,
        drivable_area_map=drivable_map,
        map_parameters=None,
        scene_type=ns.enum.SceneFrameType.ORIGINAL if use_filter else ns.enum.SceneFrameType.SYNTHETIC,
    )
    scorer = _scorer_class(ns)(sampling, ns.scorer.PDMScorerConfig(human_penalty_filter=use_filter), vehicle)
    scorer.reference_override = override
    replay = _Replay(proposals, tracks, human_states[None] if use_filter else None, human_tracks)
    filtered_df, agent_states = ns.nav.pdm_score_from_interpolated_trajectory(
        metric_cache, metric_cache.trajectory, sampling, replay, scorer, replay
    )
    (raw_results, progress_raw) = scorer.calls[0]
    raw_df = raw_results[1]
    human_df = scorer.calls[1][0][0] if use_filter else None

    ec = math.nan
    partner = scene.get("partner")
    if partner is not None:
        ec = _two_frame_comfort(
            ns, sampling, agent_states, _ego_array(ns, partner["ego"]), partner.get("earlier", True), dt
        )
    return {
        "raw": _metric_row(raw_df, ec),
        "filtered": _metric_row(filtered_df, ec),
        "human": None if human_df is None else _metric_row(human_df, math.nan),
        "score": _final_score(ns, filtered_df, ec),
        "raw_score": _final_score(ns, raw_df, ec),
        "progress_m": float(progress_raw[1]),
        "ep_derived": override is not None,
    }


def navsim_aggregation(scene: dict) -> dict:
    """Aggregation files: ``weights`` (x_hat vs starts) or ``score`` (two-stage combination)."""
    ns = setup()
    if "x_hat" in scene:
        first = pd.Series({"endpoint_x": scene["x_hat"][0], "endpoint_y": scene["x_hat"][1]})
        starts = pd.DataFrame(
            {"start_point_x": [s[0] for s in scene["starts"]], "start_point_y": [s[1] for s in scene["starts"]]},
            index=pd.Index([f"s{i}" for i in range(len(scene["starts"]))], name="token"),
        )
        sampling = ns.ts.TrajectorySampling(num_poses=40, interval_length=0.1)
        aggregator = ns.agg.SceneAggregator("orig", "prev", starts, sampling)
        weights = aggregator.calculate_pseudo_closed_loop_weights(first, starts)
        return {"weights": [float(w) for w in weights["weight"]]}
    now, prev = scene["now_scores"], scene["prev_scores"]
    pairs = [(f"now{i}", f"prev{i}") for i in range(len(now))]
    rows = [("orig", scene["s1_orig"], 1.0), ("prev", scene["s1_prev"], 1.0)]
    rows += [(f"now{i}", s, w) for i, (s, w) in enumerate(zip(now, scene["now_weights"], strict=True))]
    rows += [(f"prev{i}", s, w) for i, (s, w) in enumerate(zip(prev, scene["prev_weights"], strict=True))]
    df = pd.DataFrame(rows, columns=["token", "score", "weight"])
    combined, _, _ = ns.run2.calculate_individual_mapping_scores(df, {("orig", "prev"): pairs})
    return {"score": float(combined["score"])}


# --------------------------------------------------------------------------- CLI


def label_block(result: dict) -> dict:
    block = {"commit": NAVSIM_COMMIT, "nuplan_commit": NUPLAN_COMMIT}
    if "weights" in result or ("score" in result and "raw" not in result):
        block.update(result)
    else:
        block.update({k: result[k] for k in ("raw", "filtered", "score", "progress_m")})
        if result["ep_derived"]:
            block["ep_derived"] = "reference given as progress/multiplicative, fed to PDMScorer as proposal 0"
    block["how"] = "tests/metrics/navsim_reference.py --write-labels"
    return block


def _format(path: str, r: dict) -> str:
    if "raw" not in r:
        return f"{path}: {json.dumps(r)}"

    def cell(v):
        return f"{'-':>8s}" if v is None else f"{v:8.4f}"

    lines = [f"{path}: score {r['score']:.6f} (raw {r['raw_score']:.6f}), progress {r['progress_m']:.4f} m"]
    lines.append(f"  {'metric':32s} {'value':>8s} {'raw':>8s} {'human':>8s}")
    for name in METRICS:
        human = None if r["human"] is None else r["human"][name]
        lines.append(f"  {name:32s} {cell(r['filtered'][name])} {cell(r['raw'][name])} {cell(human)}")
    if r["ep_derived"]:
        lines.append("  (EP derived: reference given as numbers)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Score simdrive metric scene files with NAVSIM's own code.")
    parser.add_argument("files", nargs="+", metavar="FILE.json")
    parser.add_argument("--navsim", default=os.environ.get("NAVSIM_ROOT"), help="NAVSIM source tree (NAVSIM_ROOT)")
    parser.add_argument("--nuplan", default=os.environ.get("NUPLAN_DEVKIT_ROOT"), help="nuplan-devkit tree")
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--write-labels", action="store_true", help="write a 'navsim' block into each file")
    args = parser.parse_args(argv)
    setup(args.navsim, args.nuplan)
    results = {}
    for path in args.files:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        results[path] = result = navsim_scores(copy.deepcopy(data))
        if args.write_labels:
            data["navsim"] = label_block(result)
            Path(path).write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
        if not args.json:
            print(_format(path, result))
    if args.json:
        print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
