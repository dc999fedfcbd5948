"""The one place where highway-env's frame meets simdrive's.

highway-env draws on a screen: y points down, headings turn clockwise, and a vehicle is referenced at
the centre of its box. simdrive uses a right-handed frame (x forward / y left in the ego frame, y up in
the world frame), headings counter-clockwise, SI units, and references the ego at its rear axle.
Every conversion between the two goes through this module.
"""

from __future__ import annotations

import numpy as np

# simdrive's ego car (epdms.md section 1): 5.0 m x 2.0 m, wheelbase 3.0 m, rear axle 1.0 m ahead of the
# rear bumper, hence its box centre 1.5 m ahead of the rear axle.
EGO_LENGTH = 5.0
EGO_WIDTH = 2.0
EGO_WHEELBASE = 3.0
EGO_REAR_OVERHANG = 1.0
REAR_AXLE_TO_CENTER = EGO_LENGTH / 2 - EGO_REAR_OVERHANG


def wrap_angle(angle):
    """Angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def points_from_hw(xy_hw) -> np.ndarray:
    """highway-env positions (..., 2) -> simdrive world positions (..., 2)."""
    xy = np.array(xy_hw, dtype=np.float64)
    xy[..., 1] *= -1.0
    return xy


def points_to_hw(xy) -> np.ndarray:
    """simdrive world positions (..., 2) -> highway-env positions (..., 2); the flip is its own inverse."""
    return points_from_hw(xy)


def heading_from_hw(heading_hw):
    return wrap_angle(-np.asarray(heading_hw, dtype=np.float64))


def heading_to_hw(heading):
    return -np.asarray(heading, dtype=np.float64)


def lateral_to_hw(lateral_left):
    """A lateral offset to the left in simdrive is a negative highway-env lane coordinate r."""
    return -np.asarray(lateral_left, dtype=np.float64)


def rear_axle_from_center(center_xy, heading) -> np.ndarray:
    """Ego box centre -> rear-axle position, both in simdrive's frame."""
    heading = np.asarray(heading, dtype=np.float64)
    offset = REAR_AXLE_TO_CENTER * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return np.asarray(center_xy, dtype=np.float64) - offset


def center_from_rear_axle(rear_xy, heading) -> np.ndarray:
    heading = np.asarray(heading, dtype=np.float64)
    offset = REAR_AXLE_TO_CENTER * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return np.asarray(rear_xy, dtype=np.float64) + offset


def ego_pose_from_hw(center_hw, heading_hw) -> np.ndarray:
    """A highway-env ego (centre, y-down) -> simdrive rear-axle pose (x, y, heading)."""
    heading = heading_from_hw(heading_hw)
    rear = rear_axle_from_center(points_from_hw(center_hw), heading)
    return np.array([rear[0], rear[1], heading], dtype=np.float64)


def ego_pose_to_hw(pose) -> tuple[np.ndarray, float]:
    """simdrive rear-axle pose (x, y, heading) -> highway-env centre position and heading."""
    center = center_from_rear_axle(np.asarray(pose[:2], dtype=np.float64), pose[2])
    return points_to_hw(center), float(heading_to_hw(pose[2]))


def to_local(points, pose) -> np.ndarray:
    """World points (..., 2) into the frame of `pose` (x, y, heading): x forward, y left."""
    pose = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = np.asarray(points, dtype=np.float64) - pose[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def to_world(points, pose) -> np.ndarray:
    """Points (..., 2) in the frame of `pose` into the world."""
    pose = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    p = np.asarray(points, dtype=np.float64)
    return np.stack([c * p[..., 0] - s * p[..., 1] + pose[0], s * p[..., 0] + c * p[..., 1] + pose[1]], axis=-1)


def poses_to_local(poses, pose) -> np.ndarray:
    """World poses (..., 3) into the frame of `pose`."""
    poses = np.asarray(poses, dtype=np.float64)
    xy = to_local(poses[..., :2], pose)
    return np.concatenate([xy, wrap_angle(poses[..., 2:3] - pose[2])], axis=-1)


def poses_to_world(poses, pose) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    xy = to_world(poses[..., :2], pose)
    return np.concatenate([xy, wrap_angle(poses[..., 2:3] + pose[2])], axis=-1)


def box_corners(center_xy, heading, length, width) -> np.ndarray:
    """Corners (..., 4, 2) of boxes, counter-clockwise from front-left."""
    center_xy = np.asarray(center_xy, dtype=np.float64)
    heading = np.asarray(heading, dtype=np.float64)
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    half_l = np.asarray(length, dtype=np.float64)[..., None] / 2 * np.array([1, -1, -1, 1])
    half_w = np.asarray(width, dtype=np.float64)[..., None] / 2 * np.array([1, 1, -1, -1])
    x = center_xy[..., 0:1] + c * half_l - s * half_w
    y = center_xy[..., 1:2] + s * half_l + c * half_w
    return np.stack([x, y], axis=-1)
