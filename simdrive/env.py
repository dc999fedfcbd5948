"""`SimDriveEnv`: the gymnasium env on top of `simdrive.world` (simulation) and `simdrive.observe`.

    env = gymnasium.make("simdrive/SimDrive-v0", scene="highway_sparse-001000")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(plan)  # plan: (8, 3) ego-frame poses at 0.5 s

See `docs/env.md` for the spaces, the reward and the termination rules.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import shapely
from gymnasium import spaces
from PIL import Image, ImageDraw

from simdrive.frames import to_local
from simdrive.observe import BevFrame, ObservationConfig, build_observation, observation_space
from simdrive.scenarios import SceneRef, split_scenes
from simdrive.scenarios import scene as scene_ref
from simdrive.types import PLAN_DT, PLAN_POSES, SIM_DT, ObjectType, Snapshot, Trajectory
from simdrive.world.world import World

PROGRESS_SCALE = 10.0  # [m] route progress worth a reward of 1
COLLISION_PENALTY = 10.0
OFFROAD_PENALTY = 10.0
# Plans are bounded so that gymnasium can sample and check them: 250 m covers 4 s at 60 m/s, and
# headings are (x, y, heading) with |heading| <= 250 rad, far beyond any wrap convention.
PLAN_BOUND = np.array([250.0, 250.0, 250.0], dtype=np.float32)
GOAL_TOLERANCE = 5.0  # [m] of route arc length short of its end that counts as the goal reached

# rgb_array frames: ego-centred, forward up, like the BEV observation but larger and in colour.
RENDER_SIZE = 400  # [px] square
RENDER_RESOLUTION = 0.2  # [m / px]: 80 m x 80 m
RENDER_BEHIND = 20.0  # [m] seen behind the ego
_COLOURS = {
    "background": (62, 110, 64), "road": (92, 92, 96), "route": (104, 108, 128), "line": (235, 235, 235),
    "centerline": (160, 160, 170), "vehicle": (60, 120, 220), "static": (200, 90, 40), "ego": (240, 200, 40),
}


class SimDriveEnv(gymnasium.Env):
    """One simdrive scene as a gymnasium episode; the agent re-plans every `replan_steps` 10 Hz steps.

    Action: a plan, `Box(-PLAN_BOUND, PLAN_BOUND, (8, 3), float32)`: 8 poses (x, y, heading) at 0.5 s, 1.0 s, ... 4.0 s
    in the ego frame at planning time (rear axle, x forward, y left). The ego's LQR tracker follows it
    for `replan_steps` steps (0.1 s each) while the traffic reacts.

    Observation: `simdrive.observe.observation_space(observation)` (ego history, objects, map polylines,
    command, optionally a BEV raster).

    Reward of a step:

        reward = progress / progress_scale - collision_penalty * crashed - offroad_penalty * offroad

    with `progress` the metres gained this step along the route (`world.route.project` of the ego's
    rear axle after minus before; negative if the ego falls back), `crashed` the ego having collided
    (`world.crashed`) and `offroad` any corner of the ego box outside the drivable area. Defaults:
    progress_scale 10 m, both penalties 10.

    Episode end: terminated on a collision, off-road, or the goal (the route's arc length reached within
    `goal_tolerance` metres); truncated when the scene's duration has run out (`world.done`) otherwise.

    `reset(seed, options)`: options may carry `scene` (a token, e.g. "highway_sparse-001000") or `split`
    (a split name) for this reset only; otherwise the constructor's `scene` is used, or a scene drawn
    with `self.np_random` from the constructor's split (so `reset(seed=s)` gives the same scene
    everywhere). `snapshot()` gives the current `Snapshot` (privileged: not part of the observation).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1.0 / (5 * SIM_DT)}

    def __init__(self, split: str = "navtest-mini", scene: str | None = None, replan_steps: int = 5,
                 observation: ObservationConfig | dict | None = None, render_mode: str | None = None,
                 progress_scale: float = PROGRESS_SCALE, collision_penalty: float = COLLISION_PENALTY,
                 offroad_penalty: float = OFFROAD_PENALTY, goal_tolerance: float = GOAL_TOLERANCE,
                 traffic: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            modes = self.metadata["render_modes"]
            raise ValueError(f"render_mode must be one of {modes} or None, got {render_mode!r}")
        # Plans change only on whole 10 Hz steps (a fractional interval would drift, as highway-env's does).
        if isinstance(replan_steps, bool) or int(replan_steps) != replan_steps or replan_steps < 1:
            raise ValueError(f"replan_steps must be a whole number of 0.1 s steps >= 1, got {replan_steps!r}")
        if not progress_scale > 0:
            raise ValueError(f"progress_scale must be positive, got {progress_scale!r}")
        self.split = split
        self.scene = scene
        self._scenes = split_scenes(split)
        if scene is not None:
            scene_ref(scene)  # fail now on an unknown token
        self.replan_steps = int(replan_steps)
        if isinstance(observation, dict):
            observation = ObservationConfig.from_dict(observation)
        self.observation_config = observation or ObservationConfig()
        self.render_mode = render_mode
        # one rendered frame per env step
        self.metadata = {**self.metadata, "render_fps": 1.0 / (self.replan_steps * SIM_DT)}
        self.progress_scale = float(progress_scale)
        self.collision_penalty = float(collision_penalty)
        self.offroad_penalty = float(offroad_penalty)
        self.goal_tolerance = float(goal_tolerance)
        self.traffic = traffic  # traffic engine: None for the default ("fast"), or "stock"
        self.observation_space = observation_space(self.observation_config)
        bound = np.broadcast_to(PLAN_BOUND, (PLAN_POSES, 3))
        self.action_space = spaces.Box(-bound, bound, dtype=np.float32)
        self.world: World | None = None
        self._snapshot: Snapshot | None = None
        self._route_position = 0.0
        self._steps = 0

    @classmethod
    def default_config(cls) -> dict[str, Any]:
        """The constructor's defaults (the observation as its dict of defaults)."""
        return {
            "split": "navtest-mini", "scene": None, "replan_steps": 5,
            "observation": ObservationConfig.default_config(), "render_mode": None,
            "progress_scale": PROGRESS_SCALE, "collision_penalty": COLLISION_PENALTY,
            "offroad_penalty": OFFROAD_PENALTY, "goal_tolerance": GOAL_TOLERANCE, "traffic": None,
        }

    # -- gymnasium API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"scene", "split"})
        if unknown:
            raise ValueError(f"unknown reset options: {', '.join(unknown)} (known: scene, split)")
        chosen = self._choose_scene(options)
        self.world = World.build(chosen.family, chosen.seed, **({"traffic": self.traffic} if self.traffic else {}))
        self._steps = 0
        self._route_position = self._project()
        self._snapshot = self.world.snapshot()
        offroad = self._offroad()
        info = self._info(progress=0.0, offroad=offroad)
        return build_observation(self._snapshot, self.observation_config), info

    def step(self, action):
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        poses = np.asarray(action, dtype=np.float64)
        if poses.shape != (PLAN_POSES, 3):
            raise ValueError(f"the action must be a ({PLAN_POSES}, 3) plan of ego-frame poses, "
                             f"got {poses.shape}")
        self.world.execute(Trajectory(poses, dt=PLAN_DT), self.replan_steps)
        self._steps += 1
        before, self._route_position = self._route_position, self._project()
        progress = self._route_position - before
        self._snapshot = self.world.snapshot()
        crashed, offroad = self.world.crashed, self._offroad()
        goal = self._route_position >= self.world.route.arc_length[-1] - self.goal_tolerance
        reward = (progress / self.progress_scale - self.collision_penalty * crashed
                  - self.offroad_penalty * offroad)
        terminated = bool(crashed or offroad or goal)
        truncated = bool(self.world.done and not terminated)
        info = self._info(progress=progress, offroad=offroad, goal=goal)
        obs = build_observation(self._snapshot, self.observation_config)
        return obs, float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array" or self._snapshot is None:
            return None
        return render_frame(self._snapshot)

    def close(self):
        self.world = None
        self._snapshot = None

    # -- helpers ---------------------------------------------------------------------------------
    def snapshot(self) -> Snapshot:
        """The current `Snapshot` (privileged agents read it; it is not in the observation)."""
        if self._snapshot is None:
            raise RuntimeError("call reset() first")
        return self._snapshot

    def _choose_scene(self, options: dict) -> SceneRef:
        if "scene" in options:
            return scene_ref(options["scene"])
        if "split" in options:
            scenes = split_scenes(options["split"])
        elif self.scene is not None:
            return scene_ref(self.scene)
        else:
            scenes = self._scenes
        return scenes[int(self.np_random.integers(len(scenes)))]

    def _project(self) -> float:
        return float(self.world.route.project(self.world.ego.state[:2]))

    def _offroad(self) -> bool:
        corners = self._snapshot.ego.corners()[-1]
        inside = shapely.contains_xy(self.world.map.drivable_area, corners[:, 0], corners[:, 1])
        return not bool(np.all(inside))

    def _info(self, progress: float, offroad: bool, goal: bool = False) -> dict[str, Any]:
        world = self.world
        return {
            "token": world.token, "step": int(world.step_count), "env_step": self._steps,
            "command": int(self._snapshot.command), "crashed": bool(world.crashed), "offroad": bool(offroad),
            "goal": bool(goal), "progress": float(progress), "route_position": float(self._route_position),
            "route_length": float(world.route.arc_length[-1]),
        }


# -- rendering -----------------------------------------------------------------------------------
def render_frame(snapshot: Snapshot, size: int = RENDER_SIZE, resolution: float = RENDER_RESOLUTION,
                 behind: float = RENDER_BEHIND) -> np.ndarray:
    """(size, size, 3) uint8 top-down frame around the ego (forward up): road, lanes, objects, ego."""
    frame = BevFrame(size, size, resolution, behind)
    pose = snapshot.ego_pose
    image = Image.new("RGB", (size, size), _COLOURS["background"])
    draw = ImageDraw.Draw(image)

    def pixels(xy) -> list[float]:  # PIL's flat [x0, y0, x1, y1, ...]; its integers are pixel centres
        return (frame.to_pixels(to_local(xy, pose)) - 0.5).ravel().tolist()

    r = frame.radius
    window = (pose[0] - r, pose[1] - r, pose[0] + r, pose[1] + r)
    area = shapely.clip_by_rect(snapshot.map.drivable_area, *window)
    for polygon in shapely.get_parts(area):
        if isinstance(polygon, shapely.Polygon) and not polygon.is_empty:
            draw.polygon(pixels(shapely.get_coordinates(polygon.exterior)), fill=_COLOURS["road"])
            for hole in polygon.interiors:
                draw.polygon(pixels(shapely.get_coordinates(hole)), fill=_COLOURS["background"])
    box = shapely.box(*window)
    lanes = [lane for lane in snapshot.map.lanes if shapely.intersects(lane.polygon, box)]
    for lane in lanes:
        if lane.on_route:
            for polygon in shapely.get_parts(shapely.clip_by_rect(lane.polygon, *window)):
                if isinstance(polygon, shapely.Polygon) and not polygon.is_empty:
                    draw.polygon(pixels(shapely.get_coordinates(polygon.exterior)), fill=_COLOURS["route"])
    def polyline(points, **style) -> None:
        for piece in _window_runs(points, pose[:2], r):
            draw.line(pixels(piece), **style)

    for lane in lanes:
        polyline(lane.centerline, fill=_COLOURS["centerline"], width=1)
        for line, kind in ((lane.left_boundary, lane.left_line), (lane.right_boundary, lane.right_line)):
            if kind != "none":
                polyline(line, fill=_COLOURS["line"], width=2 if kind.startswith("continuous") else 1)
    polyline(snapshot.route.centerline, fill=_COLOURS["ego"], width=1)
    objects = snapshot.objects
    for corners, kind in zip(objects.corners(), objects.types, strict=True):
        colour = _COLOURS["static" if kind == ObjectType.STATIC else "vehicle"]
        draw.polygon(pixels(corners), fill=colour, outline=(20, 20, 20))
    draw.polygon(pixels(snapshot.ego.corners()[-1]), fill=_COLOURS["ego"], outline=(20, 20, 20))
    return np.asarray(image, dtype=np.uint8).copy()


def _window_runs(points: np.ndarray, center: np.ndarray, radius: float) -> list[np.ndarray]:
    """The runs of a polyline within the square of half-side `radius` around `center`, each with one
    point beyond both ends (so lines leave the frame instead of stopping short)."""
    near = np.all(np.abs(points - center) <= radius, axis=1)
    inside = near.copy()
    inside[:-1] |= near[1:]
    inside[1:] |= near[:-1]
    edges = np.diff(np.concatenate([[0], inside.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [points[a:b] for a, b in zip(starts, stops, strict=True) if b - a >= 2]
