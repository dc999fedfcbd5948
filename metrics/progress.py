"""EP (ego_progress): progress along the route, relative to the PDM-Closed reference."""

from __future__ import annotations

import numpy as np
import shapely

from .context import FrameContext, register
from .inputs import Reference

PROGRESS_THRESHOLD_M = 5.0
MULTIPLICATIVE = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
)


def raw_progress(ctx: FrameContext) -> float:
    """Arc length along the route centerline of the end box centre minus the start one, >= 0 [m]."""
    cached = ctx.__dict__.get("_raw_progress")
    if cached is None:
        route = ctx.inputs.map.geometry["route"]
        s = shapely.line_locate_point(route, shapely.points(ctx.ego_center[[0, -1]]))
        cached = ctx.__dict__["_raw_progress"] = float(max(0.0, s[1] - s[0]))
    return cached


def multiplicative_product(ctx: FrameContext) -> float:
    """NC * DAC * DDC * TLC of this frame (unfiltered)."""
    return float(np.prod([ctx.value(name) for name in MULTIPLICATIVE]))


def ego_progress_value(agent_progress: float, agent_multiplicative: float, reference: Reference | None) -> float:
    """EP = clip(raw_agent / max(raw x multiplicative over {agent, reference}), 0, 1) if that max is
    above 5 m, else 1."""
    best = agent_progress * agent_multiplicative
    if reference is not None:
        best = max(best, reference.progress * reference.multiplicative)
    if best > PROGRESS_THRESHOLD_M:
        return float(np.clip(agent_progress / best, 0.0, 1.0))
    return 1.0


@register("ego_progress")
def ego_progress(ctx: FrameContext) -> float:
    """EP in [0, 1]; without a reference the maximum is over the agent alone."""
    return ego_progress_value(raw_progress(ctx), multiplicative_product(ctx), ctx.reference)


def reference_from_frame(inputs) -> Reference:
    """Score a reference (PDM-Closed) frame's raw progress and multiplicative metrics."""
    ctx = FrameContext(inputs)
    return Reference(progress=raw_progress(ctx), multiplicative=multiplicative_product(ctx))
