"""LK (lane_keeping): the ego centre must not stray from the reference centerline for 2 s."""

from __future__ import annotations

import numpy as np
import shapely

from .context import FrameContext, register

LK_DEVIATION_M = 0.5
LK_WINDOW_STEPS = 20  # 2.0 s at 10 Hz


def centerline_deviation(ctx: FrameContext) -> np.ndarray:
    """(T,) distance of the box centre to the reference centerline (``map.route_centerline``) [m].

    NAVSIM measures to its single PDM centerline, the route's lane chain from the ego's starting lane
    (the line EP measures progress on), not to the nearest lane: a lane change leaves it."""
    return shapely.distance(ctx.inputs.map.geometry["route"], shapely.points(ctx.ego_center))


def longest_deviation_run(ctx: FrameContext) -> int:
    """Longest run of consecutive steps with deviation > 0.5 m; intersection steps are skipped
    (neither counted nor resetting the run)."""
    deviating = centerline_deviation(ctx) > LK_DEVIATION_M
    deviating = deviating[~ctx.center_areas[1]]
    if not deviating.any():
        return 0
    padded = np.concatenate([[False], deviating, [False]]).astype(np.int8)
    edges = np.diff(padded)
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    return int((ends - starts).max())


@register("lane_keeping")
def lane_keeping(ctx: FrameContext) -> float:
    """LK in {0, 1}: 0 if the centre is > 0.5 m from the reference centerline for >= 20 consecutive
    (non-intersection) steps. No lane-change exception."""
    return 0.0 if longest_deviation_run(ctx) >= LK_WINDOW_STEPS else 1.0
