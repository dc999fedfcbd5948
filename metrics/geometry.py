"""Vectorised geometry helpers (numpy) shared by the metrics."""

from __future__ import annotations

import numpy as np
import shapely


def convex_intersect(a: np.ndarray, b: np.ndarray, tolerance: float = 0.0) -> np.ndarray:
    """Whether parallelograms a (..., 4, 2) and b (..., 4, 2) intersect (touching counts), within ``tolerance``
    (a projection gap up to it still counts as touching, scaled by the axis length).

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
    slack = tolerance * np.hypot(ex, ey)  # (..., 4 axes): the projections are scaled by the edge length
    separated = (pa.max(axis=-1) + slack < pb.min(axis=-1)) | (pb.max(axis=-1) + slack < pa.min(axis=-1))
    return ~separated.any(axis=-1)


def candidate_pairs(
    center_a: np.ndarray, radius_a: np.ndarray, center_b: np.ndarray, radius_b: np.ndarray
) -> np.ndarray:
    """Bounding-circle prefilter: where the circles (centre, radius) of a and b overlap (broadcast).

    Conservative: the reach is widened by a relative 1e-9 and 1 um, so that boxes which touch exactly (their
    corners computed with rounding) are never dropped here; the exact test comes after."""
    d = center_a - center_b
    reach = (radius_a + radius_b) * (1.0 + 1e-9) + 1e-6
    return d[..., 0] ** 2 + d[..., 1] ** 2 <= reach * reach


def boxes_intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether the boxes with corners a (..., 4, 2) and b (..., 4, 2) intersect, touching included: GEOS's exact
    predicate on the polygons NAVSIM builds (the corners in order, the ring closed), as its occupancy-map query
    (``STRtree.query(..., predicate="intersects")``) decides. The separating-axis test ``convex_intersect`` cuts
    the pairs first, with a tolerance, so that only near or real contacts reach GEOS."""
    a, b = np.broadcast_arrays(a, b)
    near = convex_intersect(a, b, tolerance=1e-6)
    out = np.zeros(a.shape[:-2], dtype=bool)
    if near.any():
        out[near] = shapely.intersects(shapely.polygons(a[near]), shapely.polygons(b[near]))
    return out


def segment_intersects_box(p: np.ndarray, q: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Whether the segments p -> q (..., 2) intersect the boxes (..., 4, 2) (GEOS, touching included)."""
    return shapely.intersects(shapely.linestrings(np.stack([p, q], axis=-2)), shapely.polygons(box))


def box_centroids(corners: np.ndarray) -> np.ndarray:
    """(..., 2) centroids of the box polygons (GEOS), the point NAVSIM takes for an object's position in NC and
    TTC (``polygon.centroid``), which may differ from the box centre in the last bits."""
    centroids = shapely.centroid(shapely.polygons(corners))
    return shapely.get_coordinates(centroids).reshape(*corners.shape[:-2], 2)


def relative_angle(origin_xy: np.ndarray, heading: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """(K,) angle [rad] between the heading and the direction origin -> target, as nuPlan's
    ``get_agent_relative_angle`` computes it: arccos of the heading vector dotted with the unit direction.

    Each pair is computed with the same numpy calls on 2-vectors (``np.dot``, ``np.linalg.norm``), whose rounding
    a vectorised form would not reproduce: a dot product that rounds above 1 gives NaN (the target on the heading
    line of a rotated road), as does a target at the origin; NaN is neither ahead nor behind. Called for the few
    (step, object) pairs that collide, so the loop costs little."""
    out = np.empty(len(heading))
    with np.errstate(invalid="ignore", divide="ignore"):
        for k, ((ox, oy), h, (tx, ty)) in enumerate(zip(origin_xy.tolist(), heading.tolist(), target_xy.tolist(),
                                                          strict=True)):
            direction = np.array([tx - ox, ty - oy])
            unit_heading = np.array([np.cos(h), np.sin(h)])
            out[k] = float(np.arccos(np.dot(unit_heading, direction / np.linalg.norm(direction))))
    return out


AHEAD_RAD = float(np.deg2rad(30.0))  # nuPlan's is_agent_ahead / is_agent_behind compare radians with these
BEHIND_RAD = float(np.deg2rad(150.0))
