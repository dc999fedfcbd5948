"""Reactive traffic: highway-env IDM + MOBIL vehicles with per-vehicle drivers drawn from the family.

Driver parameters are set on each vehicle instance, never on highway-env's classes, so that scenes
cannot leak into each other through class attributes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle

from simdrive.scenarios.schema import Range, TrafficParams
from simdrive.world.roads import RoadLayout

MIN_SPAWN_DISTANCE = 8.0  # [m] between any two spawned vehicle centres
EGO_CLEARANCE = 15.0  # [m] kept free around the ego at spawn


@dataclass(frozen=True)
class TrafficEngine:
    """The classes that simulate traffic: a road (plain and with intersection regulation) and a vehicle."""

    name: str
    road_class: type[Road]
    regulated_road_class: type[RegulatedRoad]
    vehicle_class: type[IDMVehicle]


from simdrive.world.fast_traffic import FastIDMVehicle, FastRegulatedRoad, FastRoad  # noqa: E402

ENGINES: dict[str, TrafficEngine] = {
    "stock": TrafficEngine("stock", Road, RegulatedRoad, IDMVehicle),
    "fast": TrafficEngine("fast", FastRoad, FastRegulatedRoad, FastIDMVehicle),
}
DEFAULT_ENGINE = "fast"


class UnknownEngine(ValueError):
    pass


def traffic_engine(name: str) -> TrafficEngine:
    if name not in ENGINES:
        raise UnknownEngine(f"unknown traffic engine {name!r}; known: {', '.join(sorted(ENGINES))}")
    return ENGINES[name]


# highway-env 1.12.1's IDM + MOBIL defaults (vehicle/behavior.py), pinned on every vehicle simdrive makes:
# another env in the same process (intersection-v0) may have rewritten the class attributes.
IDM_MOBIL_DEFAULTS = {
    "ACC_MAX": 6.0, "COMFORT_ACC_MAX": 3.0, "COMFORT_ACC_MIN": -5.0, "DISTANCE_WANTED": 10.0, "TIME_WANTED": 1.5,
    "DELTA": 4.0, "POLITENESS": 0.0, "LANE_CHANGE_MIN_ACC_GAIN": 0.2, "LANE_CHANGE_MAX_BRAKING_IMPOSED": 2.0,
    "LANE_CHANGE_DELAY": 1.0,
}


# The human reference driver is highway-env's IDM + MOBIL driver made comfortable, as logged human driving
# is: gentler IDM accelerations, slower steering gains (highway-env's lane changes take ~1.5 s and break
# nuPlan's comfort bounds), and a 0.4 s pedal lag. With highway-env's defaults, 24 of the 64 navtest-mini
# stage-one frames of the human failed history comfort; with these, 5.
HUMAN_DRIVER = {
    "COMFORT_ACC_MAX": 1.5, "COMFORT_ACC_MIN": -3.0, "ACC_MAX": 3.5,
    "KP_HEADING": 1.6, "KP_LATERAL": 0.8, "TAU_PURSUIT": 0.3, "ACCEL_TIME_CONSTANT": 0.4,
}


def pin_defaults(vehicle: IDMVehicle) -> None:
    for name, value in IDM_MOBIL_DEFAULTS.items():
        setattr(vehicle, name, value)


def draw(rng: np.random.Generator, value: Range) -> float:
    return float(value.low) if value.high == value.low else float(rng.uniform(value.low, value.high))


def apply_driver(vehicle: IDMVehicle, traffic: TrafficParams, rng: np.random.Generator) -> None:
    pin_defaults(vehicle)
    idm, mobil = traffic.idm, traffic.mobil
    vehicle.TIME_WANTED = draw(rng, idm.time_wanted)
    vehicle.DISTANCE_WANTED = draw(rng, idm.distance_wanted)
    vehicle.COMFORT_ACC_MAX = draw(rng, idm.comfort_acc_max)
    vehicle.COMFORT_ACC_MIN = draw(rng, idm.comfort_acc_min)
    vehicle.DELTA = draw(rng, idm.delta)
    vehicle.POLITENESS = draw(rng, mobil.politeness)
    vehicle.LANE_CHANGE_MIN_ACC_GAIN = draw(rng, mobil.min_acc_gain)
    vehicle.LANE_CHANGE_MAX_BRAKING_IMPOSED = draw(rng, mobil.max_braking_imposed)


def spawn_traffic(road: Road, layout: RoadLayout, traffic: TrafficParams, ego_position_hw: np.ndarray,
                  ego_heading_hw: float, rng: np.random.Generator, first_id: int = 1,
                  vehicle_class: type[IDMVehicle] = IDMVehicle) -> list[IDMVehicle]:
    """Place vehicles along every lane (connectors excepted) around the ego, as a gap process.

    Gaps are exponential with mean 1000 / density metres plus a speed-dependent minimum, so that both
    sides of the ego, ahead and behind, get traffic (highway-v0 only spawns ahead of the ego).
    """
    if traffic.density <= 0:
        return []
    forward = np.array([np.cos(ego_heading_hw), np.sin(ego_heading_hw)])
    reach = max(traffic.spawn_ahead, traffic.spawn_behind)
    placed: list[np.ndarray] = [np.asarray(ego_position_hw, dtype=float)]
    vehicles = []
    network = road.network
    edges = [(f, t) for f, tos in network.graph.items() for t in tos if (f, t) not in layout.connector_edges]
    for _from, _to in edges:
        for lane_id, lane in enumerate(network.graph[_from][_to]):
            s = float(rng.exponential(1000.0 / traffic.density))
            while s < lane.length:
                speed = min(draw(rng, traffic.speed), lane.speed_limit or np.inf)
                position = lane.position(s, 0)
                offset = position - ego_position_hw
                along = float(offset @ forward)
                free = min(np.linalg.norm(position - p) for p in placed)
                clearance = EGO_CLEARANCE if np.linalg.norm(offset) > 1e-9 else 0.0
                if (-traffic.spawn_behind <= along <= traffic.spawn_ahead and np.linalg.norm(offset) <= reach
                        and free >= MIN_SPAWN_DISTANCE and np.linalg.norm(offset) >= clearance):
                    vehicle = vehicle_class(road, position, heading=lane.heading_at(s), speed=speed,
                                         target_lane_index=(_from, _to, lane_id), target_speed=speed)
                    apply_driver(vehicle, traffic, rng)
                    if layout.exit_nodes:
                        vehicle.plan_route_to(str(rng.choice(layout.exit_nodes)))
                    vehicle.simdrive_id = first_id + len(vehicles)
                    vehicles.append(vehicle)
                    placed.append(position)
                s += 8.0 + 0.6 * speed + float(rng.exponential(1000.0 / traffic.density))
    return vehicles
