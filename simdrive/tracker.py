"""Ego motion: kinematic bicycle model and LQR trajectory tracker (NAVSIM / nuPlan settings).

This module re-implements, in plain numpy, the controller pipeline NAVSIM uses to turn a plan into the
ego's simulated motion (``PDMSimulator`` = ``BatchLQRTracker`` + ``BatchKinematicBicycleModel``, which
follow nuPlan's ``LQRTracker`` and ``KinematicBicycleModel``):

1. The plan (8 ego-frame poses at 0.5 s spacing) is turned into world-frame reference poses at 0.1 s,
   index 0 being the current ego pose (:func:`interpolate_plan`).
2. From the reference poses a velocity profile and a curvature profile are estimated once, by two
   regularised least-squares fits (jerk penalty, curvature-rate penalty), as nuPlan's
   ``get_velocity_curvature_profiles_with_derivatives_from_poses`` (:func:`velocity_curvature_profiles`).
3. Each 0.1 s step the tracker (:class:`LQRTracker`) computes an acceleration and a steering-rate command:
   a one-step longitudinal LQR on the speed error ``tracking_horizon`` steps ahead (acceleration held
   constant over the horizon), then a one-step lateral LQR on [lateral error, heading error, steering
   angle] over the horizon's linear time-varying dynamics with curvature feed-forward; below the
   stopping velocity (both ego and reference) a proportional stopping controller replaces both.
4. The bicycle model (:func:`propagate`) applies first-order lags to the commands and forward-Euler
   integrates the state.

**simdrive deviation from nuPlan/NAVSIM:** :func:`propagate` clamps the speed at zero (the vehicle never
reverses) and, when the clamp is active, the stored acceleration is set to ``max(acceleration, 0)``.
nuPlan has no such clamp.

State vector (float64, world frame, rear axle):
``[x, y, heading, speed, acceleration, steering_angle]`` (see the ``STATE_*`` indices).

Per-step cost: :meth:`LQRTracker.command` caches the per-reference profiles, keyed on the identity of the
reference array (``reference is self.reference``); the first call with a new array (or an explicit
:meth:`LQRTracker.set_reference`) pays for the two least-squares fits (~0.15 ms), every later call is
scalar arithmetic only. Do not modify a reference array in place after passing it: build a new array
(or call ``set_reference`` again).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "BicycleParams",
    "LQRParams",
    "STATE_X",
    "STATE_Y",
    "STATE_HEADING",
    "STATE_SPEED",
    "STATE_ACCEL",
    "STATE_STEER",
    "PLAN_TIMES",
    "principal_value",
    "propagate",
    "yaw_rate",
    "plan_to_world",
    "world_to_ego",
    "interpolate_plan",
    "velocity_curvature_profiles",
    "LQRTracker",
    "track_plan",
]

STATE_X, STATE_Y, STATE_HEADING, STATE_SPEED, STATE_ACCEL, STATE_STEER = range(6)

#: Times [s] of the 8 plan poses, relative to the planning time.
PLAN_TIMES = np.arange(1, 9, dtype=np.float64) * 0.5

# nuPlan's INITIAL_CURVATURE_PENALTY: small regulariser on the initial curvature of the curvature fit.
_INITIAL_CURVATURE_PENALTY = 1e-10
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class BicycleParams:
    """Kinematic bicycle model parameters (nuPlan ``KinematicBicycleModel`` defaults, simdrive wheelbase)."""

    wheelbase: float = 3.0  # [m]
    max_steering_angle: float = math.pi / 3  # [rad]
    accel_time_constant: float = 0.2  # [s] first-order lag on acceleration
    steering_time_constant: float = 0.05  # [s] first-order lag on steering angle
    dt: float = 0.1  # [s] integration step


@dataclass(frozen=True)
class LQRParams:
    """LQR tracker parameters (NAVSIM ``BatchLQRTracker`` defaults)."""

    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)  # [lateral error, heading error, steering angle]
    r_lateral: float = 1.0
    tracking_horizon: int = 10  # [steps]
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    stopping_proportional_gain: float = 0.5
    stopping_velocity: float = 0.2  # [m/s]
    dt: float = 0.1  # [s] discretisation time of the reference and of the LQR dynamics


def principal_value(angle):
    """Wrap an angle (scalar or array) to [-pi, pi), as nuPlan's ``principal_value``."""
    return (angle + np.pi) % _TWO_PI - np.pi


def _wrap(angle: float) -> float:
    """Scalar angle wrap to [-pi, pi] via atan2 (as NAVSIM's lateral LQR does)."""
    return math.atan2(math.sin(angle), math.cos(angle))


# --------------------------------------------------------------------------------------------------------
# Kinematic bicycle model
# --------------------------------------------------------------------------------------------------------


def yaw_rate(state: np.ndarray, params: BicycleParams = BicycleParams()) -> float:
    """Yaw rate [rad/s] of the rear-axle kinematic bicycle: speed * tan(steering) / wheelbase."""
    return float(state[STATE_SPEED] * math.tan(state[STATE_STEER]) / params.wheelbase)


def propagate(
    state: np.ndarray,
    accel_command: float,
    steering_rate_command: float,
    params: BicycleParams = BicycleParams(),
) -> np.ndarray:
    """Advance the bicycle state by one ``params.dt`` step (nuPlan's discretisation).

    Commands pass through first-order lags (backward-Euler form, as nuPlan ``_update_commands``):
    ``a' = a + dt / (dt + tau_a) * (a_cmd - a)`` and the steering angle moves by
    ``dt / (dt + tau_s) * steering_rate_command * dt``. Then forward Euler with the *current* speed,
    heading and steering angle for x, y, heading; ``speed' = speed + a' * dt``; the new steering angle is
    clipped to +-max_steering_angle; the heading is wrapped to [-pi, pi).

    simdrive: the speed is clamped at 0 (no reversing); when clamped, a negative acceleration is set to 0.
    """
    dt = params.dt
    x, y, heading, speed, accel, steer = (float(v) for v in state[:6])

    updated_accel = accel + dt / (dt + params.accel_time_constant) * (float(accel_command) - accel)
    updated_steering_rate = dt / (dt + params.steering_time_constant) * float(steering_rate_command)

    new_x = x + speed * math.cos(heading) * dt
    new_y = y + speed * math.sin(heading) * dt
    new_heading = heading + speed * math.tan(steer) / params.wheelbase * dt
    new_heading = (new_heading + math.pi) % _TWO_PI - math.pi
    new_speed = speed + updated_accel * dt
    if new_speed <= 0.0:
        new_speed = 0.0
        if updated_accel < 0.0:
            updated_accel = 0.0
    max_steer = params.max_steering_angle
    new_steer = min(max(steer + updated_steering_rate * dt, -max_steer), max_steer)

    out = np.empty(6, dtype=np.float64)
    out[0] = new_x
    out[1] = new_y
    out[2] = new_heading
    out[3] = new_speed
    out[4] = updated_accel
    out[5] = new_steer
    return out


# --------------------------------------------------------------------------------------------------------
# Frames and interpolation
# --------------------------------------------------------------------------------------------------------


def plan_to_world(plan_ego: np.ndarray, ego_pose_world: np.ndarray) -> np.ndarray:
    """Ego-frame poses (N,3) -> world-frame poses (N,3); headings wrapped to [-pi, pi)."""
    plan = np.asarray(plan_ego, dtype=np.float64)
    x0, y0, h0 = (float(v) for v in np.asarray(ego_pose_world, dtype=np.float64)[:3])
    c, s = math.cos(h0), math.sin(h0)
    out = np.empty_like(plan)
    out[:, 0] = x0 + c * plan[:, 0] - s * plan[:, 1]
    out[:, 1] = y0 + s * plan[:, 0] + c * plan[:, 1]
    out[:, 2] = principal_value(h0 + plan[:, 2])
    return out


def world_to_ego(poses_world: np.ndarray, ego_pose_world: np.ndarray) -> np.ndarray:
    """World-frame poses (N,3) -> ego frame of ``ego_pose_world``; headings wrapped to [-pi, pi)."""
    poses = np.asarray(poses_world, dtype=np.float64)
    x0, y0, h0 = (float(v) for v in np.asarray(ego_pose_world, dtype=np.float64)[:3])
    c, s = math.cos(h0), math.sin(h0)
    dx = poses[:, 0] - x0
    dy = poses[:, 1] - y0
    out = np.empty_like(poses)
    out[:, 0] = c * dx + s * dy
    out[:, 1] = -s * dx + c * dy
    out[:, 2] = principal_value(poses[:, 2] - h0)
    return out


def interpolate_plan(plan_ego: np.ndarray, ego_pose_world: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """World-frame reference poses at t = 0, dt, ..., 4.0 s ((41,3) for dt = 0.1).

    Index 0 is the current ego pose; the 8 plan poses sit at t = 0.5, ..., 4.0 s. Positions are linear in
    time between knots; headings are unwrapped along [0, h_1, ..., h_8] and interpolated linearly (as
    nuPlan's ``InterpolatedTrajectory``). Output headings are wrapped to [-pi, pi).
    """
    plan = np.asarray(plan_ego, dtype=np.float64)
    if plan.shape != (8, 3):
        raise ValueError(f"plan must have shape (8, 3), got {plan.shape}")
    knots_t = np.concatenate(([0.0], PLAN_TIMES))
    knots = np.vstack((np.zeros((1, 3)), plan))
    knots[:, 2] = np.unwrap(knots[:, 2])
    n = int(round(PLAN_TIMES[-1] / dt)) + 1
    times = np.arange(n, dtype=np.float64) * dt
    local = np.empty((n, 3), dtype=np.float64)
    for k in range(3):
        local[:, k] = np.interp(times, knots_t, knots[:, k])
    return plan_to_world(local, ego_pose_world)


# --------------------------------------------------------------------------------------------------------
# Velocity / curvature profile estimation (nuPlan tracker_utils)
# --------------------------------------------------------------------------------------------------------


def _difference_matrix(rows: int) -> np.ndarray:
    """(rows, rows+1) matrix D with (D @ x)[i] = x[i+1] - x[i]."""
    d = np.zeros((rows, rows + 1), dtype=np.float64)
    idx = np.arange(rows)
    d[idx, idx] = -1.0
    d[idx, idx + 1] = 1.0
    return d


def velocity_curvature_profiles(
    poses: np.ndarray,
    dt: float = 0.1,
    jerk_penalty: float = 1e-4,
    curvature_rate_penalty: float = 1e-2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Estimate velocity, acceleration, curvature and curvature-rate profiles from N poses at ``dt``.

    Same model as nuPlan's ``get_velocity_curvature_profiles_with_derivatives_from_poses``:

    * displacement_k = dt * v_k * [cos h_k, sin h_k], v_k = v_0 + dt * sum_{j<k} a_j, k = 0..M-1
      (M = N-1); unknowns [v_0, a_0..a_{M-2}], cost ||residual||^2 + jerk_penalty * ||diff(a)||^2.
    * heading displacement_k (wrapped) = dt * v_k * kappa_k, kappa_k = kappa_0 + dt * sum_{j<k} kdot_j;
      unknowns [kappa_0, kdot_0..kdot_{M-2}], cost ||residual||^2 + curvature_rate_penalty * ||kdot||^2
      + 1e-10 * kappa_0^2.

    Velocities are signed (negative for a plan moving backwards along its headings).
    Returns (velocity (N-1), acceleration (N-2), curvature (N-1), curvature_rate (N-2)).
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] < 4:
        raise ValueError(f"poses must have shape (N>=4, 3), got {poses.shape}")
    diffs = np.diff(poses, axis=0)
    xy_disp = diffs[:, :2]
    heading_disp = principal_value(diffs[:, 2])
    m = len(diffs)
    headings = poses[:-1, 2]

    # --- velocity / acceleration fit ---
    lower = np.tril(np.ones((m, m), dtype=np.float64), k=-1)  # row k has ones in columns < k
    a_mat = np.zeros((2 * m, m), dtype=np.float64)
    cos_h, sin_h = np.cos(headings), np.sin(headings)
    a_mat[0::2, 0] = cos_h * dt
    a_mat[1::2, 0] = sin_h * dt
    # column j (j >= 1) holds a_{j-1}, which contributes to displacement k for k >= j
    a_mat[0::2, 1:] = cos_h[:, None] * dt**2 * lower[:, :-1]
    a_mat[1::2, 1:] = sin_h[:, None] * dt**2 * lower[:, :-1]
    band = _difference_matrix(m - 2)
    reg = np.hstack((np.zeros((m - 2, 1)), band))
    y = xy_disp.reshape(-1)
    # nuPlan uses pinv(normal matrix); the normal matrices here are positive definite (every displacement
    # row has cos^2 + sin^2 = 1 weight; the curvature fit adds a diagonal regulariser), so a linear solve
    # gives the same minimiser to round-off, ~15x faster.
    sol = np.linalg.solve(a_mat.T @ a_mat + jerk_penalty * reg.T @ reg, a_mat.T @ y)
    accel_profile = sol[1:]
    velocity_profile = sol[0] + np.concatenate(([0.0], np.cumsum(accel_profile * dt)))

    # --- curvature / curvature-rate fit ---
    c_mat = np.tril(np.ones((m, m), dtype=np.float64))
    c_mat[:, 0] = velocity_profile * dt
    c_mat[1:, 1:] *= (velocity_profile[1:] * dt**2)[:, None]
    q_reg = curvature_rate_penalty * np.eye(m)
    q_reg[0, 0] = _INITIAL_CURVATURE_PENALTY
    sol_k = np.linalg.solve(c_mat.T @ c_mat + q_reg, c_mat.T @ heading_disp)
    curvature_rate_profile = sol_k[1:]
    curvature_profile = sol_k[0] + np.concatenate(([0.0], np.cumsum(curvature_rate_profile * dt)))

    return velocity_profile, accel_profile, curvature_profile, curvature_rate_profile


# --------------------------------------------------------------------------------------------------------
# LQR tracker
# --------------------------------------------------------------------------------------------------------


class LQRTracker:
    """nuPlan / NAVSIM LQR tracker (decoupled longitudinal + lateral one-step LQR).

    Usage per simulation step ``k`` (0.1 s each, ``reference`` = (N,3) world poses at 0.1 s, index 0 at
    plan time)::

        accel, steer_rate = tracker.command(state, reference, k)
        state = propagate(state, accel, steer_rate, bicycle)

    Profiles are computed once per reference array, cached on its identity (``reference is
    tracker.reference``); :meth:`set_reference` precomputes explicitly. ``command`` with
    ``reference=None`` uses the reference last set.
    """

    def __init__(self, params: LQRParams = LQRParams(), bicycle: BicycleParams = BicycleParams()):
        if params.tracking_horizon <= 1:
            raise ValueError("tracking_horizon must be > 1")
        if params.dt <= 0.0 or params.jerk_penalty <= 0.0 or params.curvature_rate_penalty <= 0.0:
            raise ValueError("dt, jerk_penalty and curvature_rate_penalty must be positive")
        if params.r_longitudinal <= 0.0 or params.r_lateral <= 0.0:
            raise ValueError("r_longitudinal and r_lateral must be positive")
        self.params = params
        self.bicycle = bicycle
        self.reference: np.ndarray | None = None
        self.velocity_profile: np.ndarray | None = None
        self.curvature_profile: np.ndarray | None = None
        self._ref_list: list[tuple[float, float, float]] = []
        self._vel_list: list[float] = []
        self._curv_list: list[float] = []

    def set_reference(self, reference: np.ndarray) -> None:
        """Store ``reference`` ((N,3) world poses at ``params.dt``) and precompute its profiles."""
        ref = np.asarray(reference)
        if ref.ndim != 2 or ref.shape[1] != 3 or ref.shape[0] < 4:
            raise ValueError(f"reference must have shape (N>=4, 3), got {ref.shape}")
        p = self.params
        vel, _, curv, _ = velocity_curvature_profiles(ref, p.dt, p.jerk_penalty, p.curvature_rate_penalty)
        self.reference = reference
        self.velocity_profile = vel
        self.curvature_profile = curv
        self._ref_list = [tuple(map(float, row)) for row in ref]
        self._vel_list = vel.tolist()
        self._curv_list = curv.tolist()

    def command(self, state: np.ndarray, reference: np.ndarray | None, step: int) -> tuple[float, float]:
        """(acceleration [m/s^2], steering rate [rad/s]) command at integer time index ``step``."""
        if reference is not None and reference is not self.reference:
            self.set_reference(reference)
        if self.reference is None:
            raise ValueError("no reference set")
        p = self.params
        dt = p.dt
        horizon = p.tracking_horizon
        vel = self._vel_list
        curv = self._curv_list
        n_vel = len(vel)
        step = max(0, int(step))
        rx, ry, rh = self._ref_list[min(step, len(self._ref_list) - 1)]
        step = min(step, n_vel - 1)

        # Initial errors w.r.t. the reference pose at the current time index.
        x = float(state[STATE_X])
        y = float(state[STATE_Y])
        v0 = float(state[STATE_SPEED])
        lateral_error = -(x - rx) * math.sin(rh) + (y - ry) * math.cos(rh)
        heading_error = (float(state[STATE_HEADING]) - rh + math.pi) % _TWO_PI - math.pi
        steer = float(state[STATE_STEER])

        # Reference velocity at the lookahead and curvature profile over the horizon.
        ref_idx = min(step + horizon, n_vel - 1)
        v_ref = vel[ref_idx]

        if v_ref <= p.stopping_velocity and v0 <= p.stopping_velocity:
            return -p.stopping_proportional_gain * (v0 - v_ref), 0.0

        # Longitudinal: v_N = v_0 + (N dt) a; minimise q (v_N - v_ref)^2 + r a^2.
        b_long = horizon * dt
        q_long = p.q_longitudinal
        accel_cmd = -b_long * q_long * (v0 - v_ref) / (b_long * q_long * b_long + p.r_longitudinal)

        # Lateral: compose the horizon's LTV dynamics x_{k+1} = M_k x_k + b u + g_k (u held constant),
        # M_k = [[1, v dt, 0], [0, 1, v dt / L], [0, 0, 1]], b = [0, 0, dt], g_k = [0, -v kappa dt, 0].
        # A stays upper unitriangular: track its (0,1), (0,2), (1,2) entries only.
        inv_l = 1.0 / self.bicycle.wheelbase
        a01 = a02 = a12 = 0.0
        b0 = b1 = b2 = 0.0
        g0 = g1 = 0.0
        for k in range(horizon):
            v_k = v0 + accel_cmd * dt * k
            idx = step + k
            kappa = curv[idx] if idx < ref_idx else curv[ref_idx]
            vdt = v_k * dt
            vdtl = vdt * inv_l
            # new = M_k @ old (using old values), then add input / affine terms
            a02 = a02 + vdt * a12
            a01 = a01 + vdt
            a12 = a12 + vdtl
            b0 = b0 + vdt * b1
            b1 = b1 + vdtl * b2
            b2 = b2 + dt
            g0 = g0 + vdt * g1
            g1 = g1 - vdt * kappa  # g2 stays 0, so M_k adds nothing to g1
        e0 = lateral_error + a01 * heading_error + a02 * steer + g0
        e1 = _wrap(heading_error + a12 * steer + g1)
        e2 = _wrap(steer)
        q0, q1, q2 = p.q_lateral
        bqb = q0 * b0 * b0 + q1 * b1 * b1 + q2 * b2 * b2
        bqe = q0 * b0 * e0 + q1 * b1 * e1 + q2 * b2 * e2
        steering_rate_cmd = -bqe / (bqb + p.r_lateral)
        return accel_cmd, steering_rate_cmd


def track_plan(
    initial_state: np.ndarray,
    plan_ego: np.ndarray,
    n_steps: int = 40,
    tracker: LQRTracker | None = None,
    bicycle: BicycleParams | None = None,
) -> np.ndarray:
    """Open-loop execution of a plan (no traffic): returns the (n_steps+1, 6) simulated states.

    The plan is expressed in the ego frame of ``initial_state``; states[0] is ``initial_state``.
    """
    if bicycle is None:
        bicycle = tracker.bicycle if tracker is not None else BicycleParams()
    if tracker is None:
        tracker = LQRTracker(bicycle=bicycle)
    state = np.asarray(initial_state, dtype=np.float64).copy()
    reference = interpolate_plan(plan_ego, state[:3], dt=tracker.params.dt)
    tracker.set_reference(reference)
    states = np.empty((n_steps + 1, 6), dtype=np.float64)
    states[0] = state
    for k in range(n_steps):
        accel, steer_rate = tracker.command(state, reference, k)
        state = propagate(state, accel, steer_rate, bicycle)
        states[k + 1] = state
    return states


# -- batched: many plans from one state at once (PDM-Closed tracks its ~45 proposals this way) ----------

def batch_profiles(poses: np.ndarray, p: LQRParams = LQRParams()) -> tuple[np.ndarray, np.ndarray]:
    """`velocity_curvature_profiles` for (K, N, 3) reference poses at once: velocity and curvature (K, N-1)."""
    dt = p.dt
    diffs = np.diff(poses, axis=1)
    xy = diffs[..., :2]
    dheading = principal_value(diffs[..., 2])
    kk, m = diffs.shape[:2]
    headings = poses[:, :-1, 2]
    lower = np.tril(np.ones((m, m)), k=-1)
    a = np.zeros((kk, 2 * m, m))
    c, s = np.cos(headings), np.sin(headings)
    a[:, 0::2, 0] = c * dt
    a[:, 1::2, 0] = s * dt
    a[:, 0::2, 1:] = c[:, :, None] * dt**2 * lower[None, :, :-1]
    a[:, 1::2, 1:] = s[:, :, None] * dt**2 * lower[None, :, :-1]
    band = np.zeros((m - 2, m - 1))
    idx = np.arange(m - 2)
    band[idx, idx], band[idx, idx + 1] = -1.0, 1.0
    reg = np.hstack((np.zeros((m - 2, 1)), band))
    at = np.swapaxes(a, 1, 2)
    sol = np.linalg.solve(at @ a + p.jerk_penalty * (reg.T @ reg), (at @ xy.reshape(kk, -1, 1)))[..., 0]
    velocity = sol[:, :1] + np.concatenate([np.zeros((kk, 1)), np.cumsum(sol[:, 1:] * dt, axis=1)], axis=1)
    cm = np.broadcast_to(np.tril(np.ones((m, m))), (kk, m, m)).copy()
    cm[:, :, 0] = velocity * dt
    cm[:, 1:, 1:] *= (velocity[:, 1:] * dt**2)[:, :, None]
    q = p.curvature_rate_penalty * np.eye(m)
    q[0, 0] = 1e-10
    ct = np.swapaxes(cm, 1, 2)
    sol_k = np.linalg.solve(ct @ cm + q, ct @ dheading[..., None])[..., 0]
    curvature = sol_k[:, :1] + np.concatenate([np.zeros((kk, 1)), np.cumsum(sol_k[:, 1:] * dt, axis=1)], axis=1)
    return velocity, curvature


def _wrap(angle):
    return np.arctan2(np.sin(angle), np.cos(angle))


def track_plans(initial_state: np.ndarray, plans_ego: np.ndarray, n_steps: int = 40,
                params: LQRParams = LQRParams(), bicycle: BicycleParams = BicycleParams()) -> np.ndarray:
    """`simdrive.tracker.track_plan` for K plans (K, 8, 3) from one state: (K, n_steps + 1, 6) states."""
    initial_state = np.asarray(initial_state, dtype=np.float64)
    refs = np.stack([interpolate_plan(plan, initial_state[:3], dt=params.dt) for plan in plans_ego])
    vel, curv = batch_profiles(refs, params)
    kk, n_vel = vel.shape
    n_ref = refs.shape[1]
    dt, horizon = params.dt, params.tracking_horizon
    q0, q1, q2 = params.q_lateral
    inv_l = 1.0 / bicycle.wheelbase
    states = np.empty((kk, n_steps + 1, 6))
    states[:, 0] = initial_state[:6]
    x, y, h, v, a, steer = (np.full(kk, float(value)) for value in initial_state[:6])
    rows = np.arange(kk)
    for step in range(n_steps):
        rx, ry, rh = refs[:, min(step, n_ref - 1)].T
        st = min(step, n_vel - 1)
        lateral_error = -(x - rx) * np.sin(rh) + (y - ry) * np.cos(rh)
        heading_error = (h - rh + np.pi) % (2 * np.pi) - np.pi
        ref_idx = min(st + horizon, n_vel - 1)
        v_ref = vel[:, ref_idx]
        stopping = (v_ref <= params.stopping_velocity) & (v <= params.stopping_velocity)
        b_long = horizon * dt
        accel_cmd = -b_long * params.q_longitudinal * (v - v_ref) / (
            b_long * params.q_longitudinal * b_long + params.r_longitudinal)
        a01 = np.zeros(kk)
        a02 = np.zeros(kk)
        a12 = np.zeros(kk)
        b0 = np.zeros(kk)
        b1 = np.zeros(kk)
        b2 = 0.0
        g0 = np.zeros(kk)
        g1 = np.zeros(kk)
        for k in range(horizon):
            vdt = (v + accel_cmd * dt * k) * dt
            idx = st + k
            kappa = curv[rows, idx if idx < ref_idx else ref_idx]
            vdtl = vdt * inv_l
            a02 = a02 + vdt * a12
            a01 = a01 + vdt
            a12 = a12 + vdtl
            b0 = b0 + vdt * b1
            b1 = b1 + vdtl * b2
            b2 = b2 + dt
            g0 = g0 + vdt * g1
            g1 = g1 - vdt * kappa
        e0 = lateral_error + a01 * heading_error + a02 * steer + g0
        e1 = _wrap(heading_error + a12 * steer + g1)
        e2 = _wrap(steer)
        bqb = q0 * b0 * b0 + q1 * b1 * b1 + q2 * b2 * b2
        bqe = q0 * b0 * e0 + q1 * b1 * e1 + q2 * b2 * e2
        steer_rate_cmd = -bqe / (bqb + params.r_lateral)
        accel_cmd = np.where(stopping, -params.stopping_proportional_gain * (v - v_ref), accel_cmd)
        steer_rate_cmd = np.where(stopping, 0.0, steer_rate_cmd)
        # the bicycle (simdrive.tracker.propagate)
        bdt = bicycle.dt
        new_a = a + bdt / (bdt + bicycle.accel_time_constant) * (accel_cmd - a)
        rate = bdt / (bdt + bicycle.steering_time_constant) * steer_rate_cmd
        x, y, h = (x + v * np.cos(h) * bdt, y + v * np.sin(h) * bdt,
                   (h + v * np.tan(steer) / bicycle.wheelbase * bdt + np.pi) % (2 * np.pi) - np.pi)
        v = v + new_a * bdt
        clamped = v <= 0.0
        v = np.where(clamped, 0.0, v)
        a = np.where(clamped & (new_a < 0.0), 0.0, new_a)
        steer = np.clip(steer + rate * bdt, -bicycle.max_steering_angle, bicycle.max_steering_angle)
        states[:, step + 1] = np.stack([x, y, h, v, a, steer], axis=1)
    return states
