"""Perception metrics: nuScenes detection AP, MapTR Chamfer AP and segmentation IoU, on hand-built frames."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from simdrive.agents.diffvla.perception_metrics import (
    chamfer_ap,
    chamfer_distance,
    detection_ap,
    resample_polyline,
    segmentation_iou,
)

THRESHOLDS = (0.5, 1.0, 2.0, 4.0)
# One truth, FP ranked above the TP: precision 0.5 at every recall point above 0.1 -> (0.5 - 0.1) / 0.9.
FP_FIRST_AP = 4 / 9
# Two truths, ranks TP, FP, TP: the monotone precision is 1 up to recall 0.5 (points 0.11..0.50: 40 of them) and
# 2/3 beyond (0.51..1.00: 50 of them) -> (40 * 0.9 + 50 * (2/3 - 0.1)) / 90 / 0.9 = 193 / 243.
TP_FP_TP_AP = 193 / 243


def truth(x, y, heading=0.0, vx=0.0, vy=0.0):
    return [x, y, heading, vx, vy]


def pred(x, y, score, heading=0.0, vx=0.0, vy=0.0):
    return [x, y, heading, vx, vy, score]


def frames(rows, width):
    return [np.array(r, dtype=float).reshape(-1, width) for r in rows]


# ---- detection ----


def test_perfect_predictions():
    gts = frames([[truth(5, 1, 0.3, 2, 0), truth(-3, 4, -1.0)], [truth(10, -2, 3.0, 0, 1)]], 5)
    preds = [np.hstack([g, np.full((len(g), 1), 0.9)]) for g in gts]
    result = detection_ap(preds, gts)
    assert result["ap"] == {t: pytest.approx(1.0) for t in THRESHOLDS}
    assert result["map"] == pytest.approx(1.0)
    assert result["ate"] == result["aoe"] == result["ave"] == 0.0
    assert result["precision_at_0.5"] == result["recall_at_0.5"] == 1.0
    assert (result["truths"], result["predictions"]) == (3, 3)


def test_offset_prediction_matches_only_at_wide_thresholds():
    result = detection_ap(frames([[pred(11.5, 2, 0.8)]], 6), frames([[truth(10, 2)]], 5))
    assert result["ap"] == {0.5: 0.0, 1.0: 0.0, 2.0: pytest.approx(1.0), 4.0: pytest.approx(1.0)}
    assert result["map"] == pytest.approx(0.5)
    assert result["ate"] == pytest.approx(1.5)


def test_true_positive_errors():
    # 0.3, 0.4 off -> 0.5 m; headings 3.1 and -3.1 are 2 pi - 6.2 apart across the wrap; velocity (1, -1) off.
    result = detection_ap(frames([[pred(0.3, 0.4, 0.9, 3.1, 3, 1)]], 6), frames([[truth(0, 0, -3.1, 2, 2)]], 5))
    assert result["ate"] == pytest.approx(0.5)
    assert result["aoe"] == pytest.approx(2 * math.pi - 6.2)
    assert result["ave"] == pytest.approx(math.sqrt(2))


def test_false_positive_ranked_first_lowers_ap():
    gts = frames([[truth(0, 0)]], 5)
    fp_first = detection_ap(frames([[pred(0, 0, 0.8), pred(20, 0, 0.9)]], 6), gts)
    tp_first = detection_ap(frames([[pred(0, 0, 0.9), pred(20, 0, 0.8)]], 6), gts)
    assert fp_first["map"] == pytest.approx(FP_FIRST_AP)
    assert tp_first["map"] == pytest.approx(1.0)  # a FP after full recall costs nothing
    assert fp_first["precision_at_0.5"] == tp_first["precision_at_0.5"] == 0.5


def test_fp_between_tps_hand_computed():
    gts = frames([[truth(0, 0), truth(10, 0)]], 5)
    result = detection_ap(frames([[pred(0, 0, 0.9), pred(30, 0, 0.8), pred(10, 0, 0.7)]], 6), gts)
    assert result["map"] == pytest.approx(TP_FP_TP_AP)


def test_score_ties_break_by_frame_then_row():
    # Same score in two frames: the earlier frame's prediction ranks first.
    fp_frame_first = detection_ap(frames([[pred(20, 0, 0.5)], [pred(0, 0, 0.5)]], 6), frames([[], [truth(0, 0)]], 5))
    tp_frame_first = detection_ap(frames([[pred(0, 0, 0.5)], [pred(20, 0, 0.5)]], 6), frames([[truth(0, 0)], []], 5))
    assert fp_frame_first["map"] == pytest.approx(FP_FIRST_AP)
    assert tp_frame_first["map"] == pytest.approx(1.0)


def test_no_cross_frame_matches():
    gts = frames([[truth(0, 0)], [truth(10, 0)]], 5)
    swapped = frames([[pred(10, 0, 0.9)], [pred(0, 0, 0.9)]], 6)
    result = detection_ap(swapped, gts)
    assert result["map"] == 0.0 and math.isnan(result["ate"])
    assert detection_ap(frames([[], [pred(0, 0, 0.9)]], 6), frames([[truth(0, 0)], []], 5))["map"] == 0.0


def test_duplicate_detection_is_false_positive():
    gts = frames([[truth(0, 0), truth(10, 0)]], 5)
    result = detection_ap(frames([[pred(0, 0, 0.9), pred(0.1, 0, 0.8), pred(10, 0, 0.7)]], 6), gts)
    assert result["map"] == pytest.approx(TP_FP_TP_AP)
    assert result["precision_at_0.5"] == pytest.approx(2 / 3)


def test_confident_subset_precision_and_recall():
    gts = frames([[truth(0, 0), truth(10, 0)]], 5)
    result = detection_ap(frames([[pred(0, 0, 0.9), pred(30, 0, 0.6), pred(10, 0, 0.3)]], 6), gts)
    assert result["precision_at_0.5"] == pytest.approx(0.5)
    assert result["recall_at_0.5"] == pytest.approx(0.5)


def test_empty_predictions_give_zero_ap():
    result = detection_ap([np.zeros((0, 6)), np.zeros((0, 6))], frames([[truth(0, 0)], []], 5))
    assert result["ap"] == {t: 0.0 for t in THRESHOLDS}
    assert result["map"] == 0.0 and result["recall_at_0.5"] == 0.0 and result["predictions"] == 0
    assert math.isnan(result["ate"]) and math.isnan(result["aoe"]) and math.isnan(result["precision_at_0.5"])


def test_no_truths_raises():
    with pytest.raises(ValueError, match="truth"):
        detection_ap(frames([[pred(0, 0, 0.9)]], 6), [np.zeros((0, 5))])


def test_frame_count_mismatch_raises():
    with pytest.raises(ValueError, match="frames"):
        detection_ap(frames([[pred(0, 0, 0.9)]], 6), frames([[truth(0, 0)], []], 5))


@st.composite
def detection_sets(draw):
    """1-3 frames of up to 4 truths and 5 predictions near each other, with distinct scores; >= 1 truth."""
    coord = st.floats(-4, 4, allow_nan=False, width=32)
    n_frames = draw(st.integers(1, 3))
    gts = [[truth(draw(coord), draw(coord), draw(coord)) for _ in range(draw(st.integers(0, 4)))]
           for _ in range(n_frames)]
    if not any(gts):
        gts[0].append(truth(draw(coord), draw(coord)))
    counts = [draw(st.integers(0, 5)) for _ in range(n_frames)]
    scores = iter(draw(st.lists(st.integers(1, 10_000), min_size=sum(counts), max_size=sum(counts), unique=True)))
    preds = [[pred(draw(coord), draw(coord), next(scores) / 10_000, draw(coord)) for _ in range(k)] for k in counts]
    return frames(preds, 6), frames(gts, 5)


def assert_same(a, b):
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], dict):
            assert_same(a[key], b[key])
        else:
            assert a[key] == pytest.approx(b[key], nan_ok=True)


@given(detection_sets(), st.lists(st.floats(0.05, 6), min_size=2, max_size=5, unique=True))
def test_ap_bounded_and_monotone_in_threshold(data, thresholds):
    preds, gts = data
    ap = detection_ap(preds, gts, thresholds=tuple(sorted(thresholds)))["ap"]
    values = list(ap.values())
    assert all(0.0 <= v <= 1.0 for v in values)
    assert all(later >= earlier - 1e-12 for earlier, later in zip(values, values[1:], strict=False))


@given(detection_sets(), st.integers(0, 2))
def test_lowest_far_false_positive_never_raises_ap(data, frame):
    preds, gts = data
    frame = frame % len(preds)
    lowest = min((p[:, 5].min() for p in preds if len(p)), default=1.0)
    extended = [p.copy() for p in preds]
    extended[frame] = np.vstack([extended[frame], pred(1000, 1000, lowest / 2)])
    before, after = detection_ap(preds, gts)["ap"], detection_ap(extended, gts)["ap"]
    assert all(after[t] <= before[t] + 1e-12 for t in THRESHOLDS)


@given(detection_sets(), st.integers(0, 2**32 - 1))
def test_row_order_within_frame_is_irrelevant(data, seed):
    preds, gts = data
    rng = np.random.default_rng(seed)
    shuffled = [p[rng.permutation(len(p))] for p in preds]
    assert_same(detection_ap(preds, gts), detection_ap(shuffled, gts))


# ---- map elements (Chamfer) ----

CLASSES = {0: "divider", 1: "boundary"}
LINE = np.array([[0.0, 0.0], [10.0, 0.0]])


def test_resample_keeps_ends_and_equal_spacing():
    points = resample_polyline(LINE, 20)
    assert points.shape == (20, 2)
    np.testing.assert_allclose(points[[0, -1]], LINE)
    np.testing.assert_allclose(np.linalg.norm(np.diff(points, axis=0), axis=1), 10 / 19)
    bent = resample_polyline([[0, 0], [3, 0], [3, 4]], 8)  # arc length 7 -> 1 m apart, corner at point 3
    np.testing.assert_allclose(np.linalg.norm(np.diff(bent, axis=0), axis=1), 1.0)
    np.testing.assert_allclose(bent[3], [3, 0])


def test_identical_polylines():
    truths = [(np.stack([LINE, LINE + [0, 5]]), np.array([0, 1]))]
    preds = [(np.stack([LINE, LINE + [0, 5]]), np.array([0, 1]), np.array([0.9, 0.8]))]
    result = chamfer_ap(preds, truths, CLASSES)
    assert result["ap"] == {name: {t: pytest.approx(1.0) for t in (0.5, 1.0, 1.5)} for name in CLASSES.values()}
    assert result["map"] == pytest.approx(1.0)
    assert result["chamfer_tp"] == pytest.approx(0.0, abs=1e-12)


def test_sideways_shift_and_reversal():
    shifted = np.linspace([0.0, 0.7], [10.0, 0.7], 5)  # 5 points against the truth's 2: resampling aligns them
    assert chamfer_distance(resample_polyline(shifted)[None], resample_polyline(LINE)[None])[0, 0] == pytest.approx(0.7)
    for line in (shifted, shifted[::-1]):
        result = chamfer_ap([(line[None], [0], [0.9])], [(LINE[None], [0])], [0])
        assert result["ap"][0] == {0.5: 0.0, 1.0: pytest.approx(1.0), 1.5: pytest.approx(1.0)}
        assert result["chamfer_tp"] == pytest.approx(0.7)
    assert chamfer_ap([(LINE[None, ::-1], [0], [0.9])], [(LINE[None], [0])], [0])["chamfer_tp"] == pytest.approx(0)


def test_class_mismatch_never_matches():
    result = chamfer_ap([(LINE[None], [1], [0.9])], [(LINE[None], [0])], CLASSES)
    assert result["ap"]["divider"] == {0.5: 0.0, 1.0: 0.0, 1.5: 0.0}
    assert all(math.isnan(v) for v in result["ap"]["boundary"].values())  # no boundary truths: left out
    assert result["map"] == 0.0 and math.isnan(result["chamfer_tp"])


def test_chamfer_greedy_by_score_and_frames():
    # Frame 0: a far FP outranks the TP; frame 1: an empty frame with one stray prediction (another FP).
    preds = [(np.stack([LINE + [0, 20], LINE]), [0, 0], [0.9, 0.8]), (LINE[None], [0], [0.1])]
    truths = [(LINE[None], [0]), (np.zeros((0, 2, 2)), [])]
    assert chamfer_ap(preds, truths, [0])["map"] == pytest.approx(FP_FIRST_AP)


# ---- segmentation ----


def test_iou_hand_built():
    predicted = np.array([[[[1, 1, 0]], [[0, 0, 0]]]])  # (1, 2, 1, 3)
    truth_mask = np.array([[[[1, 1, 1]], [[0, 0, 0]]]], dtype=bool)
    result = segmentation_iou(predicted, truth_mask, names=["drivable", "crossing"])
    assert result["drivable"] == pytest.approx(2 / 3)
    assert math.isnan(result["crossing"])
    assert result["mean"] == pytest.approx(2 / 3)


def test_iou_sums_over_frames():
    # Frame 0: 1 of 1 cell; frame 1: 0 of 2 -> 1 / 3 overall (not the 0.5 of averaging per frame).
    predicted = np.array([[[[1, 0]]], [[[1, 0]]]], dtype=bool)
    truth_mask = np.array([[[[1, 0]]], [[[0, 1]]]], dtype=bool)
    assert segmentation_iou(predicted, truth_mask) == {0: pytest.approx(1 / 3), "mean": pytest.approx(1 / 3)}


def test_iou_rejects_probabilities():
    with pytest.raises(ValueError, match="threshold"):
        segmentation_iou(np.full((1, 1, 2, 2), 0.7), np.ones((1, 1, 2, 2)))
