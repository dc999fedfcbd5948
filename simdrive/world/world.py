"""A scene's world: the highway-env road with its traffic and the ego, stepped at 10 Hz.

`World.build(family, seed)` makes the road, the route, the traffic and the ego (driving as the human
reference), runs the warm-up so that history exists at t = 0, and leaves the world at step 0. Steps
are counted as integers (highway-env's float `env.time` drifts). `snapshot()` exports an immutable
`Snapshot` in simdrive's frame; nothing downstream touches highway-env objects.
"""

from __future__ import annotations

import dataclasses
import pickle
import zlib
from dataclasses import dataclass

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Obstacle

from simdrive import frames
from simdrive.scenarios import SceneRef, load_family, make_token
from simdrive.scenarios.schema import FamilySpec
from simdrive.types import (
    HISTORY_FRAMES,
    HISTORY_STEPS,
    SIM_DT,
    STEPS_PER_PLAN_POSE,
    Command,
    EgoStates,
    MapGeometry,
    ObjectStates,
    ObjectType,
    Rollout,
    Route,
    Snapshot,
    Trajectory,
)
from simdrive.world.ego import EgoVehicle
from simdrive.world.geometry import build_map, build_route, lane_id
from simdrive.world.roads import RoadLayout, build_layout, isolated_vehicle_classes
from simdrive.world.signals import SignalController, is_signal_obstacle
from simdrive.world.traffic import (
    DEFAULT_ENGINE,
    HUMAN_DRIVER,
    MIN_SPAWN_DISTANCE,
    apply_driver,
    draw,
    pin_defaults,
    spawn_traffic,
    traffic_engine,
)

DEPARTED_MARGIN = 20.0  # [m] past the end of a dead-end lane, a vehicle has left the map
SINK_MARGIN = 5.0  # [m] before the end of a lane into an exit node (highway-env switches lanes 2.5 m before)
COMMAND_LOOKAHEAD = 20.0  # [m] OpenScene's rule: the route point 20 m ahead ...
COMMAND_LATERAL = 2.0  # [m] ... more than 2 m to the side means a turn


def steps_of(seconds: float) -> int:
    return int(round(seconds / SIM_DT))


def scene_rng(family: str, seed: int) -> np.random.Generator:
    """One generator per scene; the family name enters so that equal seeds of two families differ."""
    return np.random.default_rng([seed, zlib.crc32(family.encode())])


@dataclass
class _EgoRecord:
    """Ego rows [x, y, heading, vx, vy, ax, ay, yaw_rate, steering] with their integer steps."""

    steps: list[int]
    rows: list[np.ndarray]

    def states(self, start: int | None = None, stop: int | None = None) -> EgoStates:
        """The states of steps in [start, stop). Steps are consecutive integers, so this is a slice (the
        snapshot of every step reads its history here: no scan over the whole record)."""
        first = self.steps[0]
        lo = 0 if start is None else min(max(start - first, 0), len(self.steps))
        hi = len(self.steps) if stop is None else min(max(stop - first, lo), len(self.steps))
        rows = np.array(self.rows[lo:hi]).reshape(-1, 9)
        time = np.array(self.steps[lo:hi], dtype=float) * SIM_DT
        return EgoStates(pose=rows[:, 0:3], velocity=rows[:, 3:5], acceleration=rows[:, 5:7], yaw_rate=rows[:, 7],
                         steering_angle=rows[:, 8], time=time)


_MAPS: dict[tuple, MapGeometry] = {}
_STATE_MAPS: dict[tuple, MapGeometry] = {}


def _cached_map(spec: FamilySpec, route_edges: frozenset, layout: RoadLayout,
                signals: SignalController | None = None) -> MapGeometry:
    """Maps are immutable and depend only on the road, the route's edges and where the stop lines are: build
    each once per process (without signal states; `_map_with_states` adds those)."""
    key = (spec.road, spec.road_params, route_edges, tuple(sorted(signals.approaches)) if signals else ())
    if key not in _MAPS:
        world_map = build_map(layout.network, set(route_edges), layout.connector_edges)
        if signals is not None:
            world_map = dataclasses.replace(world_map, stop_lines=signals.stop_lines(layout.network))
        _MAPS[key] = world_map
    return _MAPS[key]


def _map_with_states(static: MapGeometry, states: tuple) -> MapGeometry:
    """The static map with the signal states of one step; one shared object per distinct set of states."""
    if not states:
        return static
    key = (id(static), states)
    cached = _STATE_MAPS.get(key)
    if cached is None or cached.lanes is not static.lanes:
        cached = _STATE_MAPS[key] = dataclasses.replace(static, signal_states=states)
    return cached


class World:
    def __init__(self, family: FamilySpec, seed: int, traffic: str = DEFAULT_ENGINE, until_step: int = 0,
                 radius: float | None = None):
        self.family = family
        self.until_step = until_step
        self.radius = radius
        self.seed = seed
        self.engine = traffic_engine(traffic)
        self.token = make_token(family.name, seed)
        self.rng = scene_rng(family.name, seed)
        self._past_objects: dict[int, ObjectStates] = {}  # the 2 Hz past (`past`), kept by `step`
        with isolated_vehicle_classes():
            self._build()

    @classmethod
    def build(cls, family: str | FamilySpec, seed: int, traffic: str = DEFAULT_ENGINE, until_step: int = 0,
              radius: float | None = None) -> World:
        """`traffic` names the engine that simulates the other vehicles (`traffic.ENGINES`); the warm-up
        stops at `until_step` (0: t = 0; -5 for NAVSIM's `prev` frame at t = -0.5 s); with a `radius`, only
        traffic within that many metres of the ego is simulated (NAVSIM considers 100 m), so that the cost
        does not grow with the length of the road."""
        spec = load_family(family) if isinstance(family, str) else family
        return cls(spec, seed, traffic, until_step, radius)

    @classmethod
    def from_scene(cls, scene: SceneRef, traffic: str = DEFAULT_ENGINE, **options) -> World:
        return cls.build(scene.family, scene.seed, traffic, **options)

    # -- construction ----------------------------------------------------------------------------
    def _build(self) -> None:
        spec, rng = self.family, self.rng
        self.layout: RoadLayout = build_layout(spec.road, spec.road_params)
        network = self.layout.network
        if spec.signals is not None:  # the lights regulate the intersection (no priority regulation)
            self.layout.regulated = False
        self.road = self.layout.make_road(np.random.default_rng(rng.integers(2**63)), self.engine.road_class,
                                          self.engine.regulated_road_class)

        ego_spec = spec.ego
        goal = str(rng.choice(ego_spec.goals))
        start_index = (ego_spec.start_edge[0], ego_spec.start_edge[1], ego_spec.start_lane)
        start_lane = network.get_lane(start_index)
        s0 = draw(rng, ego_spec.start_position)
        speed = draw(rng, ego_spec.speed)
        route_lanes = {tuple(k.split(":")): v for k, v in ego_spec.route_lanes.items()}
        lane_path = self._lane_path(start_index, goal, route_lanes)
        self.route: Route = build_route(network, lane_path)
        hw_route = [(f, t, None) for f, t, _ in lane_path]
        self.ego = EgoVehicle(self.road, start_lane.position(s0, 0), start_lane.heading_at(s0), speed,
                              route=hw_route, route_lanes=route_lanes, lane_change=ego_spec.lane_change)
        self.ego.target_lane_index = start_index
        pin_defaults(self.ego)
        for name, value in HUMAN_DRIVER.items():  # the human reference driver (see traffic.HUMAN_DRIVER)
            setattr(self.ego, name, value)
        traffic = spawn_traffic(self.road, self.layout, spec.traffic, self.ego.position, self.ego.heading, rng,
                                vehicle_class=self.engine.vehicle_class)
        self.road.vehicles = [self.ego, *traffic]
        next_id = 1 + len(traffic)
        for offset, position in enumerate(self.layout.obstacles):
            obstacle = Obstacle(self.road, position)
            obstacle.simdrive_id = next_id + offset
            self.road.objects.append(obstacle)
        self._next_id = next_id + len(self.layout.obstacles)
        self._cut_in: tuple[IDMVehicle, int, tuple] | None = None  # vehicle, step, target lane
        self._place_leader_and_cut_in(start_index, s0)

        self.signals: SignalController | None = None
        if spec.signals is not None:
            self.signals = SignalController.build(network, spec.signals, draw(rng, spec.signals.phase))
        self._inflow: dict[tuple, float] = {}
        if spec.traffic.oncoming:
            self._inflow = {lane: self._inflow_gap() for lane in self.layout.inflow_lanes}

        self.route_edges = frozenset((f, t) for f, t, _ in lane_path)
        self._static_map: MapGeometry = _cached_map(spec, self.route_edges, self.layout, self.signals)
        self.step_count = -steps_of(spec.warmup)
        if self.signals is not None:
            self.signals.step = self.step_count
        if self.until_step - self.step_count < HISTORY_STEPS:
            raise ValueError(f"family {spec.name}: a warm-up of {spec.warmup} s leaves no 1.5 s of history at "
                             f"step {self.until_step}")
        self.end_step = steps_of(spec.duration)
        self.ego_record = _EgoRecord([self.step_count], [self.ego.record()])
        while self.step_count < self.until_step:
            self.step()
        self.ego_record = _EgoRecord(self.ego_record.steps[-HISTORY_STEPS - 1:],
                                     self.ego_record.rows[-HISTORY_STEPS - 1:])

    def _lane_path(self, start_index, goal, route_lanes) -> list[tuple[str, str, int]]:
        """The lanes the route follows: the start lane, then same-id or closest lanes, or those pinned."""
        network = self.layout.network
        nodes = network.shortest_path(start_index[1], goal)
        if not nodes and start_index[1] != goal:
            raise ValueError(f"family {self.family.name}: no route from {start_index[:2]} to goal {goal!r}")
        path = [start_index]
        for _to in nodes[1:] if nodes and nodes[0] == start_index[1] else nodes:
            _from, current, lane_number = path[-1][1], path[-1], path[-1][2]
            pinned = route_lanes.get((_from, _to))
            if pinned is not None:
                path.append((_from, _to, pinned))
                continue
            end = network.get_lane(current).position(network.get_lane(current).length, 0)
            candidates = range(len(network.graph[_from][_to]))
            if len(network.graph[current[0]][current[1]]) == len(candidates):
                path.append((_from, _to, lane_number))
            else:
                path.append((_from, _to, min(candidates,
                                             key=lambda i: network.get_lane((_from, _to, i)).distance(end))))
        return path

    def _new_vehicle(self, lane_index, s: float, speed: float) -> IDMVehicle:
        lane = self.layout.network.get_lane(lane_index)
        vehicle = self.engine.vehicle_class(self.road, lane.position(s, 0), heading=lane.heading_at(s), speed=speed,
                                            target_lane_index=lane_index, target_speed=speed)
        apply_driver(vehicle, self.family.traffic, self.rng)
        vehicle.simdrive_id = self._next_id
        self._next_id += 1
        return vehicle

    def _clear_around(self, lane_index, s_from: float, s_to: float) -> None:
        """Remove spawned traffic within MIN_SPAWN_DISTANCE of the stretch [s_from, s_to] of a lane."""
        lane = self.layout.network.get_lane(lane_index)
        kept = []
        for vehicle in self.road.vehicles:
            s, r = lane.local_coordinates(vehicle.position)
            if vehicle is not self.ego and abs(r) < 3.0 and s_from - MIN_SPAWN_DISTANCE < s < s_to + MIN_SPAWN_DISTANCE:
                continue
            kept.append(vehicle)
        self.road.vehicles = kept

    def _place_leader_and_cut_in(self, start_index, s0: float) -> None:
        """The family's scripted vehicles: a slow or stopped leader on the ego's lane, a cut-in beside it."""
        traffic, network = self.family.traffic, self.layout.network
        if traffic.leader is not None:
            gap, speed = draw(self.rng, traffic.leader.gap), draw(self.rng, traffic.leader.speed)
            self._clear_around(start_index, s0 + 1.0, s0 + gap)
            leader = self._new_vehicle(start_index, s0 + gap, speed)
            leader.enable_lane_change = traffic.leader.lane_change
            self.road.vehicles.append(leader)
        if traffic.cut_in is not None:
            side = -1 if traffic.cut_in.side == "left" else 1
            lanes = network.graph[start_index[0]][start_index[1]]
            beside = start_index[2] + side
            if 0 <= beside < len(lanes):
                gap, speed = draw(self.rng, traffic.cut_in.gap), draw(self.rng, traffic.cut_in.speed)
                start = steps_of(draw(self.rng, traffic.cut_in.start))
                index = (*start_index[:2], beside)
                self._clear_around(index, s0 + gap - 2.0, s0 + gap + 2.0)
                self._clear_around(start_index, s0 + 1.0, s0 + gap + 2.0)
                vehicle = self._new_vehicle(index, s0 + gap, speed)
                vehicle.enable_lane_change = False  # it changes lanes when told to, and only then
                self.road.vehicles.append(vehicle)
                self._cut_in = (vehicle, start, start_index)

    def _inflow_gap(self) -> float:
        density = float(self.family.traffic.oncoming)
        return 8.0 + 0.6 * self.family.traffic.speed.high + float(self.rng.exponential(1000.0 / density))

    def _spawn_inflow(self) -> None:
        """New traffic enters the inflow lanes (the oncoming lane of a two-way road) at the edge of the
        simulated area ahead of the ego, as a gap process, so that oncoming traffic never runs out."""
        reach = self.family.traffic.spawn_ahead
        if self.radius is not None:
            reach = min(reach, self.radius - 5.0)
        for lane_index, gap in self._inflow.items():
            lane = self.layout.network.get_lane(lane_index)
            s_spawn = float(lane.local_coordinates(self.ego.position)[0]) - reach
            if s_spawn < 0.0:
                continue
            nearest = min((lane.local_coordinates(v.position)[0] - s_spawn for v in self.road.vehicles
                           if v.lane_index == lane_index and lane.local_coordinates(v.position)[0] > s_spawn - 5.0),
                          default=np.inf)
            if nearest >= gap:
                speed = min(draw(self.rng, self.family.traffic.speed), lane.speed_limit or np.inf)
                self.road.vehicles.append(self._new_vehicle(lane_index, s_spawn, speed))
                self._inflow[lane_index] = self._inflow_gap()

    # -- simulation ------------------------------------------------------------------------------
    def step(self) -> None:
        """Advance 0.1 s: everyone decides, everyone moves, collisions are resolved. `simdrive.world.batch` steps
        many worlds as one with the same phases: `start_step`, the road's act and step, `finish_step`, `keep_past`."""
        self.start_step()
        self.road.act()
        self.road.step(SIM_DT)
        self.finish_step()
        if self.keeps_past():
            self.keep_past(self.objects())

    def start_step(self) -> None:
        """What happens before anyone decides: the scripted cut-in starts, the lights change."""
        if self._cut_in is not None and self.step_count >= self._cut_in[1]:
            vehicle, _, target = self._cut_in
            if vehicle in self.road.vehicles and vehicle.lane_index[:2] == target[:2]:
                vehicle.target_lane_index = target
            self._cut_in = None
        if self.signals is not None:
            self.signals.update(self.road)

    def finish_step(self) -> None:
        """What happens after everyone moved: traffic leaves and enters, the clock and the ego's record advance."""
        self._remove_departed()
        if self._inflow:
            self._spawn_inflow()
        self.step_count += 1
        if self.signals is not None:
            self.signals.step = self.step_count
        self.ego_record.steps.append(self.step_count)
        self.ego_record.rows.append(self.ego.record())

    def keeps_past(self) -> bool:
        """Whether this step's objects join NAVSIM's 2 Hz past (for the sensors' history frames)."""
        return self.step_count % STEPS_PER_PLAN_POSE == 0

    def keep_past(self, objects: ObjectStates) -> None:
        past = self._past_objects
        past[self.step_count] = objects
        for step in [s for s in past if s <= self.step_count - STEPS_PER_PLAN_POSE * HISTORY_FRAMES]:
            del past[step]

    def step_and_export(self) -> ObjectStates:
        """`step`, then the objects after it: the export `step` made for the 2 Hz past, where it made one (nothing
        can move between the two), so recording loops export each step once."""
        self.step()
        kept = self._past_objects.get(self.step_count)
        return kept if kept is not None else self.objects()

    def _remove_departed(self) -> None:
        """Traffic leaves the map at dead ends and at exit nodes (highway-env would drive it on: off the end
        of roundabout exits, or in a U-turn at intersection exits, whose nodes double as entries), and,
        with a radius, when it is farther than that from the ego."""
        network, sinks, ego = self.road.network, self.layout.exit_nodes, self.ego
        others = [v for v in self.road.vehicles if v is not ego]
        far = [False] * len(others)
        if self.radius is not None and others:  # np.linalg.norm of a 2-vector is sqrt(x.dot(x)): the same bits
            delta = np.array([v.position for v in others], dtype=float).reshape(-1, 2) - ego.position
            far = (np.sqrt(np.vecdot(delta, delta)) > self.radius).tolist()
        kept, k = [], 0
        for vehicle in self.road.vehicles:
            if vehicle is not ego:
                beyond, k = far[k], k + 1
                if beyond:
                    continue
                to = vehicle.lane_index[1]
                sink, dead_end = to in sinks, not network.graph.get(to)
                if sink or dead_end:  # only these can have left the map
                    lane = network.get_lane(vehicle.lane_index)
                    s = lane.local_coordinates(vehicle.position)[0]
                    if sink and s > lane.length - SINK_MARGIN:
                        continue
                    if dead_end and s > lane.length + DEPARTED_MARGIN:
                        continue
            kept.append(vehicle)
        self.road.vehicles = kept

    def set_plan(self, trajectory: Trajectory) -> None:
        self.ego.set_plan(trajectory.poses)

    def execute(self, trajectory: Trajectory, steps: int) -> None:
        self.set_plan(trajectory)
        for _ in range(steps):
            self.step()

    def rollout(self, trajectory: Trajectory, steps: int = 40) -> Rollout:
        """Execute a plan for `steps` steps among the reactive traffic, recording the ego and the objects at
        every step from now (steps + 1 states: NAVSIM's 41 for a 4 s frame)."""
        first = self.step_count
        objects, signal_states = [self.objects()], [self.signal_states()]
        self.set_plan(trajectory)
        for _ in range(steps):
            objects.append(self.step_and_export())
            signal_states.append(self.signal_states())
        return Rollout(ego=self.ego_record.states(first, self.step_count + 1), objects=tuple(objects),
                       signal_states=tuple(signal_states) if self.signals is not None else ())

    def place_ego(self, pose, speed: float, acceleration: float = 0.0) -> None:
        """Put the ego at a rear-axle pose (x, y, heading), e.g. a stage-two start point, ready for a plan.

        Its history is the recorded one moved rigidly with it, so that history-based features keep their
        shape; the ego leaves human mode and waits for `set_plan`."""
        pose = np.asarray(pose, dtype=float)
        old = self.ego.state[:3].copy()
        rows = np.array(self.ego_record.rows, dtype=float).reshape(-1, 9)  # row by row, the same operations
        rows[:, :3] = frames.poses_to_world(frames.poses_to_local(rows[:, :3], old), pose)
        self.ego_record = _EgoRecord(list(self.ego_record.steps), list(rows))
        self.ego.place(np.array([*pose, speed, acceleration, 0.0]))
        self.ego_record.rows[-1] = self.ego.record()

    @property
    def crashed(self) -> bool:
        return bool(self.ego.crashed)

    @property
    def done(self) -> bool:
        return self.step_count >= self.end_step

    def __getstate__(self):
        # The map is immutable and shared per process: copies and pickles leave it out and look it up again.
        state = dict(self.__dict__)
        del state["_static_map"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._static_map = _cached_map(self.family, self.route_edges, self.layout, self.signals)

    @property
    def map(self) -> MapGeometry:
        """The map with the signal states of the current step (the static map itself without signals)."""
        return _map_with_states(self._static_map, self.signal_states())

    def signal_states(self, step: int | None = None) -> tuple[tuple[str, str], ...]:
        """(signal id, 'green' | 'yellow' | 'red') of every signal at `step` (default: now); () without signals."""
        return self.signals.states(step) if self.signals is not None else ()

    def copy(self) -> World:
        """An independent world in the same state, RNG included: a pickle round trip (every float and generator
        state restored exactly, as by deepcopy, in two thirds of deepcopy's time)."""
        return pickle.loads(pickle.dumps(self, protocol=pickle.HIGHEST_PROTOCOL))

    # -- export ----------------------------------------------------------------------------------
    def objects(self) -> ObjectStates:
        return export_objects([self])[0]

    def history(self) -> EgoStates:
        return self.ego_record.states(self.step_count - HISTORY_STEPS, self.step_count + 1)

    def command(self, pose: np.ndarray | None = None) -> Command:
        """OpenScene's 20 m / 2 m rule, on the route: where the route is 20 m past the ego's projection onto
        it, seen from the route's own frame at that projection, more than 2 m to a side is a turn (so a lane
        change within the road is no turn)."""
        pose = self.ego.state[:3] if pose is None else pose
        arc, line = self.route.arc_length, self.route.centerline
        s = float(self.route.project(pose[:2]))
        if s + COMMAND_LOOKAHEAD > arc[-1] + 1e-9:
            return Command.UNKNOWN
        here, ahead = (np.array([np.interp(d, arc, line[:, k]) for k in (0, 1)]) for d in (s, s + COMMAND_LOOKAHEAD))
        tangent = np.array([np.interp(s + 1.0, arc, line[:, k]) for k in (0, 1)]) - here
        lateral = frames.to_local(ahead, [*here, np.arctan2(tangent[1], tangent[0])])[1]
        if lateral > COMMAND_LATERAL:
            return Command.LEFT
        if lateral < -COMMAND_LATERAL:
            return Command.RIGHT
        return Command.STRAIGHT

    def snapshot(self, human_future: Trajectory | None = None) -> Snapshot:
        return Snapshot(token=self.token, step=self.step_count, ego=self.history(), objects=self.objects(),
                        map=self.map, route=self.route, command=self.command(), human_future=human_future,
                        past=self.past())

    def past(self) -> tuple:
        """(step, objects, signal states) 1.5, 1.0 and 0.5 s ago, those the world kept (`Snapshot.past`)."""
        kept = self._past_objects
        steps = [self.step_count - STEPS_PER_PLAN_POSE * k for k in range(HISTORY_FRAMES - 1, 0, -1)]
        return tuple((step, kept[step], self.signal_states(step)) for step in steps if step in kept)

    def current_lane_id(self) -> str:
        return lane_id(self.ego.lane_index)


def export_objects(worlds: list[World]) -> list[ObjectStates]:
    """The objects of every world (`World.objects`), computed in one pass (`simdrive.world.batch`)."""
    things_of = []
    for world in worlds:
        vehicles = [v for v in world.road.vehicles if v is not world.ego]
        statics = [o for o in world.road.objects if not is_signal_obstacle(o)]  # stop obstacles are no objects
        things_of.append((vehicles, statics))
    things = [t for vehicles, statics in things_of for t in vehicles + statics]
    if not things:
        return [ObjectStates.empty() for _ in worlds]
    heading = frames.heading_from_hw(np.array([t.heading for t in things]))
    speed = np.array([getattr(t, "speed", 0.0) for t in things])
    accel = np.array([float(t.action["acceleration"]) if hasattr(t, "action") else 0.0 for t in things])
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    center = frames.points_from_hw(np.array([t.position for t in things]))
    ids = np.array([t.simdrive_id for t in things])
    length = np.array([t.LENGTH for t in things])
    width = np.array([t.WIDTH for t in things])
    velocity = speed[:, None] * direction
    acceleration = accel[:, None] * direction
    result, at = [], 0
    for vehicles, statics in things_of:
        n = len(vehicles) + len(statics)
        if not n:
            result.append(ObjectStates.empty())
            continue
        rows = slice(at, at + n)
        result.append(ObjectStates(
            ids=ids[rows], types=[ObjectType.VEHICLE] * len(vehicles) + [ObjectType.STATIC] * len(statics),
            center=center[rows], heading=heading[rows], length=length[rows], width=width[rows],
            velocity=velocity[rows], acceleration=acceleration[rows]))
        at += n
    return result


assert STEPS_PER_PLAN_POSE * SIM_DT == 0.5
