"""The sensor DiffVLA's inputs: NAVSIM's sensors rendered from a `Snapshot` (`simdrive.sensors`), in the form the
network reads (numpy only, no torch).

- `images`: the three front cameras (cam_l0, cam_f0, cam_r0: NAVSIM's TransFuser and Senna read these) rendered at
  160 x 90 (1/12 of nuPlan's 1920 x 1080), RGB uint8.
- `lidar`: the merged LiDAR cloud of now and of 0.5 s ago (NAVSIM's history frame 2, moved into the current ego
  frame by the ego's own pose history, NAVSIM's `EgoStatus.ego_pose`) as binary bird's-eye-view channels on the
  dense branch's grid (`BEV_FRAME`: 128 x 128 cells of 0.5 m, x from -16 to +48 m, y from -32 to +32 m): which
  cells hold ground returns (the rig's LiDAR does not tell road from grass: the cameras do), returns above the
  ground by height band and by intensity (the rig's materials), and obstacle returns 0.5 s ago. A point histogram
  as TransFuser's, split by height and intensity instead of counted.

`model_inputs` reads NAVSIM's `AgentInput` (simdrive.sensors.navsim) and nothing else: the cameras, the LiDAR and
the ego statuses (velocity, acceleration, driving command, past poses) are all the sensor model ever sees.
"""

from __future__ import annotations

import numpy as np

from simdrive.sensors import SensorConfig
from simdrive.sensors.lidar import INTENSITY
from simdrive.sensors.scene import Semantic

from .config import BEV_BEHIND, BEV_RESOLUTION, BEV_SIZE
from .features import prompt_text, tokenize

SENSOR_CAMERAS = ("cam_l0", "cam_f0", "cam_r0")
IMAGE_WIDTH, IMAGE_HEIGHT = 160, 90
LIDAR_CHANNELS = ("ground", "low", "mid", "high", "vehicle", "static", "light", "obstacles_0.5s_ago")
GROUND_Z = 0.05  # [m] returns below this are the ground's (the road is z = 0; curbs are not cast)
HEIGHT_BANDS = (1.0, 2.0)  # [m] low < 1.0 <= mid < 2.0 <= high (vehicles 1.6 m, light heads 4-5 m)
PAST_INDEX = 2  # NAVSIM history frame of the second cloud: 0.5 s ago
SENSOR_SPEC = {
    "images": ((len(SENSOR_CAMERAS), IMAGE_HEIGHT, IMAGE_WIDTH, 3), "uint8"),
    "lidar": ((len(LIDAR_CHANNELS), BEV_SIZE, BEV_SIZE), "uint8"),  # {0, 1}
}
# what the sensor agent asks the harness to render: the two history frames (the cameras of frame 2 go unused)
SENSOR_CONFIG = SensorConfig(width=IMAGE_WIDTH, height=IMAGE_HEIGHT, cameras=SENSOR_CAMERAS, lidar=True,
                             frames=(PAST_INDEX, 3))


def _material(intensity: np.ndarray, semantic: Semantic) -> np.ndarray:
    return np.abs(intensity - INTENSITY[semantic]) < 1.0


def lidar_cells(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) indices of the BEV cells of lidar-frame points (N, >=2), and which points fall in the grid."""
    row = np.floor(BEV_SIZE - (points[:, 0] + BEV_BEHIND) / BEV_RESOLUTION).astype(np.int64)
    col = np.floor(BEV_SIZE / 2 - points[:, 1] / BEV_RESOLUTION).astype(np.int64)
    inside = (row >= 0) & (row < BEV_SIZE) & (col >= 0) & (col < BEV_SIZE)
    return np.stack([row, col]), inside


def lidar_bev(points: np.ndarray, past_points: np.ndarray | None = None) -> np.ndarray:
    """(len(LIDAR_CHANNELS), 128, 128) uint8 {0, 1} from the current cloud (N, 6) and the past one already in the
    current ego frame (M, 6) (None: that channel stays empty)."""
    bev = np.zeros((len(LIDAR_CHANNELS), BEV_SIZE, BEV_SIZE), np.uint8)
    z, intensity = points[:, 2], points[:, 3]
    ground = z < GROUND_Z
    masks = {
        "ground": ground,
        "low": ~ground & (z < HEIGHT_BANDS[0]),
        "mid": ~ground & (z >= HEIGHT_BANDS[0]) & (z < HEIGHT_BANDS[1]),
        "high": ~ground & (z >= HEIGHT_BANDS[1]),
        "vehicle": ~ground & _material(intensity, Semantic.VEHICLE),
        "static": ~ground & _material(intensity, Semantic.STATIC),
        "light": ~ground & _material(intensity, Semantic.TRAFFIC_LIGHT),
    }
    cells, inside = lidar_cells(points)
    for name, mask in masks.items():
        keep = mask & inside
        bev[LIDAR_CHANNELS.index(name), cells[0, keep], cells[1, keep]] = 1
    if past_points is not None and len(past_points):
        obstacle = (past_points[:, 2] >= GROUND_Z) & (past_points[:, 2] < HEIGHT_BANDS[1])
        cells, inside = lidar_cells(past_points)
        keep = obstacle & inside
        bev[LIDAR_CHANNELS.index("obstacles_0.5s_ago"), cells[0, keep], cells[1, keep]] = 1
    return bev


def _from_local(points: np.ndarray, pose) -> np.ndarray:
    """Points (N, 2) of a frame whose ego pose in the current ego frame is `pose` (x, y, heading) -> current frame."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return points @ np.array([[c, s], [-s, c]]) + np.asarray(pose[:2], np.float64)


def model_inputs(agent_input) -> dict[str, np.ndarray]:
    """Everything the sensor model reads, from NAVSIM's `AgentInput` alone (`simdrive.sensors.to_agent_input` of
    `SENSOR_CONFIG`'s frames): `SENSOR_SPEC`'s images and LiDAR channels, and the ego status, command and prompt
    in the ground-truth model's layout (features.py; the same numbers, as NAVSIM's ego statuses carry them)."""
    now, past = agent_input.lidars[-1].lidar_pc, agent_input.lidars[PAST_INDEX].lidar_pc
    if now is None or past is None:
        raise ValueError("the sensor DiffVLA needs the LiDAR of history frames 2 and 3 (SENSOR_CONFIG)")
    past_points = past.T.astype(np.float64)  # NAVSIM's (6, N) -> (N, 6)
    past_points[:, :2] = _from_local(past_points[:, :2], agent_input.ego_statuses[PAST_INDEX].ego_pose.astype(
        np.float64))
    cameras = agent_input.cameras[-1]
    images = np.stack([getattr(cameras, name).image for name in SENSOR_CAMERAS])
    statuses = agent_input.ego_statuses
    command = int(np.argmax(statuses[-1].driving_command))
    ego_status = np.concatenate([np.concatenate([s.ego_velocity, s.ego_acceleration, s.driving_command]) for s in
                                 statuses]).astype(np.float32)
    return {"images": np.ascontiguousarray(images, dtype=np.uint8),
            "lidar": lidar_bev(now.T.astype(np.float64), past_points),
            "ego_status": ego_status, "command": np.int64(command),
            "prompt": tokenize(prompt_text(command, float(statuses[-1].ego_velocity[0])))}


def sensor_inputs(snapshot) -> dict[str, np.ndarray]:
    """The rendered sensors of one snapshot as `SENSOR_SPEC` arrays (no batch axis): `model_inputs` of the
    snapshot's `AgentInput`, as an agent asking for SENSOR_CONFIG gets it."""
    from simdrive.sensors import render_sensors, to_agent_input

    arrays = model_inputs(to_agent_input(snapshot, render_sensors(snapshot, SENSOR_CONFIG)))
    return {key: arrays[key] for key in SENSOR_SPEC}


__all__ = ["IMAGE_HEIGHT", "IMAGE_WIDTH", "LIDAR_CHANNELS", "SENSOR_CAMERAS", "SENSOR_CONFIG", "SENSOR_SPEC",
           "lidar_bev", "lidar_cells", "model_inputs", "sensor_inputs"]
