"""Closed-loop execution of an agent on one scene: plan every 0.5 s, track at 10 Hz, traffic reacts."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import shapely

from simdrive.agents.base import Agent, SceneInfo
from simdrive.observe import ObservationConfig, build_observation
from simdrive.scenarios import SceneRef
from simdrive.types import STEPS_PER_PLAN_POSE, EgoStates, Snapshot, Trajectory
from simdrive.world import World
from simdrive.world.human import HumanLog, record_human

# Which observation keys each declared agent input brings.
INPUT_KEYS = {
    "ego_history": ("ego_history",),
    "objects": ("objects", "objects_mask"),
    "map": ("map_polylines", "map_features", "map_mask"),
    "command": ("command",),
    "route": ("route", "route_mask"),  # the route's lanes as one ego-frame polyline (simdrive.observe)
    "bev": ("bev",),
    "scene": (),  # the snapshot itself, without the human's future (agents that build their own features)
    "cameras": (),  # with "lidar": `sensors` (simdrive.sensors.SensorInput) and its NAVSIM view `agent_input`
    "lidar": (),
}


def sensor_config(agent: Agent):
    """What an agent's sensors render: its `sensors` (a `simdrive.sensors.SensorConfig`; default: eight cameras at
    240 x 135 and the LiDAR, the current frame), keeping the cameras only if it asks for "cameras" and the LiDAR
    only if it asks for "lidar"."""
    from simdrive.sensors import SensorConfig

    config = getattr(agent, "sensors", None) or SensorConfig()
    return replace(config, cameras=config.cameras if "cameras" in agent.inputs else (),
                   lidar=config.lidar and "lidar" in agent.inputs)


def agent_observation(snapshot: Snapshot, agent: Agent, config: ObservationConfig | None = None) -> dict:
    config = config or ObservationConfig()
    if "bev" in agent.inputs and not config.bev:
        config = replace(config, bev=True)
    if config.route != ("route" in agent.inputs):  # the lane search costs, and only route followers read it
        config = replace(config, route="route" in agent.inputs)
    keys = [key for name in agent.inputs for key in INPUT_KEYS[name]]
    full = build_observation(snapshot, config) if keys else {}
    observation = {key: full[key] for key in keys}
    if agent.privileged:
        observation["snapshot"] = snapshot
    elif "scene" in agent.inputs:
        observation["snapshot"] = replace(snapshot, human_future=None)
    if {"cameras", "lidar"} & agent.inputs:  # rendered only for agents that ask
        from simdrive.sensors import render_sensors, to_agent_input

        sensors = render_sensors(snapshot, sensor_config(agent))
        observation["sensors"] = sensors
        observation["agent_input"] = to_agent_input(snapshot, sensors)
    return observation


@dataclass(frozen=True)
class ClosedLoopResult:
    token: str
    agent: str
    ego: EgoStates  # from t = 0 to the last simulated step
    plans: tuple[Trajectory, ...]
    collision_step: int | None  # first step with a highway-env collision of the ego
    offroad_step: int | None  # first step with an ego corner outside the drivable area
    progress: float  # [m] along the route
    route_length: float  # [m] from the start position to the route's end


def run_closed_loop(scene: SceneRef, agent: Agent, replan_steps: int = STEPS_PER_PLAN_POSE, traffic: str | None = None,
                    human_log: HumanLog | None = None, stop_on_collision: bool = False,
                    plan_time_limit: float | None = None) -> ClosedLoopResult:
    """Drive `scene` with `agent` to its end. With `plan_time_limit`, its reset and each plan run within that many
    seconds and each plan is checked, as `simdrive eval` runs them: a failure raises the runner's AgentFailure."""
    world = World.from_scene(scene, **({"traffic": traffic} if traffic else {}))
    if agent.privileged and human_log is None:
        human_log = record_human(world)
    info = SceneInfo(scene.token, scene.family, scene.seed)
    if plan_time_limit is None:
        plan_of = agent.plan
        agent.reset(info)
    else:
        from simdrive.eval.execute import call_agent, reset_agent  # the eval floor sits above this module

        def plan_of(observation):
            return call_agent(agent, observation, plan_time_limit)

        reset_agent(agent, info, plan_time_limit)
    start = float(world.route.project(world.ego.state[:2]))
    plans, collision_step, offroad_step = [], None, None
    first_step = world.step_count
    while not world.done:
        future = human_log.future(world.step_count, world.ego.state[:3], motion_headings=True) if human_log else None
        snapshot = world.snapshot(future)
        plan = plan_of(agent_observation(snapshot, agent))
        plans.append(plan)
        world.set_plan(plan)
        for _ in range(replan_steps):
            world.step()
            corners = world.history().corners()[-1]
            if offroad_step is None and not shapely.contains_xy(world.map.drivable_area, corners).all():
                offroad_step = world.step_count
            if collision_step is None and world.crashed:
                collision_step = world.step_count
            if world.done:
                break
        if stop_on_collision and collision_step is not None:
            break
    progress = float(world.route.project(world.ego.state[:2])) - start
    return ClosedLoopResult(
        token=scene.token, agent=agent.name, ego=world.ego_record.states(first_step), plans=tuple(plans),
        collision_step=collision_step, offroad_step=offroad_step, progress=progress,
        route_length=float(world.route.arc_length[-1]) - start,
    )


def position_errors(tracked: EgoStates, reference: EgoStates) -> np.ndarray:
    """Distances between rear-axle positions at equal steps."""
    count = min(len(tracked), len(reference))
    return np.linalg.norm(tracked.pose[:count, :2] - reference.pose[:count, :2], axis=1)
