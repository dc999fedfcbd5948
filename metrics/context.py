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

from .geometry import candidate_pairs, convex_intersect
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
    ):
        self.inputs = inputs
        self.reference = reference
        self.partner = partner
        self.partner_is_earlier = partner_is_earlier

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
        corner_inside_drivable = shapely.contains_xy(geometry["drivable"], corners[..., 0], corners[..., 1])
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
        corners = self.ego_corners
        return ~shapely.contains_xy(self.inputs.map.geometry["drivable"], corners[..., 0], corners[..., 1]).all(-1)

    @cached_property
    def collision_hits(self) -> np.ndarray:
        """(T, N) bool: the ego box intersects object n at step t (valid objects only)."""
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
            hits[steps, indices] = convex_intersect(self.ego_corners[steps], self.object_corners[steps, indices])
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
