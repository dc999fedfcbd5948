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
    edges = np.concatenate([np.roll(a, -1, axis=-2) - a, np.roll(b, -1, axis=-2) - b], axis=-2)
    axes = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)  # (..., 8, 2)
    pa = np.einsum("...ak,...pk->...ap", axes, a)  # (..., 8, 4)
    pb = np.einsum("...ak,...pk->...ap", axes, b)
    separated = (pa.max(axis=-1) < pb.min(axis=-1)) | (pb.max(axis=-1) < pa.min(axis=-1))
    return ~separated.any(axis=-1)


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
