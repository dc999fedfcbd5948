"""Tests for simdrive.tracker: kinematic bicycle model + nuPlan/NAVSIM LQR tracker."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simdrive.tracker import (
    PLAN_TIMES,
    STATE_ACCEL,
    STATE_HEADING,
    STATE_SPEED,
    STATE_STEER,
    STATE_X,
    STATE_Y,
    BicycleParams,
    LQRParams,
    LQRTracker,
    interpolate_plan,
    plan_to_world,
    principal_value,
    propagate,
    track_plan,
    velocity_curvature_profiles,
    world_to_ego,
    yaw_rate,
)

T = PLAN_TIMES
ZERO = np.zeros(8)


def _state(v=0.0, a=0.0, steer=0.0, pose=(0.0, 0.0, 0.0)):
    return np.array([pose[0], pose[1], pose[2], v, a, steer], dtype=np.float64)


def _errors(plan, state0):
    """Track ``plan`` from ``state0``; return (states, reference, position error per step)."""
    ref = interpolate_plan(plan, state0[:3])
    states = track_plan(state0, plan)
    err = np.hypot(states[:, 0] - ref[:, 0], states[:, 1] - ref[:, 1])
    return states, ref, err


def _stop_plan(v0, decel):
    t_stop = v0 / decel
    x_stop = v0 * t_stop - 0.5 * decel * t_stop**2
    xs = np.where(T < t_stop, v0 * T - 0.5 * decel * T**2, x_stop)
    return np.c_[xs, ZERO, ZERO], x_stop


# ---------------------------------------------------------------------------------------------------------
# Bicycle model
# ---------------------------------------------------------------------------------------------------------


def test_propagate_first_order_lags_exact():
    p = BicycleParams()
    s0 = _state(v=10.0, a=1.0, steer=0.1)
    s1 = propagate(s0, accel_command=4.0, steering_rate_command=0.3, params=p)
    # nuPlan: a' = a + dt/(dt+tau_a) (a_cmd - a) = 1 + (0.1/0.3) * 3 = 2.0
    assert s1[STATE_ACCEL] == pytest.approx(2.0, abs=1e-12)
    # steering: delta' = delta + dt/(dt+tau_s) * rate * dt = 0.1 + (0.1/0.15) * 0.03 = 0.12
    assert s1[STATE_STEER] == pytest.approx(0.12, abs=1e-12)
    # speed integrates the *lagged* acceleration
    assert s1[STATE_SPEED] == pytest.approx(10.0 + 2.0 * 0.1, abs=1e-12)
    # position and heading use the speed, heading and steering at the start of the step
    assert s1[STATE_X] == pytest.approx(1.0, abs=1e-12)
    assert s1[STATE_Y] == pytest.approx(0.0, abs=1e-12)
    assert s1[STATE_HEADING] == pytest.approx(10.0 * math.tan(0.1) / 3.0 * 0.1, abs=1e-12)
    assert yaw_rate(s0, p) == pytest.approx(10.0 * math.tan(0.1) / 3.0, abs=1e-12)


def test_propagate_lag_converges_geometrically():
    p = BicycleParams()
    s = _state(v=20.0)
    accels = []
    for _ in range(5):
        s = propagate(s, 3.0, 0.0, p)
        accels.append(s[STATE_ACCEL])
    gap = 3.0 - np.array(accels)
    np.testing.assert_allclose(gap, 3.0 * (2.0 / 3.0) ** np.arange(1, 6), atol=1e-12)


def test_propagate_heading_direction_and_wrap():
    s = _state(v=10.0, steer=0.2, pose=(1.0, 2.0, math.pi - 0.01))
    s1 = propagate(s, 0.0, 0.0)
    assert s1[STATE_X] == pytest.approx(1.0 + 10.0 * math.cos(math.pi - 0.01) * 0.1)
    assert s1[STATE_Y] == pytest.approx(2.0 + 10.0 * math.sin(math.pi - 0.01) * 0.1)
    # heading crossed +pi and is wrapped to [-pi, pi)
    assert -math.pi <= s1[STATE_HEADING] < 0.0
    expected = principal_value(math.pi - 0.01 + 10.0 * math.tan(0.2) / 3.0 * 0.1)
    assert s1[STATE_HEADING] == pytest.approx(expected)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_propagate_steering_clipped(sign):
    s = _state(v=5.0, steer=sign * 1.0)
    for _ in range(3):
        s = propagate(s, 0.0, sign * 50.0)
        assert abs(s[STATE_STEER]) <= math.pi / 3 + 1e-15
    assert s[STATE_STEER] == pytest.approx(sign * math.pi / 3, abs=1e-15)


def test_propagate_speed_clamped_at_zero():
    s = _state(v=0.1, a=-5.0)
    s1 = propagate(s, -5.0, 0.0)
    assert s1[STATE_SPEED] == 0.0
    assert s1[STATE_ACCEL] == 0.0  # no negative acceleration at zero speed
    assert s1[STATE_X] == pytest.approx(0.01)  # moved with the start-of-step speed
    s2 = propagate(s1, -5.0, 0.0)
    assert s2[STATE_SPEED] == 0.0 and s2[STATE_X] == s1[STATE_X]
    # from standstill a positive command drives forward
    s3 = propagate(s2, 3.0, 0.0)
    assert s3[STATE_ACCEL] == pytest.approx(1.0) and s3[STATE_SPEED] == pytest.approx(0.1)


# ---------------------------------------------------------------------------------------------------------
# Frames and interpolation
# ---------------------------------------------------------------------------------------------------------


def _random_plan(rng):
    return np.c_[np.cumsum(rng.uniform(0, 6, 8)), rng.uniform(-4, 4, 8), rng.uniform(-3, 3, 8)]


def test_plan_to_world_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        plan = _random_plan(rng)
        ego = np.array([rng.uniform(-100, 100), rng.uniform(-100, 100), rng.uniform(-math.pi, math.pi)])
        world = plan_to_world(plan, ego)
        back = world_to_ego(world, ego)
        np.testing.assert_allclose(back[:, :2], plan[:, :2], atol=1e-9)
        np.testing.assert_allclose(principal_value(back[:, 2] - plan[:, 2]), 0.0, atol=1e-12)
        # distances are preserved (rigid transform)
        np.testing.assert_allclose(
            np.linalg.norm(world[:, :2] - ego[:2], axis=1), np.linalg.norm(plan[:, :2], axis=1), atol=1e-9
        )


def test_plan_to_world_known_values():
    plan = np.zeros((8, 3))
    plan[:, 0] = 1.0
    plan[:, 2] = 0.5
    world = plan_to_world(plan, np.array([10.0, 20.0, math.pi / 2]))
    np.testing.assert_allclose(world[:, 0], 10.0, atol=1e-12)
    np.testing.assert_allclose(world[:, 1], 21.0, atol=1e-12)
    np.testing.assert_allclose(world[:, 2], math.pi / 2 + 0.5, atol=1e-12)


def test_interpolate_plan_knots_and_linearity():
    rng = np.random.default_rng(1)
    plan = _random_plan(rng)
    ego = np.array([5.0, -3.0, 2.5])
    ref = interpolate_plan(plan, ego)
    assert ref.shape == (41, 3)
    np.testing.assert_allclose(ref[0], [5.0, -3.0, 2.5], atol=1e-12)
    knots = plan_to_world(plan, ego)
    np.testing.assert_allclose(ref[5::5, :2], knots[:, :2], atol=1e-9)
    np.testing.assert_allclose(principal_value(ref[5::5, 2] - knots[:, 2]), 0.0, atol=1e-9)
    # positions linear between knots: midpoint of the 1.0 s - 1.5 s segment
    np.testing.assert_allclose(ref[12, :2], 0.6 * ref[10, :2] + 0.4 * ref[15, :2], atol=1e-9)
    local = world_to_ego(ref, ego)
    np.testing.assert_allclose(local[2, :2], 0.4 * plan[0, :2], atol=1e-9)


def test_interpolate_plan_heading_unwrapped():
    plan = np.c_[np.arange(1, 9.0), ZERO, ZERO]
    plan[:, 2] = [0.5, 1.5, 2.5, 3.1, -3.1, -2.5, -2.0, -1.5]  # continuous left turn through +pi
    ref = interpolate_plan(plan, np.zeros(3))
    local = world_to_ego(ref, np.zeros(3))
    step = principal_value(np.diff(local[:, 2]))
    assert np.all(step > 0.0)  # always turning left, never the long way round
    assert local[22, 2] == pytest.approx(principal_value(3.1 + 0.4 * (2 * math.pi - 6.2)), abs=1e-9)


def test_interpolate_plan_rotation_invariance():
    rng = np.random.default_rng(2)
    plan = _random_plan(rng)
    ref_a = interpolate_plan(plan, np.zeros(3))
    ego = np.array([30.0, -12.0, -2.0])
    ref_b = world_to_ego(interpolate_plan(plan, ego), ego)
    np.testing.assert_allclose(ref_b[:, :2], ref_a[:, :2], atol=1e-9)
    np.testing.assert_allclose(principal_value(ref_b[:, 2] - ref_a[:, 2]), 0.0, atol=1e-9)


# ---------------------------------------------------------------------------------------------------------
# Profile estimation
# ---------------------------------------------------------------------------------------------------------


def test_profiles_constant_acceleration_exact():
    dt, v0, a = 0.1, 4.0, 1.5
    t = np.arange(41) * dt
    poses = np.c_[v0 * t + 0.5 * a * t**2, np.zeros(41), np.zeros(41)]
    vel, acc, curv, crate = velocity_curvature_profiles(poses, dt)
    assert vel.shape == (40,) and acc.shape == (39,) and curv.shape == (40,) and crate.shape == (39,)
    # nuPlan's model: displacement_k = dt * v_k, so v_k is the mean speed over [k dt, (k+1) dt]
    np.testing.assert_allclose(vel, v0 + a * (t[:-1] + dt / 2), atol=1e-6)
    np.testing.assert_allclose(acc, a, atol=1e-5)
    np.testing.assert_allclose(curv, 0.0, atol=1e-9)


def test_profiles_arc_curvature():
    dt, v, r = 0.1, 10.0, 30.0
    th = v * np.arange(41) * dt / r + 0.7
    poses = np.c_[r * np.sin(th), -r * np.cos(th), th]
    vel, _, curv, _ = velocity_curvature_profiles(poses, dt)
    chord_speed = 2 * r * math.sin(v * dt / r / 2) / dt
    # displacement is projected onto the start heading of each step: cos(half the turn) factor
    np.testing.assert_allclose(vel, chord_speed * math.cos(v * dt / r / 2), rtol=1e-6)
    np.testing.assert_allclose(curv, (v * dt / r) / (vel * dt), rtol=1e-4)


def _loop_profiles(poses, dt=0.1, jerk=1e-4, crate=1e-2):
    """Element-by-element construction of nuPlan's two regularised least-squares fits (pinv solve)."""
    d = np.diff(poses, axis=0)
    m = len(d)
    a = np.zeros((2 * m, m))
    for k in range(m):
        c, s = math.cos(poses[k, 2]), math.sin(poses[k, 2])
        a[2 * k, 0], a[2 * k + 1, 0] = c * dt, s * dt
        for j in range(1, k + 1):
            a[2 * k, j], a[2 * k + 1, j] = c * dt**2, s * dt**2
    reg = np.zeros((m - 2, m))
    for i in range(m - 2):
        reg[i, i + 1], reg[i, i + 2] = -1.0, 1.0
    x = np.linalg.pinv(a.T @ a + jerk * reg.T @ reg) @ a.T @ d[:, :2].reshape(-1)
    vel = x[0] + np.concatenate(([0.0], np.cumsum(x[1:] * dt)))
    b = np.zeros((m, m))
    for k in range(m):
        b[k, 0] = vel[k] * dt
        for j in range(1, k + 1):
            b[k, j] = vel[k] * dt**2
    q = crate * np.eye(m)
    q[0, 0] = 1e-10
    y = principal_value(d[:, 2])
    xk = np.linalg.pinv(b.T @ b + q) @ b.T @ y
    curv = xk[0] + np.concatenate(([0.0], np.cumsum(xk[1:] * dt)))
    return vel, curv


def test_profiles_match_elementwise_construction():
    rng = np.random.default_rng(4)
    for _ in range(10):
        ref = interpolate_plan(_random_plan(rng), rng.uniform(-3, 3, 3))
        vel, _, curv, _ = velocity_curvature_profiles(ref)
        vel_ref, curv_ref = _loop_profiles(ref)
        np.testing.assert_allclose(vel, vel_ref, rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(curv, curv_ref, rtol=1e-6, atol=1e-7)


def test_profiles_backward_plan_negative_velocity():
    t = np.arange(41) * 0.1
    poses = np.c_[-5.0 * t, np.zeros(41), np.zeros(41)]
    vel, *_ = velocity_curvature_profiles(poses)
    np.testing.assert_allclose(vel, -5.0, atol=1e-6)


# ---------------------------------------------------------------------------------------------------------
# LQR against a literal matrix re-derivation of nuPlan's formulas
# ---------------------------------------------------------------------------------------------------------


_DEFAULT_LQR = LQRParams()


def _reference_command(state, reference, step, p=_DEFAULT_LQR, wheelbase=3.0):
    """Straightforward matrix form of nuPlan/NAVSIM LQRTracker.track_trajectory (independent check)."""
    vel, _, curv, _ = velocity_curvature_profiles(reference, p.dt, p.jerk_penalty, p.curvature_rate_penalty)
    rx, ry, rh = reference[step]
    dx, dy = state[0] - rx, state[1] - ry
    x0 = np.array([-dx * np.sin(rh) + dy * np.cos(rh), principal_value(state[2] - rh), state[5]])
    v0 = state[3]
    ref_idx = min(step + p.tracking_horizon, len(vel) - 1)
    v_ref = vel[ref_idx]
    if v_ref <= p.stopping_velocity and v0 <= p.stopping_velocity:
        return -p.stopping_proportional_gain * (v0 - v_ref), 0.0
    b = p.tracking_horizon * p.dt
    accel = -(b * p.q_longitudinal * (v0 - v_ref)) / (b * p.q_longitudinal * b + p.r_longitudinal)
    n = ref_idx - step
    kappas = np.concatenate((curv[step:ref_idx], np.full(p.tracking_horizon - n, curv[ref_idx])))
    vels = v0 + accel * p.dt * np.arange(p.tracking_horizon)
    a_mat, b_mat, g = np.eye(3), np.zeros((3, 1)), np.zeros(3)
    u_mat = np.array([[0.0], [0.0], [p.dt]])
    for v, k in zip(vels, kappas, strict=True):
        m = np.eye(3)
        m[0, 1] = v * p.dt
        m[1, 2] = v * p.dt / wheelbase
        a_mat, b_mat = m @ a_mat, m @ b_mat + u_mat
        g = m @ g + np.array([0.0, -v * k * p.dt, 0.0])
    e = a_mat @ x0 + g
    e[1:] = np.arctan2(np.sin(e[1:]), np.cos(e[1:]))
    q, r = np.diag(p.q_lateral), np.array([[p.r_lateral]])
    u = -np.linalg.inv(b_mat.T @ q @ b_mat + r) @ b_mat.T @ q @ e
    return accel, float(u[0])


def test_command_matches_matrix_formulation():
    rng = np.random.default_rng(3)
    tracker = LQRTracker()
    for trial in range(30):
        plan = _random_plan(rng)
        ego = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-math.pi, math.pi)])
        ref = interpolate_plan(plan, ego)
        for step in (0, 7, 25, 33, 39):
            st_ = np.array(
                [
                    ref[step, 0] + rng.normal(0, 1),
                    ref[step, 1] + rng.normal(0, 1),
                    ref[step, 2] + rng.normal(0, 0.3),
                    rng.uniform(0, 15) if trial % 5 else rng.uniform(0, 0.2),
                    rng.uniform(-2, 2),
                    rng.uniform(-0.5, 0.5),
                ]
            )
            got = tracker.command(st_, ref, step)
            want = _reference_command(st_, ref, step)
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def test_command_cache_follows_new_reference():
    tracker = LQRTracker()
    s = _state(v=10.0)
    ref_a = interpolate_plan(np.c_[10 * T, ZERO, ZERO], s[:3])
    ref_b = interpolate_plan(np.c_[5 * T, ZERO, ZERO], s[:3])
    a_a, _ = tracker.command(s, ref_a, 0)
    a_b, _ = tracker.command(s, ref_b, 0)
    assert a_a == pytest.approx(0.0, abs=1e-6)
    assert a_b < -3.0
    tracker.set_reference(ref_a)
    assert tracker.command(s, None, 0)[0] == pytest.approx(a_a)


# ---------------------------------------------------------------------------------------------------------
# Closed-loop tracking (open-loop world, no traffic)
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("v", [3.0, 10.0, 25.0])
def test_straight_constant_speed(v):
    states, _, err = _errors(np.c_[v * T, ZERO, ZERO], _state(v=v))
    assert err.max() < 0.01  # measured: 0.0
    np.testing.assert_allclose(states[:, STATE_SPEED], v, atol=1e-6)
    np.testing.assert_allclose(states[:, STATE_Y], 0.0, atol=1e-9)


def test_straight_accelerating():
    plan = np.c_[5 * T + 0.75 * T**2, ZERO, ZERO]  # 5 -> 11 m/s at 1.5 m/s^2
    states, _, err = _errors(plan, _state(v=5.0, a=1.5))
    assert err.mean() < 0.35 and err.max() < 0.8  # measured: mean 0.28, max 0.73
    assert np.all(np.diff(states[:, STATE_SPEED]) > 0.0)
    assert states[-1, STATE_SPEED] > 10.0
    # starting without the acceleration: the speed loop lags more
    _, _, err0 = _errors(plan, _state(v=5.0))
    assert err0.mean() < 0.6 and err0.max() < 1.1  # measured: mean 0.51, max 1.05


def test_straight_decelerating():
    plan = np.c_[15 * T - T**2, ZERO, ZERO]  # 15 -> 7 m/s at -2 m/s^2
    states, _, err = _errors(plan, _state(v=15.0, a=-2.0))
    assert err.mean() < 0.45 and err.max() < 1.0  # measured: mean 0.37, max 0.97
    assert np.all(np.diff(states[:, STATE_SPEED]) < 0.0)
    assert 7.0 < states[-1, STATE_SPEED] < 8.5


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_curved_arc(side):
    r, v = 30.0, 10.0
    th = v * T / r
    plan = np.c_[r * np.sin(th), side * r * (1 - np.cos(th)), side * th]
    steady_steer = side * math.atan(3.0 / r)
    states, _, err = _errors(plan, _state(v=v, steer=steady_steer))
    assert err.mean() < 0.25 and err.max() < 0.35  # measured: mean 0.21, max 0.28
    radial = np.hypot(states[:, 0], states[:, 1] - side * r) - r
    assert np.abs(radial).max() < 0.2  # measured: 0.17
    # entering the arc with a straight wheel: the LQR settles with overshoot (NAVSIM behaviour)
    _, _, err0 = _errors(plan, _state(v=v))
    assert err0.mean() < 1.0 and err0.max() < 1.5  # measured: mean 0.86, max 1.34


def test_lane_change():
    v = 10.0
    y = 3.5 * (1 - np.cos(np.pi * T / 4)) / 2
    heading = np.arctan2(3.5 * np.pi / 8 * np.sin(np.pi * T / 4), v)
    states, ref, err = _errors(np.c_[v * T, y, heading], _state(v=v))
    assert err.mean() < 0.3 and err.max() < 0.45  # measured: mean 0.24, max 0.41
    assert abs(states[-1, STATE_Y] - 3.5) < 0.4
    assert np.abs(states[:, STATE_STEER]).max() < 0.1


def test_rotation_invariance_of_tracking():
    r, v = 25.0, 8.0
    th = v * T / r
    plan = np.c_[r * np.sin(th), r * (1 - np.cos(th)), th]
    a = track_plan(_state(v=v, a=0.3, steer=0.05), plan)
    pose = (123.0, -45.0, 2.9)
    b = track_plan(_state(v=v, a=0.3, steer=0.05, pose=pose), plan)
    b_local = world_to_ego(b[:, :3], np.array(pose))
    np.testing.assert_allclose(b_local[:, :2], a[:, :2], atol=1e-8)
    np.testing.assert_allclose(principal_value(b_local[:, 2] - a[:, 2]), 0.0, atol=1e-9)
    np.testing.assert_allclose(b[:, 3:], a[:, 3:], atol=1e-9)


def test_stop_at_origin_from_rest():
    states, _, err = _errors(np.zeros((8, 3)), _state(v=0.0))
    np.testing.assert_array_equal(states[:, STATE_SPEED], 0.0)
    assert err.max() == 0.0


def test_stop_from_creeping_speed():
    states, _, _ = _errors(np.zeros((8, 3)), _state(v=0.15))
    v = states[:, STATE_SPEED]
    assert np.all(v >= 0.0) and np.all(np.diff(v) <= 0.0)
    assert v[-1] < 0.03  # P controller: v decays ~exp(-0.5 t) after the accel lag
    assert states[-1, STATE_X] < 0.3


def test_decelerate_to_stop():
    plan, x_stop = _stop_plan(3.0, 1.5)  # stop at 3 m after 2 s, then hold
    states, _, err = _errors(plan, _state(v=3.0, a=-1.5))
    v = states[:, STATE_SPEED]
    assert np.all(v >= 0.0) and np.all(np.diff(v) <= 1e-12)
    assert v[-1] < 0.1  # measured 0.07: the stopping P controller creeps to rest
    assert np.all(np.diff(states[:, STATE_X]) >= 0.0)  # no reversing
    assert 0.0 < states[-1, STATE_X] - x_stop < 0.8  # measured overshoot: 0.74 m
    assert err.mean() < 0.45  # measured: mean 0.38, max 0.74


def test_backward_plan_stops_without_reversing():
    states, _, _ = _errors(np.c_[-5 * T, ZERO, ZERO], _state(v=5.0))
    assert np.all(states[:, STATE_SPEED] >= 0.0)
    assert np.all(np.diff(states[:, STATE_X]) >= 0.0)
    assert states[-1, STATE_SPEED] == 0.0


# ---------------------------------------------------------------------------------------------------------
# Property: speed never negative, steering bounded, no reversing
# ---------------------------------------------------------------------------------------------------------

_coord = st.floats(-40.0, 40.0, allow_nan=False)
_angle = st.floats(-math.pi, math.pi, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(
    plan=st.lists(st.tuples(_coord, _coord, _angle), min_size=8, max_size=8),
    v0=st.floats(0.0, 25.0),
    a0=st.floats(-4.0, 3.0),
    steer0=st.floats(-1.0, 1.0),
    heading0=_angle,
)
def test_property_speed_never_negative(plan, v0, a0, steer0, heading0):
    s0 = _state(v=v0, a=a0, steer=steer0, pose=(3.0, -7.0, heading0))
    states = track_plan(s0, np.array(plan))
    assert np.all(np.isfinite(states))
    assert np.all(states[:, STATE_SPEED] >= 0.0)
    assert np.all(np.abs(states[1:, STATE_STEER]) <= math.pi / 3 + 1e-12)
    # motion is always along the start-of-step heading (no reversing)
    d = np.diff(states[:, :2], axis=0)
    h = states[:-1, STATE_HEADING]
    along = d[:, 0] * np.cos(h) + d[:, 1] * np.sin(h)
    assert np.all(along >= -1e-9)
    # states at zero speed never carry a negative acceleration
    stopped = states[1:, STATE_SPEED] == 0.0
    assert np.all(states[1:, STATE_ACCEL][stopped] >= 0.0)
