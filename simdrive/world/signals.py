"""Traffic lights: fixed-time signal controllers, stop lines, and IDM traffic that stops for them.

A family's `[signals]` table gives one signal per approach of the intersection (keyed by its entry node,
`o0` .. `o3`): green from `green_start` seconds into the cycle for `green` seconds, then yellow, then red
for the rest of the cycle; the cycle time at t = 0 is drawn per scene. Everything counts integer 10 Hz
steps: the state at step k is what vehicles see when they decide at step k and what the snapshot at step
k holds.

The stop line lies at the end of the approach lane (where the connector lanes across the intersection
begin); the connectors take their approach's state. IDM vehicles (traffic, and the ego as the human
reference driver) stop through a per-vehicle hook in the road's `neighbour_vehicles`, which every engine
calls when a vehicle decides: a vehicle that has not passed the stop line gets a virtual stopped obstacle
beyond the line as its leader, placed so that it comes to rest with its front `STOP_MARGIN` before the
line. On red every such vehicle is held; on yellow a vehicle is held unless it can clear its connector
before red at its current speed or cannot stop in time (decided once per vehicle and yellow). The virtual
obstacle is never in `road.objects`: nothing collides with it and it is not exported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road
from highway_env.vehicle.objects import Obstacle

from simdrive import frames
from simdrive.scenarios.schema import SignalParams
from simdrive.types import SIM_DT, StopLine
from simdrive.world.fast_traffic import FastRegulatedRoad, FastRoad
from simdrive.world.geometry import lane_id

STOP_MARGIN = 1.5  # [m] a held vehicle comes to rest with its front this far before the stop line
HOLD_PAST = 2.0  # [m] a vehicle whose front is farther than this past the line is in the intersection
BRAKE_FRACTION = 0.75  # of a vehicle's ACC_MAX: the deceleration it is willing to stop with for yellow
STATES = ("green", "yellow", "red")


def steps(seconds: float) -> int:
    return int(round(seconds / SIM_DT))


@dataclass(frozen=True)
class Approach:
    """One signalised approach: its lanes up to the stop line, the connectors after it, its timing in steps."""

    signal_id: str
    lanes: tuple[tuple[str, str, int], ...]
    connectors: tuple[tuple[str, str, int], ...]
    green_start: int
    green: int
    yellow: int


class SignalController:
    """Fixed-time controller of all the signals of a scene; `step` is the world's current step."""

    def __init__(self, approaches: list[Approach], cycle: int, phase: int):
        self.approaches = {a.signal_id: a for a in approaches}
        self.by_lane = {lane: a for a in approaches for lane in a.lanes}
        self.cycle, self.phase = int(cycle), int(phase)
        self.step = 0
        self.decisions: dict[str, tuple[int, dict[int, bool]]] = {}  # signal -> (yellow start, vehicle -> stop)
        self._obstacles: dict[tuple, Obstacle] = {}

    @classmethod
    def build(cls, network, params: SignalParams, phase_seconds: float) -> SignalController:
        approaches = []
        for name in sorted(params.approaches):
            timing = params.approaches[name]
            yellow = params.yellow if timing.yellow is None else timing.yellow
            lanes, connectors = [], []
            for _to, lane_list in network.graph[name].items():
                lanes += [(name, _to, i) for i in range(len(lane_list))]
                for _next, next_lanes in network.graph.get(_to, {}).items():
                    connectors += [(_to, _next, i) for i in range(len(next_lanes))]
            approaches.append(Approach(name, tuple(lanes), tuple(connectors), steps(timing.green_start),
                                       steps(timing.green), steps(yellow)))
        return cls(approaches, steps(params.cycle), steps(phase_seconds))

    # -- states ----------------------------------------------------------------------------------
    def _position(self, approach: Approach, step: int) -> int:
        """Steps since the approach's green began (in [0, cycle))."""
        return (step + self.phase - approach.green_start) % self.cycle

    def state(self, signal_id: str, step: int | None = None) -> str:
        approach = self.approaches[signal_id]
        t = self._position(approach, self.step if step is None else step)
        if t < approach.green:
            return "green"
        if t < approach.green + approach.yellow:
            return "yellow"
        return "red"

    def states(self, step: int | None = None) -> tuple[tuple[str, str], ...]:
        """(signal id, state) of every signal at `step` (default: now), sorted by id."""
        return tuple((name, self.state(name, step)) for name in sorted(self.approaches))

    # -- stopping --------------------------------------------------------------------------------
    def stop_obstacle(self, road, vehicle, lane_index) -> Obstacle | None:
        """The virtual stopped obstacle `vehicle` must treat as its leader on `lane_index` now, or None."""
        approach = self.by_lane.get(tuple(lane_index))
        if approach is None:
            return None
        state = self.state(approach.signal_id)
        if state == "green":
            return None
        lane = road.network.get_lane(lane_index)
        s = float(lane.local_coordinates(vehicle.position)[0])
        to_line = lane.length - (s + vehicle.LENGTH / 2)  # front bumper to the stop line
        if to_line < -HOLD_PAST:
            return None
        if state == "yellow" and not self._holds_for_yellow(approach, vehicle, to_line):
            return None
        obstacle = self._obstacles.get(tuple(lane_index))
        if obstacle is None:
            obstacle = Obstacle(None, np.zeros(2))
            obstacle.road = road
            obstacle.heading = float(lane.heading_at(lane.length))
            obstacle.simdrive_id = -1
            self._obstacles[tuple(lane_index)] = obstacle
        # IDM comes to rest a (centre) distance DISTANCE_WANTED behind its leader
        s_obstacle = lane.length - STOP_MARGIN - vehicle.LENGTH / 2 + float(vehicle.DISTANCE_WANTED)
        obstacle.position = np.asarray(lane.position(s_obstacle, 0.0), dtype=float)
        return obstacle

    def _holds_for_yellow(self, approach: Approach, vehicle, to_line: float) -> bool:
        t = self._position(approach, self.step)
        start = self.step - (t - approach.green)
        latched = self.decisions.get(approach.signal_id)
        if latched is None or latched[0] != start:
            latched = self.decisions[approach.signal_id] = (start, {})
        key = getattr(vehicle, "simdrive_id", id(vehicle))
        if key not in latched[1]:
            left = (approach.green + approach.yellow - t) * SIM_DT  # [s] until red
            speed = max(float(vehicle.speed), 0.0)
            clears = to_line + self._connector_length(approach, vehicle) + vehicle.LENGTH <= speed * left
            braking = BRAKE_FRACTION * float(vehicle.ACC_MAX)
            stops = to_line >= speed**2 / (2 * braking)
            latched[1][key] = bool(stops and not clears)
        return latched[1][key]

    def _connector_length(self, approach: Approach, vehicle) -> float:
        network = vehicle.road.network
        starts = {c[0] for c in approach.connectors}
        for step in getattr(vehicle, "route", None) or ():
            if step[0] in starts:
                return float(network.get_lane((step[0], step[1], step[2] or 0)).length)
        return max(float(network.get_lane(c).length) for c in approach.connectors)

    # -- map -------------------------------------------------------------------------------------
    def stop_lines(self, network) -> tuple[StopLine, ...]:
        lines = []
        for approach in self.approaches.values():
            for index in approach.lanes:
                lane = network.get_lane(index)
                half = lane.width_at(lane.length) / 2
                ends = np.array([lane.position(lane.length, -half), lane.position(lane.length, half)])
                connectors = tuple(lane_id(c) for c in approach.connectors)
                lines.append(StopLine(signal_id=approach.signal_id, line=frames.points_from_hw(ends),
                                      connector_ids=connectors))
        return tuple(lines)


class SignalRoadMixin:
    """A road whose `neighbour_vehicles` adds the signals' virtual stop obstacles (any engine's road)."""

    signals: SignalController | None = None

    def neighbour_vehicles(self, vehicle, lane_index=None):
        front, rear = super().neighbour_vehicles(vehicle, lane_index)
        index = lane_index or vehicle.lane_index
        if self.signals is None or not index:
            return front, rear
        stop = self.signals.stop_obstacle(self, vehicle, index)
        if stop is not None:
            lane = self.network.get_lane(index)
            if front is None or lane.local_coordinates(front.position)[0] > lane.local_coordinates(stop.position)[0]:
                front = stop
        return front, rear


class SignalRoad(SignalRoadMixin, Road):
    pass


class SignalRegulatedRoad(SignalRoadMixin, RegulatedRoad):
    pass


class FastSignalRoad(SignalRoadMixin, FastRoad):
    pass


class FastSignalRegulatedRoad(SignalRoadMixin, FastRegulatedRoad):
    pass


SIGNAL_ROADS: dict[type, type] = {Road: SignalRoad, RegulatedRoad: SignalRegulatedRoad, FastRoad: FastSignalRoad,
                                  FastRegulatedRoad: FastSignalRegulatedRoad}


def signal_road_class(road_class: type) -> type:
    """The signal-aware subclass of an engine's road class."""
    if road_class not in SIGNAL_ROADS:
        raise ValueError(f"no signal-aware road for {road_class.__name__}")
    return SIGNAL_ROADS[road_class]
