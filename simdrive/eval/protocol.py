"""The evaluation protocols over one scene: NAVSIM v2's two-stage pseudo-simulation, its first stage alone
(NAVSIM v1-like), simdrive's closed loop, in which stage two starts from the world the agent itself
reached, and the long closed loop, in which the agent drives the whole scene (`simdrive.eval.drive`).

Every frame is a plan executed for 4 s (40 steps) among reactive traffic, scored with EPDMS against
the PDM-Closed reference of the same start state; stage one is filtered by the human's frames.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from simdrive import metrics
from simdrive.agents.base import Agent, SceneInfo
from simdrive.eval.cache import SceneCache, reference
from simdrive.eval.drive import displacement_errors, evaluate_drive
from simdrive.eval.execute import (
    FRAME_STEPS,
    PREV_STEP,
    AgentFailure,
    Frame,
    call_agent,
    plan_frames,
    plan_starts,
    reset_agent,
    run_frames,
)
from simdrive.eval.settings import EvalSettings
from simdrive.world import World


def _plan_frames(agent: Agent, worlds: list[World], cache: SceneCache, settings: EvalSettings) -> list[Frame]:
    return plan_frames(agent, worlds, cache.human_log, settings.plan_time_limit, settings.comfort_feed,
                       batched=settings.frames == "batched")

def stage_two_worlds(cache: SceneCache) -> list[World]:
    """The start worlds of stage two: every start point at 4 s, then every one at 3.5 s (now_i pairs with prev_i)."""
    worlds = []
    for label, starts in (("now", cache.starts_now), ("prev", cache.starts_prev)):
        for start in starts:
            world = cache.world(FRAME_STEPS if label == "now" else FRAME_STEPS + PREV_STEP)
            world.place_ego(start.pose, start.speed, start.acceleration)
            worlds.append(world)
    return worlds


def _anchor(frame: Frame, settings: EvalSettings) -> np.ndarray:
    return metrics.weight_anchor(frame.inputs, settings.endpoint)


def _stage_two_detail(orig: Frame, prev: Frame, s_orig, s_prev, pairs, cache: SceneCache) -> dict:
    """What re-aggregating the scene under other stage-two settings needs (`simdrive study`): the stage-one frame
    scores, both weight anchors of each, and every start point's position and frame score."""
    def xy(pose) -> list[float]:
        return [float(pose[0]), float(pose[1])]

    return {"stage_one": {"orig": s_orig.score, "prev": s_prev.score},
            "anchors": {use: {"orig": xy(metrics.weight_anchor(orig.inputs, use)),
                              "prev": xy(metrics.weight_anchor(prev.inputs, use))} for use in ("planned", "simulated")},
            "stage_two": {label: {"xy": [xy(s.pose) for s in starts], "score": [pair[k].score for pair in pairs]}
                          for k, (label, starts) in enumerate((("now", cache.starts_now),
                                                               ("prev", cache.starts_prev)))}}


def _with_forensics(result: metrics.SceneResult, scored: list[tuple[str, str, Frame, metrics.FrameScores]],
                    states: dict | None, **changes) -> metrics.SceneResult:
    """The result with the forensics of its scored frames ((stage, frame name, frame, scores), in scene order)
    and, where `states` is a dict, each frame's metric inputs put in it under "stage/frame"."""
    entries = []
    for stage, name, frame, scores in scored:
        entries += [finding.entry(stage, name, frame.inputs.dt) for finding in metrics.score_findings(scores)]
        if states is not None:
            states[f"{stage}/{name}"] = frame.inputs
    return dataclasses.replace(result, forensics=tuple(entries), **changes)


def evaluate_scene(agent: Agent, cache: SceneCache, settings: EvalSettings, traces: list[str] | None = None,
                   states: dict | None = None) -> metrics.SceneResult:
    """The scene's EPDMS under `settings.protocol`, with the forensics of its failed checks; an agent failure gives
    an invalid scene with its reason (and appends its traceback to `traces`, when given). Where `states` is a dict,
    the metric inputs of every scored frame are put in it ("stage/frame" -> FrameInputs: `--keep-states`)."""
    extra = {"scenario": cache.family, "seed": cache.seed, "agent": agent.name}
    try:
        reset_agent(agent, SceneInfo(cache.token, cache.family, cache.seed), settings.plan_time_limit)
        if settings.protocol == "closed-loop-long":
            return evaluate_drive(agent, cache, settings,
                                  lambda observation: call_agent(agent, observation, settings.plan_time_limit), extra,
                                  states)
        # The agent plans stage one, then (two-stage) stage two from the cached start points, each in one batch;
        # all their frames then execute as one batched world (stage two's starts do not depend on stage one).
        starts = [cache.world(0), cache.world(PREV_STEP)]
        plans = plan_starts(agent, starts, cache.human_log, settings.plan_time_limit)
        if settings.protocol == "two-stage":
            worlds_two = stage_two_worlds(cache)
            starts += worlds_two
            plans += plan_starts(agent, worlds_two, cache.human_log, settings.plan_time_limit) if worlds_two else []
        orig, prev, *frames_two = run_frames(starts, plans, settings.comfort_feed, settings.frames == "batched")
        extra.update(displacement_errors(orig.plan, cache, 0))
        human = cache.human_scores if settings.human_filter else (None, None)
        s_orig, s_prev = metrics.score_pair(
            orig.inputs, prev.inputs, reference_later=cache.reference("orig", orig.inputs),
            reference_earlier=cache.reference("prev", prev.inputs), human_later=human[0], human_earlier=human[1],
            human_filter_on=settings.human_filter)
        stage_one = [("stage_one", "orig", orig, s_orig), ("stage_one", "prev", prev, s_prev)]
        if settings.protocol == "stage-one":
            return _with_forensics(metrics.epdms_scene(cache.token, s_orig, s_prev, extra=extra), stage_one, states)
        if settings.protocol == "closed-loop":
            # stage two from where the agent got: 4 s after `orig`, 3.5 s after `prev` (a pair, like now_i, prev_i)
            now, before = _plan_frames(agent, [orig.world_after.copy(), prev.world_after.copy()], cache,
                                       settings)
            s_now, s_before = metrics.score_pair(
                now.inputs, before.inputs, reference_later=now.inputs.with_ego(reference(orig.world_after)),
                reference_earlier=before.inputs.with_ego(reference(prev.world_after)), human_filter_on=False)
            result = metrics.epdms_scene(cache.token, s_orig, s_prev, [s_now], [s_before], [1.0], [1.0], extra=extra)
            return _with_forensics(result, [*stage_one, ("stage_two", "now", now, s_now),
                                            ("stage_two", "prev", before, s_before)], states)
        # Stage two: now_i and prev_i are scored as a pair (EC).
        n = len(cache.starts_now)
        pairs = [metrics.score_pair(
            now.inputs, before.inputs, reference_later=cache.reference(f"now_{i}", now.inputs),
            reference_earlier=cache.reference(f"prev_{i}", before.inputs), human_filter_on=False)
            for i, (now, before) in enumerate(zip(frames_two[:n], frames_two[n:], strict=True))]
        now_weights = metrics.stage_two_weights(_anchor(orig, settings), [s.pose for s in cache.starts_now])
        prev_weights = metrics.stage_two_weights(_anchor(prev, settings), [s.pose for s in cache.starts_prev])
        result = metrics.epdms_scene(cache.token, s_orig, s_prev, [a for a, _ in pairs], [b for _, b in pairs],
                                     now_weights, prev_weights, extra=extra)
        scored = [*stage_one]
        for label, offset in (("now", 0), ("prev", n)):
            scored += [("stage_two", f"{label}_{i}", frames_two[offset + i], pair[0 if label == "now" else 1])
                       for i, pair in enumerate(pairs)]
        return _with_forensics(result, scored, states,
                               detail=_stage_two_detail(orig, prev, s_orig, s_prev, pairs, cache))
    except AgentFailure as failure:
        if traces is not None and failure.trace:
            traces.append(failure.trace)
        return metrics.invalid_scene(cache.token, str(failure), extra=extra)


assert math.isclose(FRAME_STEPS * 0.1, 4.0)
