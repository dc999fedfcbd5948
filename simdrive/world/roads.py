"""Base roads per family, built as highway-env road networks.

The layouts of highway-env's merge, roundabout and intersection environments are reused by calling
their `_make_road` on a stand-in for the env (no env is created, so none of its side effects on
vehicle classes happen); simdrive lengthens roads that end too early for a scene and closes the
exit road with a run-out lane.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.road.lane import CircularLane, LineType, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from simdrive.scenarios.schema import EXIT_LENGTH, RoadParams

LANE_WIDTH = StraightLane.DEFAULT_WIDTH


@dataclass
class RoadLayout:
    network: RoadNetwork
    regulated: bool = False  # intersections use highway-env's right-of-way regulation
    obstacles: list[np.ndarray] = field(default_factory=list)  # static objects (highway-env positions)
    connector_edges: frozenset[tuple[str, str]] = frozenset()  # edges that cross an intersection area
    exit_nodes: tuple[str, ...] = ()  # where traffic may be routed to (empty: follow the road)
    inflow_lanes: tuple[tuple[str, str, int], ...] = ()  # lanes fed with new traffic ahead of the ego (two_way)

    def make_road(self, np_random, road_class: type[Road] = Road,
                  regulated_road_class: type[RegulatedRoad] = RegulatedRoad) -> Road:
        chosen = regulated_road_class if self.regulated else road_class
        return chosen(network=self.network, np_random=np_random, record_history=False)


_BEHAVIOUR_CLASSES = (Vehicle, ControlledVehicle, IDMVehicle)


@contextlib.contextmanager
def isolated_vehicle_classes():
    """Restore highway-env's vehicle class attributes afterwards (intersection-v0 mutates them)."""
    saved = [(cls, dict(vars(cls))) for cls in _BEHAVIOUR_CLASSES]
    try:
        yield
    finally:
        for cls, attributes in saved:
            for name in set(vars(cls)) - set(attributes):
                delattr(cls, name)
            for name, value in attributes.items():
                if not name.startswith("__") and vars(cls).get(name) is not value:
                    setattr(cls, name, value)


def _stand_in(**config):
    base = {"show_trajectories": False, "neighbour_vehicles_connected_lanes": False}
    return SimpleNamespace(config=base | config, np_random=np.random.default_rng(0))


def _set_speed_limit(network: RoadNetwork, speed_limit: float, edges=None) -> None:
    for _from, tos in network.graph.items():
        for _to, lanes in tos.items():
            if edges is None or (_from, _to) in edges:
                for lane in lanes:
                    lane.speed_limit = speed_limit


def highway(params: RoadParams) -> RoadLayout:
    network = RoadNetwork.straight_road_network(params.lanes, start=0.0, length=params.length,
                                                speed_limit=params.speed_limit, nodes_str=("0", "1"))
    return RoadLayout(network)


def merge(params: RoadParams) -> RoadLayout:
    stand_in = _stand_in()
    with isolated_vehicle_classes():
        MergeEnv._make_road(stand_in)
    network = stand_in.road.network
    # highway-env's main road ends 150 m after the merge; add a run-out so scenes don't drive off it.
    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    end = network.get_lane(("c", "d", 0)).end[0]
    for index, line_types in enumerate([[c, s], [n, c]]):
        y = index * LANE_WIDTH
        network.add_lane("d", "e", StraightLane([end, y], [end + params.length, y], line_types=line_types))
    _set_speed_limit(network, params.speed_limit,
                     edges={("a", "b"), ("b", "c"), ("c", "d"), ("d", "e"), ("j", "k"), ("k", "b")})
    obstacles = [np.array(obj.position, dtype=float) for obj in stand_in.road.objects]
    return RoadLayout(network, obstacles=obstacles)


def exit_road(params: RoadParams, exit_length: float = EXIT_LENGTH, run_out: float = 300.0) -> RoadLayout:
    """A straight road, an auxiliary lane from `exit_position`, and a curved exit with a straight run-out."""
    lanes, start = params.lanes, params.exit_position
    network = RoadNetwork.straight_road_network(lanes, start=0, length=start, nodes_str=("0", "1"),
                                                speed_limit=params.speed_limit)
    network = RoadNetwork.straight_road_network(lanes + 1, start=start, length=exit_length, nodes_str=("1", "2"),
                                                net=network, speed_limit=params.speed_limit)
    network = RoadNetwork.straight_road_network(lanes, start=start + exit_length,
                                                length=params.length - start - exit_length,
                                                nodes_str=("2", "3"), net=network, speed_limit=params.speed_limit)
    c = LineType.CONTINUOUS_LINE
    ring_start = np.array([start + exit_length, lanes * LANE_WIDTH])
    radius = 150.0
    ring = CircularLane(ring_start + [0, radius], radius, 3 * np.pi / 2, 3 * np.pi / 2 + np.pi / 4,
                        line_types=[c, c], speed_limit=0.7 * params.speed_limit)
    network.add_lane("2", "exit", ring)
    tail_start = ring.position(ring.length, 0)
    direction = np.array([np.cos(ring.heading_at(ring.length)), np.sin(ring.heading_at(ring.length))])
    network.add_lane("exit", "exit_end", StraightLane(tail_start, tail_start + run_out * direction,
                                                      line_types=[c, c], speed_limit=0.7 * params.speed_limit))
    return RoadLayout(network)


def roundabout(params: RoadParams) -> RoadLayout:
    stand_in = _stand_in(roundabout_radius=params.radius, roundabout_lanes=min(params.lanes, 3))
    with isolated_vehicle_classes():
        RoundaboutEnv._make_road(stand_in)
    network = stand_in.road.network
    _set_speed_limit(network, params.speed_limit)
    return RoadLayout(network, exit_nodes=("sxr", "exr", "nxr", "wxr"))


def intersection(params: RoadParams) -> RoadLayout:
    stand_in = _stand_in()
    with isolated_vehicle_classes():
        IntersectionEnv._make_road(stand_in)
    network = stand_in.road.network
    _set_speed_limit(network, params.speed_limit)
    connectors = frozenset((f, t) for f, tos in network.graph.items() for t in tos
                           if f.startswith("ir") and t.startswith("il"))
    return RoadLayout(network, regulated=True, connector_edges=connectors, exit_nodes=("o0", "o1", "o2", "o3"))


def two_way(params: RoadParams) -> RoadLayout:
    """A straight two-way road, one lane per direction (right-hand traffic): `w0 -> e0` eastbound at
    y_hw = 0 and the oncoming `e1 -> w1` just left of it (y_hw = -4), separated by a striped centre line,
    so the oncoming lane may be used to overtake. The two directions are separate edges with dead ends
    (no U-turns); the oncoming lane is fed with new traffic ahead of the ego (`inflow_lanes`)."""
    s, c, n = LineType.STRIPED, LineType.CONTINUOUS_LINE, LineType.NONE
    network = RoadNetwork()
    length, limit = params.length, params.speed_limit
    network.add_lane("w0", "e0", StraightLane([0.0, 0.0], [length, 0.0], line_types=[s, c], speed_limit=limit))
    network.add_lane("e1", "w1", StraightLane([length, -LANE_WIDTH], [0.0, -LANE_WIDTH], line_types=[n, c],
                                              speed_limit=limit))
    return RoadLayout(network, inflow_lanes=(("e1", "w1", 0),))


BUILDERS = {"highway": highway, "merge": merge, "exit": exit_road, "roundabout": roundabout,
            "intersection": intersection, "two_way": two_way}


def build_layout(kind: str, params: RoadParams) -> RoadLayout:
    return BUILDERS[kind](params)
