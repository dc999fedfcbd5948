"""Vectorised geometry helpers (numpy) shared by the metrics."""

from __future__ import annotations

import numpy as np


def convex_intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether parallelograms a (..., 4, 2) and b (..., 4, 2) intersect (touching counts).

    Separating-axis test on the normals of the first two edges of each shape (enough for
    parallelograms: boxes, and segments given as [p, q, q, p], whose zero edge gives a zero axis that
    never separates). Equivalent to shapely's ``intersects`` for these shapes; broadcast over the
    leading axes.
    """
    if a.shape != b.shape:
        a, b = np.broadcast_arrays(a, b)
    ax, ay = a[..., 0], a[..., 1]  # (..., 4)
    bx, by = b[..., 0], b[..., 1]
    # edge vectors 0->1 and 1->2 of both shapes; normal of (ex, ey) is (-ey, ex)
    ex = np.stack(
        [ax[..., 1] - ax[..., 0], ax[..., 2] - ax[..., 1], bx[..., 1] - bx[..., 0], bx[..., 2] - bx[..., 1]], -1
    )
    ey = np.stack(
        [ay[..., 1] - ay[..., 0], ay[..., 2] - ay[..., 1], by[..., 1] - by[..., 0], by[..., 2] - by[..., 1]], -1
    )
    pa = ay[..., None, :] * ex[..., :, None] - ax[..., None, :] * ey[..., :, None]  # (..., 4 axes, 4 vertices)
    pb = by[..., None, :] * ex[..., :, None] - bx[..., None, :] * ey[..., :, None]
    separated = (pa.max(axis=-1) < pb.min(axis=-1)) | (pb.max(axis=-1) < pa.min(axis=-1))
    return ~separated.any(axis=-1)


def candidate_pairs(
    center_a: np.ndarray, radius_a: np.ndarray, center_b: np.ndarray, radius_b: np.ndarray
) -> np.ndarray:
    """Bounding-circle prefilter: where the circles (centre, radius) of a and b overlap (broadcast)."""
    d = center_a - center_b
    reach = radius_a + radius_b
    return d[..., 0] ** 2 + d[..., 1] ** 2 <= reach * reach


def relative_bearing_deg(origin_xy: np.ndarray, heading: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """Unsigned angle [deg, 0..180] between the heading and the direction origin -> target.

    NaN where target and origin coincide (nuPlan's arccos of a normalised zero vector), so that such
    a target is neither ahead nor behind.
    """
    d = target_xy - origin_xy
    c, s = np.cos(heading), np.sin(heading)
    dot = d[..., 0] * c + d[..., 1] * s
    cross = c * d[..., 1] - s * d[..., 0]
    angle = np.degrees(np.arctan2(np.abs(cross), dot))
    return np.where(np.hypot(d[..., 0], d[..., 1]) > 1e-12, angle, np.nan)
