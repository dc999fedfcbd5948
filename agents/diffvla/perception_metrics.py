"""Perception metrics over a held-out set of frames: nuScenes detection AP, MapTR's Chamfer AP, segmentation IoU.

Coordinates are metres in the ego frame (x forward, y left), headings radians. Every function takes one entry per
frame; a prediction can only ever match a truth of its own frame.
"""

from __future__ import annotations

import numpy as np

_RECALL_POINTS = np.linspace(0.0, 1.0, 101)
_EPS = 1e-9  # absorbs float noise when comparing recalls with the 101 sample points


def _score_order(scores: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame, row, score) of every prediction, by descending score; ties keep frame, then row order (stable)."""
    counts = np.array([len(s) for s in scores], dtype=int)
    frame = np.repeat(np.arange(len(scores)), counts)
    row = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    score = np.concatenate([np.zeros(0)] + list(scores))
    order = np.argsort(-score, kind="stable")
    return frame[order], row[order], score[order]


def _greedy_match(dists: list[np.ndarray], frame: np.ndarray, row: np.ndarray, threshold: float) -> np.ndarray:
    """Truth column matched by each prediction (in score order), -1 for a false positive.

    As nuScenes: a prediction looks at the nearest truth of its frame not yet taken, and takes it if it is closer
    than `threshold` (strictly); a farther nearest truth makes it a false positive that takes nothing.
    """
    taken = [np.zeros(d.shape[1], dtype=bool) for d in dists]
    match = np.full(len(frame), -1)
    for i, (f, k) in enumerate(zip(frame, row, strict=True)):
        d = np.where(taken[f], np.inf, dists[f][k])
        if d.size and d.min() < threshold:
            match[i] = int(np.argmin(d))
            taken[f][match[i]] = True
    return match


def _average_precision(tp: np.ndarray, n_truths: int, min_recall: float, min_precision: float) -> float:
    """nuScenes AP of a score-sorted TP flag list: monotone precision at 101 recall points above min_recall."""
    if n_truths == 0:
        return float("nan")
    if tp.size == 0:
        return 0.0
    hits = np.cumsum(tp)
    precision = hits / np.arange(1, tp.size + 1)
    recall = hits / n_truths
    envelope = np.maximum.accumulate(precision[::-1])[::-1]  # best precision at any recall >= this one
    points = _RECALL_POINTS[_RECALL_POINTS > min_recall + _EPS]
    first = np.searchsorted(recall, points - _EPS)  # first rank reaching each recall point
    sampled = np.where(first < tp.size, envelope[np.minimum(first, tp.size - 1)], 0.0)
    ap = np.clip(sampled - min_precision, 0.0, None).mean() / (1.0 - min_precision)
    return float(min(ap, 1.0))  # (1 - 0.1) / (1 - 0.1) can round to just above 1


def _mean(values) -> float:
    values = np.asarray(values, dtype=float)
    return float(values.mean()) if values.size else float("nan")


def detection_ap(predictions, truths, thresholds=(0.5, 1.0, 2.0, 4.0), min_recall=0.1, min_precision=0.1) -> dict:
    """nuScenes detection AP by centre distance, plus the true-positive errors at 2 m.

    predictions: per frame (K, 6) x, y, heading, vx, vy, score; truths: per frame (G, 5) x, y, heading, vx, vy.
    Returns ap {threshold: AP}, map, ate [m], aoe [rad, in [0, pi]], ave [m/s], precision_at_0.5 and
    recall_at_0.5 (predictions scoring >= 0.5, at 2 m), truths, predictions. TP errors are nan without a TP.
    """
    preds = [np.asarray(p, dtype=float).reshape(-1, 6) for p in predictions]
    gts = [np.asarray(g, dtype=float).reshape(-1, 5) for g in truths]
    if len(preds) != len(gts):
        raise ValueError(f"{len(preds)} prediction frames but {len(gts)} truth frames")
    n_truths, n_preds = sum(len(g) for g in gts), sum(len(p) for p in preds)
    if n_truths == 0:
        raise ValueError("detection_ap needs at least one truth: AP is undefined without truths")
    dists = [np.linalg.norm(p[:, None, :2] - g[None, :, :2], axis=-1) for p, g in zip(preds, gts, strict=True)]
    frame, row, score = _score_order([p[:, 5] for p in preds])
    matches = {float(t): _greedy_match(dists, frame, row, t) for t in {*map(float, thresholds), 2.0}}
    ap = {t: _average_precision(matches[float(t)] >= 0, n_truths, min_recall, min_precision) for t in thresholds}

    match = matches[2.0]
    tp = match >= 0
    pred = np.array([preds[f][k] for f, k in zip(frame[tp], row[tp], strict=True)]).reshape(-1, 6)
    gt = np.array([gts[f][g] for f, g in zip(frame[tp], match[tp], strict=True)]).reshape(-1, 5)
    heading_error = np.abs((pred[:, 2] - gt[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    # Sorted by score, so the confident predictions are a prefix and their matches do not depend on the rest.
    confident = score >= 0.5
    n_confident, tp_confident = int(confident.sum()), int(tp[confident].sum())
    return {
        "ap": ap,
        "map": _mean(list(ap.values())),
        "ate": _mean(np.linalg.norm(pred[:, :2] - gt[:, :2], axis=1)),
        "aoe": _mean(heading_error),
        "ave": _mean(np.linalg.norm(pred[:, 3:5] - gt[:, 3:5], axis=1)),
        "precision_at_0.5": tp_confident / n_confident if n_confident else float("nan"),
        "recall_at_0.5": tp_confident / n_truths,
        "truths": n_truths,
        "predictions": n_preds,
    }


def resample_polyline(points, n: int = 20) -> np.ndarray:
    """(P, 2) polyline -> (n, 2) points equally spaced by arc length, keeping both ends (linear interpolation)."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(points) == 0:
        raise ValueError("cannot resample an empty polyline")
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    at = np.linspace(0.0, arc[-1], n)
    return np.stack([np.interp(at, arc, points[:, 0]), np.interp(at, arc, points[:, 1])], axis=1)


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Symmetric Chamfer distance between polyline sets a (K, n, 2) and b (G, m, 2) -> (K, G).

    Mean of (A's points' average distance to the nearest point of B) and the same from B to A; ignores direction.
    """
    d = np.linalg.norm(a[:, None, :, None, :] - b[None, :, None, :, :], axis=-1)  # (K, G, n, m)
    return 0.5 * (d.min(axis=3).mean(axis=2) + d.min(axis=2).mean(axis=2))


def chamfer_ap(predictions, truths, classes, thresholds=(0.5, 1.0, 1.5), n_points=20, min_recall=0.1,
               min_precision=0.1) -> dict:
    """MapTR's map-element AP: greedy by-score matching of same-class polylines by Chamfer distance [m].

    predictions: per frame (points (K, P, 2), class_ids (K,), scores (K,)); truths: per frame (points (G, Q, 2),
    class_ids (G,)). classes: ids, or {id: name} to key the result by name. Returns ap {class: {threshold: AP}}
    (nan for a class without truths), map (over classes with truths and thresholds) and chamfer_tp (mean Chamfer
    distance of the true positives at the largest threshold).
    """
    if len(predictions) != len(truths):
        raise ValueError(f"{len(predictions)} prediction frames but {len(truths)} truth frames")
    names = dict(classes) if isinstance(classes, dict) else {c: c for c in classes}

    def polylines(points):  # both sides resampled alike, so P and Q may differ
        return np.array([resample_polyline(line, n_points) for line in points]).reshape(-1, n_points, 2)

    preds = [(polylines(p), np.asarray(c, dtype=int).reshape(-1), np.asarray(s, dtype=float).reshape(-1))
             for p, c, s in predictions]
    gts = [(polylines(p), np.asarray(c, dtype=int).reshape(-1)) for p, c in truths]
    dists = [chamfer_distance(p[0], g[0]) for p, g in zip(preds, gts, strict=True)]

    ap, tp_dists = {}, []
    for cid, name in names.items():
        rows = [p[1] == cid for p in preds]
        cols = [g[1] == cid for g in gts]
        sub = [d[r][:, c] for d, r, c in zip(dists, rows, cols, strict=True)]
        n_truths = int(sum(c.sum() for c in cols))
        frame, row, _ = _score_order([p[2][r] for p, r in zip(preds, rows, strict=True)])
        ap[name] = {}
        for t in thresholds:
            match = _greedy_match(sub, frame, row, t)
            ap[name][t] = _average_precision(match >= 0, n_truths, min_recall, min_precision)
            if t == max(thresholds):
                tp = match >= 0
                tp_dists += [sub[f][k, g] for f, k, g in zip(frame[tp], row[tp], match[tp], strict=True)]
    scored = [v for per_class in ap.values() for v in per_class.values() if not np.isnan(v)]
    return {"ap": ap, "map": _mean(scored), "chamfer_tp": _mean(tp_dists)}


def segmentation_iou(predicted, truth, names=None) -> dict:
    """Per-class IoU of thresholded masks (N, C, H, W), summed over all frames before dividing.

    Returns {name or class index: IoU (nan where the union is empty), "mean": mean over the non-nan classes}.
    """
    predicted, truth = np.asarray(predicted), np.asarray(truth)
    if predicted.shape != truth.shape or predicted.ndim != 4:
        raise ValueError(f"masks must both be (N, C, H, W), got {predicted.shape} and {truth.shape}")
    for mask in (predicted, truth):  # probabilities would be silently misread as masks
        if mask.dtype != bool and not np.isin(mask, (0, 1)).all():
            raise ValueError("masks must be boolean or {0, 1}: threshold the predictions first")
    predicted, truth = predicted.astype(bool), truth.astype(bool)
    intersection = (predicted & truth).sum(axis=(0, 2, 3))
    union = (predicted | truth).sum(axis=(0, 2, 3))
    iou = np.where(union > 0, intersection / np.maximum(union, 1), np.nan)
    keys = list(names) if names is not None else list(range(iou.size))
    if len(keys) != iou.size:
        raise ValueError(f"{len(keys)} names for {iou.size} classes")
    result = {k: float(v) for k, v in zip(keys, iou, strict=True)}
    result["mean"] = _mean(iou[~np.isnan(iou)])
    return result
