"""Two-stage aggregation: weights, combined score per scene, report rows (NAVSIM column names)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from simdrive.metrics import (
    COMBINED_TOKEN,
    METRIC_NAMES,
    REPORT_COLUMNS,
    STAGE_ONE_TOKEN,
    STAGE_TWO_TOKEN,
    SubMetrics,
    epdms_scene,
    frame_score,
    invalid_scene,
    report_rows,
    stage_two_weights,
)


def sub(**overrides) -> SubMetrics:
    values = dict.fromkeys(METRIC_NAMES, 1.0)
    values.update(overrides)
    return SubMetrics(**values)


def stage_two(**overrides) -> SubMetrics:
    return sub(two_frame_extended_comfort=math.nan, **overrides)


def test_weights_gaussian_in_position():
    w = stage_two_weights([0.0, 0.0, 1.0], [[0.0, 0.0, 0.0], [0.0, 0.3, 2.0]])
    raw = np.array([1.0, math.exp(-0.09 / 0.2)])
    assert np.allclose(w, raw / raw.sum())  # heading is not part of the distance


def test_weights_uniform_when_nan():
    assert np.allclose(stage_two_weights([np.nan, 0.0], [[0.0, 0.0], [1.0, 0.0]]), [0.5, 0.5])


def test_weights_uniform_when_sum_is_tiny():
    # exp(-d^2 / 0.2) for d = 2 m is 2e-9: the sum is within atol 1e-8 of 0 -> uniform
    assert np.allclose(stage_two_weights([0.0, 0.0], [[2.0, 0.0], [-2.0, 0.0]]), [0.5, 0.5])
    w = stage_two_weights([0.0, 0.0], [[1.0, 0.0], [3.0, 0.0]])  # exp(-5) = 6.7e-3: not tiny
    assert w[0] > 0.99


def test_scene_combined_formula_and_columns():
    orig = sub(ego_progress=0.5)
    prev = sub(lane_keeping=0.0)
    now = [stage_two(), stage_two(no_at_fault_collisions=0.0)]
    prev2 = [stage_two(ego_progress=0.0), stage_two()]
    scene = epdms_scene(
        "tok",
        orig,
        prev,
        now,
        prev2,
        now_weights=[0.75, 0.25],
        prev_weights=[0.5, 0.5],
        extra={"scenario": "highway", "seed": 3, "agent": "cv", "time_s": 1.5},
    )
    s1o, s1p = frame_score(orig), frame_score(prev)
    s2_now = 0.75 * 1.0 + 0.25 * 0.0
    s2_prev = 0.5 * (9 / 14) + 0.5 * 1.0  # EP 0 without EC: (5 + 2 + 2) / 14
    assert scene.score == pytest.approx(0.5 * (s1o * s2_now + s1p * s2_prev))
    assert scene.stage_one_score == pytest.approx(0.5 * (s1o + s1p))
    assert scene.stage_two_score == pytest.approx(0.5 * (s2_now + s2_prev))
    assert scene.stage_one["ego_progress"] == pytest.approx(0.75)
    assert scene.stage_two["no_at_fault_collisions"] == pytest.approx(0.5 * (0.75 + 1.0))
    assert math.isnan(scene.stage_two["two_frame_extended_comfort"])

    rows = report_rows([scene])
    assert list(rows[0])[: len(REPORT_COLUMNS)] == list(REPORT_COLUMNS)
    assert list(rows[0])[len(REPORT_COLUMNS) :] == ["scenario", "seed", "agent", "error", "time_s"]
    assert "no_at_fault_collisions_stage_one" in rows[0] and "two_frame_extended_comfort_stage_two" in rows[0]
    assert [r["token"] for r in rows[1:]] == [STAGE_ONE_TOKEN, STAGE_TWO_TOKEN, COMBINED_TOKEN]


def test_report_invalid_scene_counts_zero():
    good = epdms_scene("a", sub(), sub(), [stage_two()], [stage_two()])
    bad = invalid_scene("b", "agent raised ValueError")
    rows = report_rows([good, bad])
    assert rows[1]["valid"] is False and rows[1]["score"] == 0.0 and rows[1]["error"] == "agent raised ValueError"
    summary = {r["token"]: r for r in rows[2:]}
    assert summary[COMBINED_TOKEN]["score"] == pytest.approx(0.5)
    assert summary[STAGE_ONE_TOKEN]["score"] == pytest.approx(0.5)
    assert summary[STAGE_TWO_TOKEN]["score"] == pytest.approx(0.5)
    # sub-metric columns: means over valid scenes
    assert summary[COMBINED_TOKEN]["ego_progress_stage_one"] == 1.0


def test_report_summary_means_over_scenes():
    a = epdms_scene("a", sub(ego_progress=0.0), sub(ego_progress=0.0), [stage_two()], [stage_two()])
    b = epdms_scene("b", sub(), sub(), [stage_two(lane_keeping=0.0)], [stage_two(lane_keeping=0.0)])
    rows = report_rows([a, b])
    combined = rows[-1]
    assert combined["ego_progress_stage_one"] == pytest.approx(0.5)
    assert combined["lane_keeping_stage_two"] == pytest.approx(0.5)
    assert combined["score"] == pytest.approx(0.5 * (a.score + b.score))


def test_scene_without_stage_two_uses_stage_one():
    scene = epdms_scene("x", sub(ego_progress=0.0), sub())
    assert scene.score == pytest.approx(0.5 * (11 / 16 + 1.0))
    assert math.isnan(scene.stage_two_score)
    rows = report_rows([scene])
    assert math.isnan(rows[-2]["score"])  # no scene has a stage two


def test_stage_two_needs_both_halves():
    with pytest.raises(ValueError):
        epdms_scene("x", sub(), sub(), [stage_two()], [])


def test_closed_loop_weight_one():
    scene = epdms_scene("x", sub(), sub(), [stage_two(ego_progress=0.5)], [stage_two()], [1.0], [1.0])
    assert scene.score == pytest.approx(0.5 * ((2.5 + 9) / 14 + 1.0))


def test_weight_anchor_planned_or_simulated():
    from metric_helpers import T, const_ego, straight_map
    from simdrive.metrics import FrameInputs, Objects, weight_anchor

    frame = FrameInputs(
        ego=const_ego(10.0), objects=Objects.empty(T), map=straight_map(), planned_final_pose=[39.0, 0.5, 0.0]
    )
    assert weight_anchor(frame).tolist() == [39.0, 0.5, 0.0]
    assert np.allclose(weight_anchor(frame, "simulated"), [40.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        weight_anchor(frame.with_ego(frame.ego))  # no planned pose
