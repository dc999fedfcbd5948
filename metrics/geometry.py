"""Vectorised geometry helpers (numpy) shared by the metrics."""

from __future__ import annotations

import numpy as np


def convex_intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether convex quadrilaterals a (..., 4, 2) and b (..., 4, 2) intersect (touching counts).

    Separating-axis test over the edge normals of both shapes, broadcast over leading axes. A
    degenerate quadrilateral (a segment given as [p, q, q, p]) works too: its zero-length edges give
    zero axes, which never separate. Equivalent to shapely's ``intersects`` for convex polygons.
    """
    a, b = np.broadcast_arrays(a, b)
    both = np.concatenate([a, b], axis=-2)  # (..., 8, 2)
    edges = np.concatenate([a[..., [1, 2, 3, 0], :] - a, b[..., [1, 2, 3, 0], :] - b], axis=-2)
    # projections of every vertex (8) on every edge normal (8): (..., axis, vertex)
    proj = both[..., None, :, 1] * edges[..., :, None, 0] - both[..., None, :, 0] * edges[..., :, None, 1]
    pa, pb = proj[..., :4], proj[..., 4:]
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
