"""The long closed loop (protocol `closed-loop-long`): the agent drives the scene itself, from the human's state
at t = 0 for `drive_seconds` (16 s), replanning every `replan_interval` (0.5 s), tracked at 10 Hz among traffic
that reacts throughout. The drive ends earlier where the ego reaches the end of its route.

The executed drive is scored with EPDMS's own sub-metrics in consecutive 4 s windows (`drive_windows`), each
window a frame of the executed states:
- NC, DAC, DDC, TLC, TTC, LK on the window's states and objects; HC on its states after the drive's own 1.5 s
  before the window (NAVSIM's 2 Hz past);
- EP against PDM-Closed driven from the same window start, for the window's length (the first window's
  reference is the scene cache's `orig` one: nothing the agent did comes before it);
- EC between consecutive plans: the two plans' own 4 s executions (the ego alone, which traffic does not move)
  compared as NAVSIM compares a frame pair, one value per pair; a window holds the fraction of the pairs whose
  later plan starts in it that pass;
- a tail of the drive shorter than `MIN_WINDOW_STEPS` is left unscored.
The scene's score is the length-weighted mean of the window scores. The report keeps NAVSIM's columns: the
`*_stage_one` columns hold the first window (planned from the human's state, as stage one is), the
`*_stage_two` columns the length-weighted mean of the later windows (the states the agent reached itself, which
stage two imitates). `extra` adds an episode summary in nuPlan's manner: `episode_score`, `route_completion`,
the first (at-fault) collision, the drive's length and the plans made.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from simdrive import metrics
from simdrive.agents.pdm_closed import metric_ego
from simdrive.eval.adapter import frame_inputs
from simdrive.eval.cache import SceneCache, reference
from simdrive.eval.settings import EvalSettings
from simdrive.metrics.collisions import nc_details
from simdrive.metrics.comfort import extended_comfort_failures, extended_comfort_rms
from simdrive.metrics.forensics import Finding, extended_comfort_finding
from simdrive.rollout import agent_observation
from simdrive.tracker import track_plan
from simdrive.types import HISTORY_STEPS, EgoStates, MapGeometry, ObjectStates, Rollout, Route, Trajectory
from simdrive.world.world import SIM_DT, steps_of

WINDOW_STEPS = 40  # 4 s: EPDMS's frame
MIN_WINDOW_STEPS = 10  # a tail shorter than 1 s is too short for the comfort filters to mean anything
ROUTE_END_MARGIN = 6.0  # [m] the rear axle this close to the route's end: the ego's front is at the map's edge
MULTIPLICATIVE = metrics.METRIC_NAMES[:4]
# the episode summary's weighted part: nuPlan's closed-loop score puts route progress where EPDMS has EP
EPISODE_WEIGHTS = {"route_completion": 5.0, "time_to_collision_within_bound": 5.0, "lane_keeping": 2.0,
                   "history_comfort": 2.0, "two_frame_extended_comfort": 2.0}


@dataclass(frozen=True)
class PlanRecord:
    step: int
    state: np.ndarray  # (6,) the tracker's [x, y, heading, speed, acceleration, steering] when planned
    poses: np.ndarray  # (8, 3) in that state's ego frame


@dataclass(frozen=True)
class Drive:
    """An executed drive: the ego from HISTORY_STEPS before t = 0 to its last step; per step from t = 0 the
    objects and signal states; the world's map at each window start; the plans and PDM-Closed's references."""

    ego: EgoStates
    objects: tuple[ObjectStates, ...]
    signal_states: tuple[tuple[tuple[str, str], ...], ...]  # empty: no traffic lights
    maps: dict[int, MapGeometry]  # window start step -> the map (signal states of that step)
    route: Route
    plans: tuple[PlanRecord, ...]
    references: dict[int, metrics.EgoStates]  # window start step -> PDM-Closed's executed states from there
    collision_step: int | None = None  # first step with a highway-env collision of the ego
    end: str = "time"  # "time" or "route end"

    @property
    def steps(self) -> int:
        return len(self.objects) - 1


def drive_windows(steps: int, window: int = WINDOW_STEPS, minimum: int = MIN_WINDOW_STEPS) -> list[tuple[int, int]]:
    """(start, stop) steps of the scored windows of a drive of `steps` steps: consecutive, `window` long, the
    last one shorter; a tail shorter than `minimum` is dropped (unless it is all there is)."""
    bounds = [(start, min(start + window, steps)) for start in range(0, steps, window)]
    if len(bounds) > 1 and bounds[-1][1] - bounds[-1][0] < minimum:
        bounds.pop()
    return bounds


def plan_pair_comfort(plans: tuple[PlanRecord, ...], feed: str = "navsim") -> list[float]:
    """EC of each pair of consecutive plans (plans[k - 1], plans[k]), k >= 1: their own 4 s executions compared
    over the overlap, as NAVSIM compares a frame with the one planned 0.5 s before it."""
    return _pair_values(plan_pair_rms(plans, feed))


def _pair_values(rms: list[dict[str, float]]) -> list[float]:
    return [0.0 if extended_comfort_failures(pair) else 1.0 for pair in rms]


def plan_pair_rms(plans: tuple[PlanRecord, ...], feed: str = "navsim") -> list[dict[str, float]]:
    """EC's RMS differences of each pair of consecutive plans (`plan_pair_comfort`'s)."""
    executed = [metric_ego(track_plan(plan.state, plan.poses, WINDOW_STEPS), feed=feed) for plan in plans]
    return [extended_comfort_rms(b, a, SIM_DT, gap=later.step - earlier.step)
            for earlier, later, a, b in zip(plans, plans[1:], executed, executed[1:], strict=False)]


def window_inputs(drive: Drive, start: int, stop: int, comfort_feed: str = "navsim") -> metrics.FrameInputs:
    """The executed states of steps start..stop as an EPDMS frame, its past the drive's own."""
    index = slice(HISTORY_STEPS + start, HISTORY_STEPS + stop + 1)
    signals = drive.signal_states[start:stop + 1] if drive.signal_states else ()
    rollout = Rollout(ego=drive.ego[index], objects=drive.objects[start:stop + 1], signal_states=signals)
    history = drive.ego[slice(start, HISTORY_STEPS + start + 1)]
    return frame_inputs(rollout, history, drive.maps[start], drive.route, None, comfort_feed)


@dataclass(frozen=True)
class Window:
    start: int
    stop: int
    values: metrics.SubMetrics
    score: float
    at_fault_collision_step: int | None  # absolute step of the first at-fault collision in the window
    findings: tuple[Finding, ...] = ()  # the window's failed checks (steps from the window's start)
    inputs: metrics.FrameInputs | None = None  # the window as it was scored


def score_windows(drive: Drive, comfort_feed: str = "navsim") -> list[Window]:
    """Every scored window of the drive (see the module docstring), with the forensics of its failed checks."""
    rms = plan_pair_rms(drive.plans, comfort_feed)
    comfort = _pair_values(rms)
    plan_steps = [plan.step for plan in drive.plans[1:]]
    windows = []
    for start, stop in drive_windows(drive.steps):
        inputs = window_inputs(drive, start, stop, comfort_feed)
        states = drive.references.get(start)
        ref = None if states is None else inputs.with_ego(states.slice(slice(0, len(inputs.ego))))
        scores = metrics.score_frame(inputs, reference=ref, human_filter_on=False)
        pairs = [k for k, step in enumerate(plan_steps) if start <= step < stop]
        values = replace(scores.raw, two_frame_extended_comfort=float(np.mean([comfort[k] for k in pairs]))
                         if pairs else math.nan)
        at_fault = None
        if values.no_at_fault_collisions < 1.0:
            hits = [c.step for c in nc_details(scores.context).collisions if c.at_fault]
            at_fault = start + min(hits) if hits else None
        findings = metrics.frame_findings(scores.context, values, skip=("two_frame_extended_comfort",))
        if values.two_frame_extended_comfort < 1.0:  # the window's EC: the share of its plan pairs that pass
            failed = [k for k in pairs if comfort[k] < 1.0]
            k = failed[0]
            findings.append(extended_comfort_finding(
                rms[k], values.two_frame_extended_comfort, plan_steps[k] - start,
                f"the plan before ({len(failed)} of the window's {len(pairs)} plan pairs failed; the first, planned "
                f"at {plan_steps[k] * SIM_DT:.1f} s)"))
        windows.append(Window(start, stop, values, metrics.frame_score(values), at_fault, tuple(findings), inputs))
    return windows


def _weighted(windows: list[Window], value) -> float:
    pairs = [(w.stop - w.start, value(w)) for w in windows]
    pairs = [(n, v) for n, v in pairs if not math.isnan(v)]
    total = sum(n for n, _ in pairs)
    return sum(n * v for n, v in pairs) / total if total else math.nan


def episode_summary(windows: list[Window], route_completion: float) -> float:
    """nuPlan-style whole-drive score: NC, DAC, DDC, TLC each at their worst window, times the weighted mean of
    route completion, the worst window's TTC and HC, and the mean LK and EC."""
    worst = {name: min(getattr(w.values, name) for w in windows)
             for name in (*MULTIPLICATIVE, "time_to_collision_within_bound", "history_comfort")}
    terms = {"route_completion": route_completion, "time_to_collision_within_bound": worst[
        "time_to_collision_within_bound"], "history_comfort": worst["history_comfort"],
        "lane_keeping": _weighted(windows, lambda w: w.values.lane_keeping),
        "two_frame_extended_comfort": _weighted(windows, lambda w: w.values.two_frame_extended_comfort)}
    weighted = [(EPISODE_WEIGHTS[name], value) for name, value in terms.items() if not math.isnan(value)]
    return math.prod(worst[name] for name in MULTIPLICATIVE) * sum(w * v for w, v in weighted) / sum(
        w for w, _ in weighted)


def drive_result(token: str, drive: Drive, human_progress: float, progress: float, comfort_feed: str = "navsim",
                 extra: dict | None = None, states: dict | None = None) -> metrics.SceneResult:
    """The scene result of a drive: windows aggregated (module docstring), the episode summary in `extra`, the
    windows' failed checks in `forensics` (a window is the frame "k", the k-th window; stage_one for the first).
    `progress` / `human_progress`: [m] along the route by the ego / by the human log over the same time. Where
    `states` is a dict, each window's metric inputs are put in it under "stage/k"."""
    windows = score_windows(drive, comfort_feed)
    first, later = windows[0], windows[1:]
    nan = dict.fromkeys(metrics.METRIC_NAMES, math.nan)
    stage_two = {name: _weighted(later, lambda w, n=name: getattr(w.values, n)) for name in nan} if later else nan
    completion = 1.0 if human_progress <= 1.0 else min(1.0, max(0.0, progress) / human_progress)
    at_fault = next((w.at_fault_collision_step for w in windows if w.at_fault_collision_step is not None), None)
    summary = {
        "episode_score": episode_summary(windows, completion), "route_completion": completion,
        "collision_s": "" if drive.collision_step is None else round(drive.collision_step * SIM_DT, 1),
        "at_fault_collision_s": "" if at_fault is None else round(at_fault * SIM_DT, 1),
        "drive_s": round(drive.steps * SIM_DT, 1), "drive_end": drive.end, "plans": len(drive.plans),
        "window_scores": ";".join(f"{w.score:.4f}" for w in windows),
    }
    detail = {"windows": [{"start_s": round(w.start * SIM_DT, 1), "stop_s": round(w.stop * SIM_DT, 1),
                           "score": w.score, **w.values.as_dict()} for w in windows]}
    forensics = tuple(finding.entry("stage_one" if k == 0 else "stage_two", str(k), SIM_DT)
                      for k, w in enumerate(windows) for finding in w.findings)
    if states is not None:
        states.update({f"{'stage_one' if k == 0 else 'stage_two'}/{k}": w.inputs for k, w in enumerate(windows)})
    return metrics.SceneResult(
        token, True, first.values.as_dict(), stage_two, first.score, _weighted(later, lambda w: w.score),
        _weighted(windows, lambda w: w.score), extra={**(extra or {}), **summary}, detail=detail, forensics=forensics)


def _route_position(route: Route, xy) -> float:
    return float(route.project(np.asarray(xy)[:2]))


def run_drive(agent, cache: SceneCache, settings: EvalSettings, call) -> tuple[Drive, float]:
    """Drive the scene with `agent` (each plan through `call(observation)`, which checks it); returns the drive
    and the ego's progress along the route [m]."""
    world = cache.world(0)
    replan = steps_of(settings.replan_interval)
    last = steps_of(settings.drive_seconds)
    route_end = float(world.route.arc_length[-1]) - ROUTE_END_MARGIN
    start = _route_position(world.route, world.ego.state)
    objects, signals, maps, plans, references = [world.objects()], [world.signal_states()], {}, [], {}
    collision_step, end = None, "time"
    while world.step_count < last:
        step = world.step_count
        if step % WINDOW_STEPS == 0:
            maps[step] = world.map
            references[step] = cache.references["orig"] if step == 0 else reference(world)
        if step % replan == 0:
            future = (cache.human_log.future(step, world.ego.state[:3], motion_headings=True)
                      if agent.privileged else None)
            plan = call(agent_observation(world.snapshot(future), agent))
            plans.append(PlanRecord(step, world.ego.state[:6].copy(), plan.poses))
            world.set_plan(plan)
        objects.append(world.step_and_export())
        signals.append(world.signal_states())
        if collision_step is None and world.crashed:
            collision_step = world.step_count
        if _route_position(world.route, world.ego.state) >= route_end:
            end = "route end"
            break
    drive = Drive(world.ego_record.states(-HISTORY_STEPS, world.step_count + 1), tuple(objects),
                  tuple(signals) if world.signals is not None else (), maps, world.route, tuple(plans), references,
                  collision_step, end)
    return drive, _route_position(world.route, world.ego.state) - start


def human_progress(cache: SceneCache, route: Route, step: int) -> float:
    """[m] along the route that the human log covers from t = 0 to `step`."""
    log = cache.human_log
    at = log.ego.pose[min(log.index(step), len(log.ego) - 1)]
    return _route_position(route, at) - _route_position(route, log.ego.pose[log.index(0)])


def evaluate_drive(agent, cache: SceneCache, settings: EvalSettings, call, extra: dict, states: dict | None = None
                   ) -> metrics.SceneResult:
    drive, progress = run_drive(agent, cache, settings, call)
    first = drive.plans[0]
    extra = {**extra, **displacement_errors(Trajectory(first.poses), cache, 0)}
    return drive_result(cache.token, drive, human_progress(cache, drive.route, drive.steps), progress,
                        settings.comfort_feed, extra, states)


def displacement_errors(plan: Trajectory, cache: SceneCache, step: int) -> dict[str, float]:
    """Open-loop ADE / FDE [m] of a plan made at `step` against the human log's poses at the same times."""
    human = cache.human_log.future(step).poses
    errors = np.hypot(*(plan.poses[:, :2] - human[:, :2]).T)
    return {"ade": float(errors.mean()), "fde": float(errors[-1])}
