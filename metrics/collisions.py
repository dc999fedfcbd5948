"""NC (no_at_fault_collisions) and TTC (time_to_collision_within_bound), NAVSIM's PDM scorer logic.

Box-box intersection is a vectorised separating-axis test over all (step, object) pairs at once; the
sequential bookkeeping (objects ignored after a not-at-fault collision) then runs over the few hits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .context import FrameContext, register
from .geometry import candidate_pairs, convex_intersect, relative_bearing_deg

STOPPED_SPEED_NC = 5e-2  # m/s, nuPlan's stopped_speed_threshold for collision classification
STOPPED_SPEED_TTC = 5e-3  # m/s, NAVSIM's stopped_speed_threshold for TTC
BEHIND_DEG = 150.0
AHEAD_DEG = 30.0
TTC_OFFSETS = (0, 3, 6, 9)  # look-ahead steps (0 .. 0.9 s)

EGO_STOPPED = "ego_stopped"
OBJECT_STOPPED = "object_stopped"
REAR = "rear"
FRONT = "front"
LATERAL = "lateral"


@dataclass(frozen=True)
class Collision:
    step: int
    object_index: int
    object_id: str
    kind: str  # one of EGO_STOPPED, OBJECT_STOPPED, REAR, FRONT, LATERAL
    at_fault: bool
    value: float  # the NC value this collision gives: 0 (vehicle), 0.5 (static) or 1 (not at fault)


@dataclass(frozen=True)
class CollisionResult:
    value: float
    collisions: tuple[Collision, ...]
    ignored_from: dict  # object index -> step from which NC ignores it (not-at-fault collision)


def nc_details(ctx: FrameContext) -> CollisionResult:
    """Classify every collision of the frame in time order (cached on the context)."""
    cached = ctx.__dict__.get("_nc_details")
    if cached is not None:
        return cached
    hits = ctx.collision_hits
    objects = ctx.inputs.objects
    value = 1.0
    collisions: list[Collision] = []
    ignored: dict[int, int] = {}
    steps, indices = np.nonzero(hits)  # row-major: time order, then object order
    if len(steps):
        ego = ctx.ego
        areas = ctx.areas
        ego_speed = ctx.ego_speed
        obj_speed = objects.speed
        rear_axle = np.stack([ego.x, ego.y], axis=-1)
        bearing = relative_bearing_deg(
            rear_axle[steps], ego.heading[steps], ctx.object_center[steps, indices]
        )
        corners = ctx.ego_corners[steps]
        bumper = np.stack([corners[:, 0], corners[:, 3], corners[:, 3], corners[:, 0]], axis=1)
        front = convex_intersect(bumper, ctx.object_corners[steps, indices])
        for j, (t, n) in enumerate(zip(steps.tolist(), indices.tolist(), strict=True)):
            if n in ignored:
                continue
            static = bool(objects.is_static[n])
            if ego_speed[t] <= STOPPED_SPEED_NC:
                kind, at_fault = EGO_STOPPED, False
            elif static or obj_speed[t, n] <= STOPPED_SPEED_NC:
                kind, at_fault = OBJECT_STOPPED, True
            elif bearing[j] > BEHIND_DEG:
                kind, at_fault = REAR, False
            elif front[j]:
                kind, at_fault = FRONT, True
            else:
                kind = LATERAL
                at_fault = bool(areas.multiple_lanes[t] or areas.non_drivable[t])
            if at_fault:
                v = 0.5 if static else 0.0
                value = min(value, v)
            else:
                v = 1.0
                ignored[n] = t
            collisions.append(Collision(t, n, objects.ids[n], kind, at_fault, v))
    result = CollisionResult(value, tuple(collisions), ignored)
    ctx.__dict__["_nc_details"] = result
    return result


@register("no_at_fault_collisions")
def no_at_fault_collisions(ctx: FrameContext) -> float:
    """NC in {0, 0.5, 1}: minimum over the frame of the at-fault collision values."""
    return nc_details(ctx).value


def ttc_details(ctx: FrameContext) -> tuple[float, tuple[tuple[int, int, int], ...]]:
    """TTC value and the (step, offset, object index) of the failing projection, if any."""
    objects = ctx.inputs.objects
    n_steps = ctx.inputs.n_steps
    max_offset = max(TTC_OFFSETS)
    n_start = n_steps - max_offset  # step indices 0 .. T-10 (0 .. 31 for T = 41)
    if len(objects) == 0 or n_start <= 0:
        return 1.0, ()
    ego = ctx.ego
    speed = ctx.ego_speed
    starts = np.arange(n_start)
    offsets = np.asarray(TTC_OFFSETS)
    direction = np.stack([np.cos(ego.heading), np.sin(ego.heading)], axis=-1)  # (T, 2)
    shift = (speed[:n_start, None, None] * offsets[None, :, None] * ctx.inputs.dt) * direction[
        :n_start, None, :
    ]
    target_steps = starts[:, None] + offsets[None, :]  # (S, O)
    moved_center = ctx.ego_center[:n_start, None] + shift  # (S, O, 2)
    candidates = objects.valid[target_steps] & candidate_pairs(
        moved_center[:, :, None],
        0.5 * np.hypot(ego.length, ego.width),
        ctx.object_center[target_steps],
        ctx.object_radius[target_steps],
    )  # (S, O, N)
    candidates &= (speed[:n_start] >= STOPPED_SPEED_TTC)[:, None, None]
    s_idx, o_idx, n_idx = np.nonzero(candidates)
    if len(s_idx) == 0:
        return 1.0, ()
    moved = ctx.ego_corners[s_idx] + shift[s_idx, o_idx][:, None, :]
    keep = convex_intersect(moved, ctx.object_corners[target_steps[s_idx, o_idx], n_idx])
    s_idx, o_idx, n_idx = s_idx[keep], o_idx[keep], n_idx[keep]
    if len(s_idx) == 0:  # (s, o, n) stay in time order, then offset, then object
        return 1.0, ()
    ignored_from = nc_details(ctx).ignored_from
    areas = ctx.areas
    rear_axle = np.stack([ego.x, ego.y], axis=-1)
    bearing = relative_bearing_deg(
        rear_axle[s_idx], ego.heading[s_idx], ctx.object_center[target_steps[s_idx, o_idx], n_idx]
    )
    risky_area = areas.multiple_lanes | areas.non_drivable | areas.in_intersection
    passed: set[int] = set()
    for j, (t, o, n) in enumerate(zip(s_idx.tolist(), o_idx.tolist(), n_idx.tolist(), strict=True)):
        if n in passed or (n in ignored_from and ignored_from[n] <= t):
            continue
        ahead = bearing[j] < AHEAD_DEG
        behind = bearing[j] > BEHIND_DEG
        if ahead or (risky_area[t] and not behind):
            return 0.0, ((t, int(offsets[o]), n),)
        passed.add(n)
    return 1.0, ()


@register("time_to_collision_within_bound")
def time_to_collision_within_bound(ctx: FrameContext) -> float:
    """TTC in {0, 1}: 0 if a constant-velocity projection of the ego box (0..0.9 s) hits an object
    ahead, or one not behind while the ego is in several lanes, off the drivable area or in an
    intersection. Objects that NC ignores after a not-at-fault collision are skipped from that step."""
    return ttc_details(ctx)[0]
