"""Per-frame cache of shared intermediate arrays, and the metric registry.

Metrics are small functions ``fn(ctx: FrameContext) -> float`` registered by their NAVSIM name in
:data:`METRICS` (Waymax style). The context computes shared quantities (ego boxes, object boxes,
ego areas, collision hits) once, lazily, so each metric reads them for free.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely

from .geometry import boxes_intersect, candidate_pairs
from .inputs import EgoStates, FrameInputs, Reference

METRICS: dict[str, Callable[[FrameContext], float]] = {}


def register(name: str):
    """Decorator: register a metric function under ``name``."""

    def decorator(fn):
        if name in METRICS:
            raise KeyError(f"metric {name!r} registered twice")
        METRICS[name] = fn
        return fn

    return decorator


def _in_any(polygons: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(...) whether each point (..., 2) lies strictly inside at least one of ``polygons``."""
    flat = points.reshape(-1, 2)
    inside = shapely.contains_xy(polygons[:, None], flat[None, :, 0], flat[None, :, 1])
    return inside.any(axis=0).reshape(points.shape[:-1])


@dataclass(frozen=True)
class EgoAreas:
    """Per-step (T,) flags of where the ego box is, NAVSIM's EgoAreaIndex plus intersections.

    multiple_lanes: corners in more than one lane polygon and no lane polygon holds all four.
    non_drivable: at least one corner outside the drivable area.
    corner_outside: (T, 4) which corners are outside the drivable area.
    center_on_route: the box centre lies in an on-route lane polygon.
    in_intersection: the box centre lies in an intersection polygon (DDC, LK).
    rear_axle_in_intersection: the rear axle lies in an intersection polygon (TTC, as NAVSIM tests it).
    """

    multiple_lanes: np.ndarray
    non_drivable: np.ndarray
    corner_outside: np.ndarray
    center_on_route: np.ndarray
    in_intersection: np.ndarray
    rear_axle_in_intersection: np.ndarray


class FrameContext:
    """Lazily computed shared quantities of one frame (inputs, optional reference and partner)."""

    def __init__(
        self,
        inputs: FrameInputs,
        reference: Reference | None = None,
        partner: EgoStates | None = None,
        partner_is_earlier: bool = True,
        reference_ego: EgoStates | None = None,
    ):
        self.inputs = inputs
        self.reference = reference
        self.partner = partner
        self.partner_is_earlier = partner_is_earlier
        self.reference_ego = reference_ego  # the reference's states where known: NAVSIM's proposal 0 (HC's batch)

    def value(self, name: str) -> float:
        """The registered metric ``name`` on this frame, computed once."""
        memo = self.__dict__.setdefault("_values", {})
        if name not in memo:
            memo[name] = float(METRICS[name](self))
        return memo[name]

    @property
    def ego(self) -> EgoStates:
        return self.inputs.ego

    @cached_property
    def ego_corners(self) -> np.ndarray:
        return self.inputs.ego.corners()

    @cached_property
    def ego_center(self) -> np.ndarray:
        return self.inputs.ego.center

    @cached_property
    def ego_speed(self) -> np.ndarray:
        return self.inputs.ego.speed

    @cached_property
    def object_corners(self) -> np.ndarray:
        return self.inputs.objects.corners()

    @cached_property
    def object_center(self) -> np.ndarray:
        o = self.inputs.objects
        return np.stack([o.x, o.y], axis=-1)

    @cached_property
    def areas(self) -> EgoAreas:
        geometry = self.inputs.map.geometry
        corners = self.ego_corners  # (T, 4, 2)
        n_steps = len(corners)
        rear_axle = np.stack([self.inputs.ego.x, self.inputs.ego.y], axis=-1)
        points = np.concatenate([corners.reshape(-1, 2), self.ego_center, rear_axle], axis=0)  # (6T, 2)
        polygons = geometry["area_polygons"]
        inside = shapely.contains_xy(polygons[:, None], points[None, :, 0], points[None, :, 1])  # (P, 5T)
        corner_in = inside[:, : 4 * n_steps].reshape(len(polygons), n_steps, 4)
        center_in = inside[:, 4 * n_steps : 5 * n_steps]
        rear_axle_in = inside[:, 5 * n_steps :]
        n_lanes = geometry["n_lanes"]
        lane_corners = corner_in[:n_lanes]  # NAVSIM: lane and lane-connector polygons only
        touched = lane_corners.any(axis=-1).sum(axis=0) > 1
        none_holds_all = ~lane_corners.all(axis=-1).any(axis=0)
        corner_inside_drivable = _in_any(geometry["drivable_polygons"], corners)
        on_route = self.inputs.map.lane_on_route
        return EgoAreas(
            multiple_lanes=touched & none_holds_all,
            non_drivable=~corner_inside_drivable.all(axis=-1),
            corner_outside=~corner_inside_drivable,
            center_on_route=center_in[:n_lanes][on_route].any(axis=0),
            in_intersection=center_in[n_lanes:].any(axis=0),
            rear_axle_in_intersection=rear_axle_in[n_lanes:].any(axis=0),
        )

    @cached_property
    def center_areas(self) -> tuple[np.ndarray, np.ndarray]:
        """(center_on_route, in_intersection), each (T,): the centre tests alone (DDC, LK), cheaper than the
        full ``areas`` that NC and TTC need only when something is hit."""
        if "areas" in self.__dict__:
            return self.areas.center_on_route, self.areas.in_intersection
        geometry = self.inputs.map.geometry
        center = self.ego_center
        inside = shapely.contains_xy(geometry["area_polygons"][:, None], center[None, :, 0], center[None, :, 1])
        n_lanes = geometry["n_lanes"]
        return inside[:n_lanes][self.inputs.map.lane_on_route].any(axis=0), inside[n_lanes:].any(axis=0)

    @cached_property
    def non_drivable(self) -> np.ndarray:
        """(T,) a corner lies outside the drivable area (DAC)."""
        if "areas" in self.__dict__:
            return self.areas.non_drivable
        return ~_in_any(self.inputs.map.geometry["drivable_polygons"], self.ego_corners).all(-1)

    @cached_property
    def collision_hits(self) -> np.ndarray:
        """(T, N) bool: the ego box intersects object n at step t (valid objects only; touching counts)."""
        objects = self.inputs.objects
        if len(objects) == 0:
            return np.zeros((len(self.ego_corners), 0), dtype=bool)
        ego = self.inputs.ego
        candidates = objects.valid & candidate_pairs(
            self.ego_center[:, None],
            0.5 * np.hypot(ego.length, ego.width),
            self.object_center,
            self.object_radius,
        )
        steps, indices = np.nonzero(candidates)
        hits = np.zeros_like(candidates)
        if len(steps):
            hits[steps, indices] = boxes_intersect(self.ego_corners[steps], self.object_corners[steps, indices])
        return hits

    @cached_property
    def object_radius(self) -> np.ndarray:
        """(T, N) bounding-circle radius of each object box (computed once per Objects)."""
        objects = self.inputs.objects
        radius = objects.__dict__.get("_radius")
        if radius is None:
            radius = 0.5 * np.hypot(objects.length, objects.width)
            object.__setattr__(objects, "_radius", radius)
        return radius
