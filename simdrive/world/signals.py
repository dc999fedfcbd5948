"""Traffic lights: fixed-time signal controllers, stop lines, and IDM traffic that stops for them.

A family's `[signals]` table gives one signal per approach of the intersection (keyed by its entry node,
`o0` .. `o3`): green from `green_start` seconds into the cycle for `green` seconds, then yellow, then red
for the rest of the cycle; the cycle time at t = 0 is drawn per scene. Everything counts integer 10 Hz
steps: the state at step k is what vehicles see when they decide at step k and what the snapshot at step
k holds.

The stop line lies at the end of the approach lane (where the connector lanes across the intersection
begin); the connectors take their approach's state. IDM vehicles (traffic, and the ego as the human
reference driver) stop for a virtual stopped obstacle that the controller puts into `road.objects` on the
approach lane, `OBSTACLE_BEFORE_LINE` before the stop line, while the approach must stop: every engine's
neighbour search sees road objects, and a vehicle finds the obstacle ahead only while its centre has not
passed it (those past it are in the intersection and drive on). On red the obstacle is always there; on
yellow only while the vehicle nearest the line (among those before the obstacle) is to stop: it stops unless
it can clear its connector before red at its current speed, or cannot stop before the line braking at
`BRAKE_FRACTION` of its ACC_MAX (decided once per vehicle and yellow). The obstacle is not collidable and
not exported (`is_signal_obstacle`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.vehicle.objects import Obstacle

from simdrive import frames
from simdrive.scenarios.schema import SignalParams
from simdrive.types import SIM_DT, StopLine
from simdrive.world.geometry import lane_id

OBSTACLE_BEFORE_LINE = 1.0  # [m] the virtual obstacle's centre before the stop line
BRAKE_FRACTION = 0.9  # of a vehicle's ACC_MAX: the deceleration it is willing to stop with for yellow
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
    def update(self, road) -> None:
        """Put the virtual stop obstacles of the current step into `road.objects` (and take the others out)."""
        kept = [o for o in road.objects if not is_signal_obstacle(o)]
        for approach in self.approaches.values():
            state = self.state(approach.signal_id)
            if state == "green":
                continue
            for index in approach.lanes:
                lane = road.network.get_lane(index)
                s_obstacle = lane.length - OBSTACLE_BEFORE_LINE
                if state == "yellow":
                    before = [(float(lane.local_coordinates(v.position)[0]), v) for v in road.vehicles
                              if tuple(v.lane_index) == index]
                    before = [(s, v) for s, v in before if s < s_obstacle]
                    if not before:
                        continue
                    s, nearest = max(before, key=lambda pair: pair[0])
                    if not self._holds_for_yellow(approach, nearest, lane.length - s - nearest.LENGTH / 2):
                        continue
                kept.append(self._obstacle(road, index, lane, s_obstacle))
        road.objects = kept

    def _obstacle(self, road, index, lane, s_obstacle: float) -> Obstacle:
        obstacle = self._obstacles.get(index)
        if obstacle is None or obstacle.road is not road:
            obstacle = Obstacle(road, lane.position(s_obstacle, 0.0), heading=lane.heading_at(s_obstacle))
            obstacle.collidable = False
            obstacle.signal_obstacle = True
            obstacle.simdrive_id = -1 - len(self._obstacles)
            self._obstacles[index] = obstacle
        return obstacle

    def _holds_for_yellow(self, approach: Approach, vehicle, to_line: float) -> bool:
        t = self._position(approach, self.step)
        start = self.step - (t - approach.green)
        latched = self.decisions.get(approach.signal_id)
        if latched is None or latched[0] != start:
            latched = self.decisions[approach.signal_id] = (start, {})
        key = getattr(vehicle, "simdrive_id", None)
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


def is_signal_obstacle(item) -> bool:
    return getattr(item, "signal_obstacle", False)
