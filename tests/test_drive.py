"""The long closed loop (`simdrive.eval.drive`): windows and aggregation on hand-built drives with known answers,
and the protocol end to end on real scenes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from simdrive.scenarios import scene

from simdrive.eval import drive as long_loop
from simdrive.eval.drive import Drive, PlanRecord, drive_result, drive_windows, plan_pair_comfort, score_windows
from simdrive.types import HISTORY_STEPS, EgoStates, ObjectStates, ObjectType
from simdrive.world import World

SPEED = 20.0
STEPS = 160  # a 16 s drive


def test_windows_of_a_full_drive_are_four_of_four_seconds():
    assert drive_windows(160) == [(0, 40), (40, 80), (80, 120), (120, 160)]
    assert drive_windows(155) == [(0, 40), (40, 80), (80, 120), (120, 155)]  # the drive ended at the route's end
    assert drive_windows(125) == [(0, 40), (40, 80), (80, 120)]  # a 0.5 s tail is not scored
    assert drive_windows(6) == [(0, 6)]


@given(steps=st.integers(1, 1200), window=st.integers(10, 80), minimum=st.integers(1, 10))
def test_windows_tile_the_drive_and_leave_at_most_a_short_tail(steps, window, minimum):
    bounds = drive_windows(steps, window, minimum)
    assert bounds[0][0] == 0
    assert all(a[1] == b[0] for a, b in zip(bounds, bounds[1:], strict=False))  # consecutive
    assert all(0 < stop - start <= window for start, stop in bounds)
    unscored = steps - bounds[-1][1]
    assert unscored == 0 or (unscored < minimum and len(bounds) >= 1)


def _straight_drive(world: World, collision_step: int | None = None, braking_plans: tuple[int, ...] = ()) -> Drive:
    """The ego at constant speed along its (straight) lane for 16 s after a 1.5 s past the same; an object sits
    on the ego's box around `collision_step` only; every 0.5 s a plan: straight ahead at constant speed, except
    the plans numbered in `braking_plans`, which stop hard."""
    route = world.route  # straight here: drive along its centreline from the ego's projection onto it
    s0 = float(route.project(world.ego.state[:2]))
    x0, y0 = (np.interp(s0, route.arc_length, route.centerline[:, k]) for k in (0, 1))
    x1, y1 = (np.interp(s0 + 1.0, route.arc_length, route.centerline[:, k]) for k in (0, 1))
    heading = float(np.arctan2(y1 - y0, x1 - x0))
    steps = np.arange(-HISTORY_STEPS, STEPS + 1)
    along = SPEED * steps * 0.1
    pose = np.stack([x0 + along * np.cos(heading), y0 + along * np.sin(heading), np.full(len(steps), heading)], 1)
    n = len(steps)
    ego = EgoStates(pose=pose, velocity=np.tile([SPEED, 0.0], (n, 1)), acceleration=np.zeros((n, 2)),
                    yaw_rate=np.zeros(n), steering_angle=np.zeros(n), time=steps * 0.1)
    objects = []
    for step in range(STEPS + 1):
        if collision_step is not None and abs(step - collision_step) <= 1:
            i = HISTORY_STEPS + step
            centre = pose[i, :2] + 1.5 * np.array([np.cos(heading), np.sin(heading)])
            objects.append(ObjectStates(np.array([7]), np.array([ObjectType.VEHICLE]), centre[None],
                                        np.array([heading]), np.array([5.0]), np.array([2.0]), np.zeros((1, 2)),
                                        np.zeros((1, 2))))
        else:
            objects.append(ObjectStates.empty())
    times = 0.5 * np.arange(1, 9)
    cruise = np.stack([SPEED * times, np.zeros(8), np.zeros(8)], 1)
    stop = np.stack([np.minimum(SPEED * times - 4.0 * times**2, SPEED**2 / 8.0), np.zeros(8), np.zeros(8)], 1)
    plans = tuple(PlanRecord(step, np.array([*pose[HISTORY_STEPS + step], SPEED, 0.0, 0.0]),
                             stop if k in braking_plans else cruise) for k, step in enumerate(range(0, STEPS, 5)))
    maps = {start: world.map for start in range(0, STEPS, 40)}
    return Drive(ego, tuple(objects), (), maps, world.route, plans, references={}, collision_step=collision_step)


@pytest.fixture(scope="module")
def straight_world():
    return World.from_scene(scene("highway_sparse-001000"))


def test_a_collision_at_9_s_zeroes_exactly_the_window_that_holds_it(straight_world):
    clean = score_windows(_straight_drive(straight_world))
    hit = score_windows(_straight_drive(straight_world, collision_step=90))
    assert [w.values.no_at_fault_collisions for w in clean] == [1.0] * 4
    assert [w.values.no_at_fault_collisions for w in hit] == [1.0, 1.0, 0.0, 1.0]
    assert [w.score for w in hit] == [clean[0].score, clean[1].score, 0.0, clean[3].score]
    assert hit[2].at_fault_collision_step == 89  # the object arrives at 8.9 s, stopped: the ego's fault
    assert all(w.score > 0.9 for w in clean)


def test_a_collision_on_a_window_boundary_zeroes_both_windows(straight_world):
    hit = score_windows(_straight_drive(straight_world, collision_step=80))
    assert [w.values.no_at_fault_collisions for w in hit] == [1.0, 0.0, 0.0, 1.0]


def test_the_scene_aggregates_windows_as_documented(straight_world):
    drive = _straight_drive(straight_world, collision_step=90)
    windows = score_windows(drive)
    result = drive_result("token", drive, human_progress=SPEED * 16, progress=SPEED * 16)
    scores = [w.score for w in windows]
    assert result.score == pytest.approx(np.mean(scores))  # four full windows weigh the same
    assert result.stage_one_score == scores[0] and result.stage_two_score == pytest.approx(np.mean(scores[1:]))
    assert result.stage_one == windows[0].values.as_dict()
    assert result.stage_two["no_at_fault_collisions"] == pytest.approx(2 / 3)
    assert result.extra["at_fault_collision_s"] == 8.9 and result.extra["episode_score"] == 0.0
    assert result.extra["route_completion"] == 1.0 and result.extra["drive_s"] == 16.0
    assert len(result.detail["windows"]) == 4 and result.detail["windows"][2]["score"] == 0.0


def test_route_completion_is_progress_against_the_human_s(straight_world):
    drive = _straight_drive(straight_world)
    half = drive_result("token", drive, human_progress=SPEED * 16, progress=SPEED * 8)
    assert half.extra["route_completion"] == pytest.approx(0.5)
    full = drive_result("token", drive, human_progress=SPEED * 16, progress=SPEED * 16)
    assert half.extra["episode_score"] < full.extra["episode_score"]


def test_extended_comfort_compares_consecutive_plans(straight_world):
    steady = _straight_drive(straight_world)
    assert plan_pair_comfort(steady.plans) == [1.0] * (len(steady.plans) - 1)
    jumpy = _straight_drive(straight_world, braking_plans=(10,))  # the plan at 5 s, inside window 1 (4-8 s)
    values = plan_pair_comfort(jumpy.plans)
    assert values[9] == 0.0 and values[10] == 0.0 and sum(values) == len(values) - 2  # its two pairs fail
    windows = score_windows(jumpy)
    assert windows[1].values.two_frame_extended_comfort == pytest.approx(6 / 8)  # 8 pairs end in window 1
    assert windows[0].values.two_frame_extended_comfort == 1.0  # 7 pairs: the first plan has no partner
    assert windows[1].score < score_windows(steady)[1].score


def test_human_drives_the_whole_scene_closed_loop_long():
    """The protocol on a real scene: the human driver (replaying its log) drives 16 s, 32 plans, four windows,
    and completes the route as the log does."""
    from simdrive.agents import load_agent

    from simdrive.eval.cache import build_scene_cache
    from simdrive.eval.protocol import evaluate_scene
    from simdrive.eval.settings import EvalSettings

    settings = EvalSettings(protocol="closed-loop-long")
    cache = build_scene_cache(scene("highway_sparse-001000"), settings)
    assert cache.human_log.ego.time[-1] == pytest.approx(20.0)  # the drive's 16 s and the last plan's 4 s
    result = evaluate_scene(load_agent("human"), cache, settings)
    assert result.valid and result.extra["drive_s"] == 16.0 and result.extra["plans"] == 32
    assert len(result.detail["windows"]) == 4
    assert result.extra["route_completion"] > 0.97 and result.extra["collision_s"] == ""
    assert result.score > 0.8 and not math.isnan(result.stage_two_score)
    assert result.extra["ade"] < 0.05  # the first plan is the log itself
    one_at_a_time = evaluate_scene(load_agent("human"), cache, dataclasses.replace(settings, frames="sequential"))
    assert repr(one_at_a_time) == repr(result)  # the references batched or one world at a time


def test_the_drive_ends_at_the_route_s_end():
    """intersection_unprotected's exit road ends about 15 s in for a fast human: the drive stops there."""
    from simdrive.agents import load_agent

    from simdrive.eval.cache import build_scene_cache
    from simdrive.eval.protocol import evaluate_scene
    from simdrive.eval.settings import EvalSettings

    settings = EvalSettings(protocol="closed-loop-long")
    cache = build_scene_cache(scene("intersection_unprotected-001009"), settings)
    result = evaluate_scene(load_agent("human"), cache, settings)
    assert result.extra["drive_end"] == "route end" and 14.0 < result.extra["drive_s"] < 16.0
    assert result.valid and len(result.detail["windows"]) == 4  # the last one shorter
    # each window's PDM-Closed reference executes batched or one world at a time: the same drive
    one_at_a_time = evaluate_scene(load_agent("human"), cache, dataclasses.replace(settings, frames="sequential"))
    assert repr(one_at_a_time) == repr(result)
    assert result.detail["windows"][-1]["stop_s"] == result.extra["drive_s"]
    assert result.extra["route_completion"] > 0.95 and result.extra["drive_s"] >= 12 + long_loop.MIN_WINDOW_STEPS / 10
