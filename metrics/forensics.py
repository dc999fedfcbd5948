"""Scene forensics: for each failed check of a scored frame, when it first failed and against what.

``frame_findings(ctx, values)`` explains each sub-metric of ``values`` below 1 (nothing is computed for the checks
that passed) from the arrays its metric computed on the same :class:`FrameContext` (the collision list, the off-road
flags, the wrong-way windows, the centerline deviations, the red-light entries, the comfort signals), so the story
agrees with the value by construction:

- NC: the first at-fault collision of the value's kind (vehicle 0, static 0.5): its step and the partner's id;
- DAC: the first step with a corner off the drivable area; the object is that corner (front-left, ...);
- DDC: the first step whose 1 s window of wrong-way travel reached the threshold of the value (2 m: 0.5, 6 m: 0);
  the object is the lane the box centre is in then (off-route) or "no lane";
- TLC: the first step the box meets an on-route connector under a red light; the object is the light's id;
- EP: the agent's progress against the best progress of the frame (PDM-Closed's); no step;
- TTC: the step of the failing projection and the object it meets;
- LK: the step at which the centre had strayed > 0.5 m from the route centerline for the 2 s window; the lane the
  centre is in then;
- HC: the first step (from the frame start; negative: in the past) at which a comfort bound is broken, which one;
- EC: which RMS differences to the partner plan are above their bound; no step.

Steps count from the frame's first state (``time = step * dt``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from .areas import DDC_COMPLIANT_M, DDC_VIOLATION_M, red_light_entries, wrong_way_steps, wrong_way_windows
from .collisions import FRONT, OBJECT_STOPPED, nc_details, ttc_details
from .comfort import (
    EC_BOUNDS,
    HC_BOUNDS,
    MAX_ABS_LAT_ACCEL,
    MAX_ABS_LON_JERK,
    MAX_ABS_MAG_JERK,
    MAX_ABS_YAW_ACCEL,
    MAX_ABS_YAW_RATE,
    MAX_LON_ACCEL,
    MIN_LON_ACCEL,
    comfort_within_bounds,
    extended_comfort_failures,
    frame_extended_comfort_rms,
)
from .context import FrameContext, _in_any
from .lanes import LK_DEVIATION_M, centerline_deviation, deviation_runs, lk_window_steps
from .progress import multiplicative_product, raw_progress
from .score import METRIC_NAMES, FrameScores, SubMetrics

CORNER_NAMES = ("front-left", "rear-left", "rear-right", "front-right")  # EgoStates.corners' order
# NAVSIM's short names (the report's, explain's and the forensics' sentences)
SHORT_NAMES = dict(zip(METRIC_NAMES, ("NC", "DAC", "DDC", "TLC", "EP", "TTC", "LK", "HC", "EC"), strict=True))
HC_LIMITS = {  # how each bound reads in a sentence
    "lon_acceleration": (f"longitudinal acceleration outside ({MIN_LON_ACCEL}, {MAX_LON_ACCEL})", "m/s^2"),
    "lat_acceleration": (f"|lateral acceleration| >= {MAX_ABS_LAT_ACCEL}", "m/s^2"),
    "jerk": (f"|jerk| >= {MAX_ABS_MAG_JERK}", "m/s^3"),
    "lon_jerk": (f"|longitudinal jerk| >= {MAX_ABS_LON_JERK}", "m/s^3"),
    "yaw_acceleration": (f"|yaw acceleration| >= {MAX_ABS_YAW_ACCEL}", "rad/s^2"),
    "yaw_rate": (f"|yaw rate| >= {MAX_ABS_YAW_RATE}", "rad/s"),
}
EC_UNITS = {"acceleration": "m/s^2", "jerk": "m/s^3", "yaw_rate": "rad/s", "yaw_acceleration": "rad/s^2"}


@dataclass(frozen=True)
class Finding:
    """One failed check of a frame: the metric, its value, the first failing step (None where the metric has no
    step, e.g. EP), what it failed against (None where nothing) and a short sentence."""

    metric: str
    value: float
    step: int | None
    object: str | None
    detail: str

    def entry(self, stage: str, frame: str, dt: float) -> dict:
        """The scene file's forensics entry (docs/evaluation.md, "Forensics")."""
        return {"stage": stage, "frame": frame, "metric": self.metric, "value": float(self.value),
                "step": self.step, "time": None if self.step is None else round(self.step * dt, 6),
                "object": self.object, "detail": self.detail}


def _at(ctx: FrameContext, step: int) -> str:
    return f"{step * ctx.inputs.dt:.1f} s"


def _lane_at(ctx: FrameContext, step: int) -> str:
    """The lane whose polygon holds the box centre at `step` (its id where the map names lanes), or "no lane"."""
    geometry = ctx.inputs.map.geometry
    lanes = geometry["area_polygons"][: geometry["n_lanes"]]
    center = ctx.ego_center[step]
    holding = np.flatnonzero(shapely.contains_xy(lanes, center[0], center[1]))
    if not len(holding):
        return "no lane"
    names = ctx.inputs.map.lane_ids
    return names[holding[0]] if names else f"lane {int(holding[0])}"


def _no_at_fault_collisions(ctx: FrameContext, value: float) -> Finding:
    details = nc_details(ctx)
    # the collision that gave the value: the first at-fault one of the value's kind (NC is their minimum)
    hit = next(c for c in details.collisions if c.at_fault and c.value == details.value)
    objects = ctx.inputs.objects
    what = "static object" if objects.is_static[hit.object_index] else "vehicle"
    how = {OBJECT_STOPPED: f"hit the stopped {what}" if what == "vehicle" else "hit the static object",
           FRONT: f"front bumper hit {what}"}.get(hit.kind, f"side contact, in several lanes or off-road, with {what}")
    return Finding("no_at_fault_collisions", value, hit.step, hit.object_id,
                   f"{how} {hit.object_id} at {_at(ctx, hit.step)} (ego {ctx.ego_speed[hit.step]:.1f} m/s)")


def _drivable_area_compliance(ctx: FrameContext, value: float) -> Finding:
    off = ctx.non_drivable
    step = int(np.argmax(off))
    if "areas" in ctx.__dict__:
        outside = ctx.areas.corner_outside[step]
    else:  # the same test, for that step's corners alone
        outside = ~_in_any(ctx.inputs.map.geometry["drivable_polygons"], ctx.ego_corners[step:step + 1])[0]
    corners = [CORNER_NAMES[k] for k in np.flatnonzero(outside)]
    x, y = ctx.ego_center[step]
    return Finding("drivable_area_compliance", value, step, corners[0],
                   f"{' and '.join(corners)} corner{'s' if len(corners) > 1 else ''} off the drivable area at "
                   f"{_at(ctx, step)} (centre at {x:.1f}, {y:.1f}; off-road in {int(off.sum())} of {len(off)} steps)")


def _driving_direction_compliance(ctx: FrameContext, value: float) -> Finding:
    windows = np.asarray(wrong_way_windows(ctx, wrong_way_steps(ctx)))
    threshold = DDC_COMPLIANT_M if value > 0.0 else DDC_VIOLATION_M
    step = int(np.argmax(windows >= threshold))
    return Finding("driving_direction_compliance", value, step, _lane_at(ctx, step),
                   f"{windows.max():.1f} m against the route's direction within 1 s ({threshold:g} m reached at "
                   f"{_at(ctx, step)}, centre in {_lane_at(ctx, step)})")


def _traffic_light_compliance(ctx: FrameContext, value: float) -> Finding:
    steps, connectors = red_light_entries(ctx)
    step, k = int(steps[0]), int(connectors[0])
    world_map = ctx.inputs.map
    light = world_map.connector_lights[k] if world_map.connector_lights else f"of connector {k}"
    lane = world_map.connector_ids[k] if world_map.connector_ids else f"connector {k}"
    return Finding("traffic_light_compliance", value, step, light,
                   f"entered {lane} on red (light {light}) at {_at(ctx, step)} (ego {ctx.ego_speed[step]:.1f} m/s)")


def _ego_progress(ctx: FrameContext, value: float) -> Finding:
    progress = raw_progress(ctx)
    reference = ctx.reference
    best = progress * multiplicative_product(ctx)
    if reference is not None:
        best = max(best, reference.progress * reference.multiplicative)
    # EP < 1 only where the reference's progress (times its multiplicative checks) is the best
    return Finding("ego_progress", value, None, None,
                   f"progress {progress:.1f} m, {value:.0%} of PDM-Closed's {best:.1f} m")


def _time_to_collision_within_bound(ctx: FrameContext, value: float) -> Finding:
    _, ((step, offset, index),) = ttc_details(ctx)
    ident = ctx.inputs.objects.ids[index]
    return Finding("time_to_collision_within_bound", value, step, ident,
                   f"at {_at(ctx, step)} ({ctx.ego_speed[step]:.1f} m/s) the ego, projected "
                   f"{offset * ctx.inputs.dt:.1f} s ahead, meets {ident}")


def _lane_keeping(ctx: FrameContext, value: float) -> Finding:
    counted, starts, ends = deviation_runs(ctx)
    window = lk_window_steps(ctx.inputs.dt)
    run = int(np.argmax(ends - starts >= window))
    first, step = int(counted[starts[run]]), int(counted[starts[run] + window - 1])
    worst = float(centerline_deviation(ctx)[counted[starts[run]:ends[run]]].max())
    return Finding("lane_keeping", value, step, _lane_at(ctx, step),
                   f"centre more than {LK_DEVIATION_M} m from the route centerline from {_at(ctx, first)} on "
                   f"({window} steps by {_at(ctx, step)}, up to {worst:.1f} m; centre in {_lane_at(ctx, step)})")


def _readable(name: str) -> str:
    return name.replace("lon_", "longitudinal ").replace("lat_", "lateral ").replace("_", " ")


def _history_comfort(ctx: FrameContext, value: float) -> Finding:
    signals, past = ctx.__dict__["_history_comfort"]  # history_comfort's own signals; row 1 is the agent's
    broken = {name: np.flatnonzero(~ok[1]) for name, ok in comfort_within_bounds(signals).items()}
    first = {name: int(where[0]) for name, where in broken.items() if len(where)}
    name = min(first, key=lambda n: (first[n], HC_BOUNDS.index(n)))
    index = first[name]
    # the interpolated past ends 0.2 s before t = 0 (NAVSIM joins it to the frame as if 0.1 s apart)
    step = index - past if index >= past else index - past - 1
    text, unit = HC_LIMITS[name]
    others = sorted(set(first) - {name}, key=HC_BOUNDS.index)
    also = f"; also {', '.join(_readable(n) for n in others)}" if others else ""
    where = "in the past" if step < 0 else "in the frame"
    row = signals[name][1]
    peak = int(np.argmax(np.abs(row)))
    peak_step = peak - past if peak >= past else peak - past - 1
    return Finding("history_comfort", value, step, None,
                   f"{text}: {row[index]:.2f} {unit} at {_at(ctx, step)} ({where}; filtered, peak {row[peak]:.2f} at "
                   f"{_at(ctx, peak_step)}){also}")


def _two_frame_extended_comfort(ctx: FrameContext, value: float) -> Finding:
    return extended_comfort_finding(frame_extended_comfort_rms(ctx), value)


def extended_comfort_finding(rms: dict[str, float], value: float, step: int | None = None,
                             what: str = "the plan 0.5 s apart") -> Finding:
    """EC's finding from the RMS differences of a frame pair (``comfort.extended_comfort_rms``)."""
    failed = extended_comfort_failures(rms)
    text = ", ".join(f"{k.replace('_', ' ')} {v:.2f} > {EC_BOUNDS[k]} {EC_UNITS[k]}" for k, v in failed.items())
    return Finding("two_frame_extended_comfort", value, step, None, f"RMS difference to {what}: {text}")


EXPLAIN = {
    "no_at_fault_collisions": _no_at_fault_collisions,
    "drivable_area_compliance": _drivable_area_compliance,
    "driving_direction_compliance": _driving_direction_compliance,
    "traffic_light_compliance": _traffic_light_compliance,
    "ego_progress": _ego_progress,
    "time_to_collision_within_bound": _time_to_collision_within_bound,
    "lane_keeping": _lane_keeping,
    "history_comfort": _history_comfort,
    "two_frame_extended_comfort": _two_frame_extended_comfort,
}


def frame_findings(ctx: FrameContext, values: SubMetrics, skip: tuple[str, ...] = ()) -> list[Finding]:
    """A finding for each sub-metric of `values` below 1 (NaN: not scored), in report order, from the arrays of
    the context the values were computed on; the metrics in `skip` are left to the caller."""
    out = []
    for name in METRIC_NAMES:
        value = getattr(values, name)
        if name not in skip and not math.isnan(value) and value < 1.0:
            out.append(EXPLAIN[name](ctx, value))
    return out


def score_findings(scores: FrameScores, skip: tuple[str, ...] = ()) -> list[Finding]:
    """``frame_findings`` of a scored frame (``score_frame``'s result): its values after the human filter."""
    return frame_findings(scores.context, scores.filtered, skip)
