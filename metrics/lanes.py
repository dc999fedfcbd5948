"""LK (lane_keeping): the ego centre must not stray from the reference centerline for 2 s."""

from __future__ import annotations

import numpy as np
import shapely

from .context import FrameContext, register

LK_DEVIATION_M = 0.5
LK_HORIZON_S = 2.0
LK_WINDOW_STEPS = 20  # 2.0 s at 10 Hz; other step lengths: lk_window_steps
EXACT_WITHIN_M = 10.0  # centerline_deviation is exact up to this distance, and at least this beyond it


def lk_window_steps(dt: float) -> int:
    """NAVSIM's consecutive steps for an LK failure, ``ceil(lane_keeping_horizon_window / interval_length)``."""
    return int(np.ceil(LK_HORIZON_S / dt))


def centerline_deviation(ctx: FrameContext) -> np.ndarray:
    """(T,) distance of the box centre to the reference centerline (``map.route_centerline``) [m]; a distance of
    ``EXACT_WITHIN_M`` or more may be reported as any value from that up (inf included), which no threshold below
    it can tell apart.

    NAVSIM measures to its single PDM centerline, the route's lane chain from the ego's starting lane
    (the line EP measures progress on), not to the nearest lane: a lane change leaves it. Only the route's
    segments near the centres' bounding box grown by ``EXACT_WITHIN_M`` are measured: a kilometre-long route
    otherwise costs each point a pass over all its vertices (8x the time, PDM-Closed's largest cost). Cached on the
    context (the forensics read the same distances)."""
    cached = ctx.__dict__.get("_centerline_deviation")
    if cached is None:
        cached = ctx.__dict__["_centerline_deviation"] = _centerline_deviation(ctx)
    return cached


def _centerline_deviation(ctx: FrameContext) -> np.ndarray:
    centers = ctx.ego_center
    low, high = centers.min(axis=0) - EXACT_WITHIN_M, centers.max(axis=0) + EXACT_WITHIN_M
    near = _segments_near(ctx.inputs.map.geometry, low, high)
    if near is None:
        return np.full(len(centers), np.inf)
    return shapely.distance(near, shapely.points(centers))


def _route_segments(geometry: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(a, b, low, high), each (S, 2): the route's segments a -> b and their bounding boxes, computed once per map
    (kept in its geometry cache: the frames of a scene measure against the same route)."""
    segments = geometry.get("_route_segments")
    if segments is None:
        xy = shapely.get_coordinates(geometry["route"])
        a, b = xy[:-1], xy[1:]
        segments = geometry["_route_segments"] = (a, b, np.minimum(a, b), np.maximum(a, b))
    return segments


def _segments_near(geometry: dict, low: np.ndarray, high: np.ndarray) -> shapely.MultiLineString | None:
    """The route's whole segments whose bounding boxes meet the box [low, high], or None. Whole segments, not a
    clip: the distance to a cut segment would round differently from NAVSIM's distance to the full line."""
    a, b, segment_low, segment_high = _route_segments(geometry)
    meets = np.all((segment_low <= high) & (segment_high >= low), axis=-1)
    if not meets.any():
        return None
    if meets.all():
        return geometry["route"]
    return shapely.multilinestrings(shapely.linestrings(np.stack([a[meets], b[meets]], axis=1)))


def deviation_runs(ctx: FrameContext) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(counted, starts, ends): the steps LK counts (not in an intersection) and the runs of consecutive
    deviations > 0.5 m among them, as [start, end) indices into ``counted`` (intersection steps are skipped:
    neither counted nor resetting a run)."""
    counted = np.flatnonzero(~ctx.center_areas[1])
    deviating = centerline_deviation(ctx)[counted] > LK_DEVIATION_M
    padded = np.concatenate([[False], deviating, [False]]).astype(np.int8)
    edges = np.diff(padded)
    return counted, np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]


def longest_deviation_run(ctx: FrameContext) -> int:
    """Longest run of consecutive steps with deviation > 0.5 m (``deviation_runs``)."""
    _, starts, ends = deviation_runs(ctx)
    return int((ends - starts).max()) if len(starts) else 0


@register("lane_keeping")
def lane_keeping(ctx: FrameContext) -> float:
    """LK in {0, 1}: 0 if the centre is > 0.5 m from the reference centerline for >= 20 consecutive
    (non-intersection) steps (2 s at 10 Hz: ceil(2.0 / dt) steps). No lane-change exception."""
    return 0.0 if longest_deviation_run(ctx) >= lk_window_steps(ctx.inputs.dt) else 1.0
