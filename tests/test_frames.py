import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from simdrive import frames

coords = st.floats(-1e3, 1e3, allow_nan=False)
angles = st.floats(-np.pi, np.pi, allow_nan=False)


def test_highway_env_y_down_becomes_y_up():
    assert np.allclose(frames.points_from_hw([3.0, 4.0]), [3.0, -4.0])
    # a vehicle heading "down" the screen (+y_hw, +pi/2 in highway-env) heads -pi/2 in simdrive
    assert np.isclose(frames.heading_from_hw(np.pi / 2), -np.pi / 2)
    # highway-env's lateral +r is the driver's right: a left offset is negative r
    assert frames.lateral_to_hw(1.0) == -1.0


@settings(max_examples=50, deadline=None)
@given(coords, coords, angles)
def test_ego_pose_round_trip(x, y, heading):
    center_hw, heading_hw = frames.ego_pose_to_hw([x, y, heading])
    back = frames.ego_pose_from_hw(center_hw, heading_hw)
    assert np.allclose(back[:2], [x, y], atol=1e-9)
    assert abs(frames.wrap_angle(back[2] - heading)) < 1e-9  # headings come back wrapped to [-pi, pi)


def test_rear_axle_is_behind_the_centre():
    rear = frames.rear_axle_from_center([10.0, 0.0], 0.0)
    assert np.allclose(rear, [10.0 - 1.5, 0.0])
    corners = frames.box_corners(frames.center_from_rear_axle([0.0, 0.0], 0.0), 0.0, 5.0, 2.0)
    assert np.allclose(corners.min(axis=0), [-1.0, -1.0]) and np.allclose(corners.max(axis=0), [4.0, 1.0])


@settings(max_examples=50, deadline=None)
@given(coords, coords, angles, coords, coords)
def test_local_world_round_trip(x, y, heading, px, py):
    pose = np.array([x, y, heading])
    local = frames.to_local([px, py], pose)
    assert np.allclose(frames.to_world(local, pose), [px, py], atol=1e-6)


def test_ego_frame_is_x_forward_y_left():
    pose = np.array([5.0, 5.0, np.pi / 2])  # facing +y
    assert np.allclose(frames.to_local([5.0, 7.0], pose), [2.0, 0.0])
    assert np.allclose(frames.to_local([3.0, 5.0], pose), [0.0, 2.0])  # -x world is to the left
