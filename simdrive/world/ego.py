"""The ego vehicle inside highway-env's road.

Two modes share one vehicle, so that traffic always reacts to the same object:
- human: highway-env's IDM + MOBIL driving along the route (the reference "human" driver);
- tracked: a rear-axle kinematic bicycle driven by the LQR tracker along the current plan.
Speed never goes below zero in either mode (highway-env's MIN_SPEED is -40 m/s).
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from simdrive import frames
from simdrive.tracker import LQRTracker, interpolate_plan, propagate, yaw_rate
from simdrive.types import SIM_DT

HW_HALF_WHEELBASE = IDMVehicle.LENGTH / 2  # highway-env's bicycle is centre-referenced, lf = lr = L / 2


class EgoVehicle(IDMVehicle):
    def __init__(self, road, position, heading=0.0, speed=0.0, route=None, route_lanes=None,
                 lane_change=True):
        super().__init__(road, position, heading, speed, target_speed=speed, route=route,
                         enable_lane_change=lane_change)
        self.simdrive_id = 0
        self.route_lanes = dict(route_lanes or {})  # (from, to) -> the lane id the route takes there
        self.tracker: LQRTracker | None = None  # set once the ego leaves human mode
        self.reference: np.ndarray | None = None
        self.plan_step = 0
        self._applied_accel = 0.0
        self.state: np.ndarray = self._state_from_highway_env()

    # -- human mode ------------------------------------------------------------------------------
    def follow_road(self) -> None:
        super().follow_road()
        edge = tuple(self.target_lane_index[:2])
        wanted = self.route_lanes.get(edge)
        if wanted is not None and self.target_lane_index[2] != wanted:
            self.target_lane_index = (*edge, wanted)

    def _state_from_highway_env(self) -> np.ndarray:
        """[x, y, heading, speed, acceleration, steering] at the rear axle, simdrive frame."""
        pose = frames.ego_pose_from_hw(self.position, self.heading)
        steering_hw = float(self.action.get("steering", 0.0))
        beta = np.arctan(0.5 * np.tan(steering_hw))
        rate = -self.speed * np.sin(beta) / HW_HALF_WHEELBASE  # sign: y-down to y-up
        steering = np.arctan(frames.EGO_WHEELBASE * rate / self.speed) if self.speed > 0.1 else 0.0
        return np.array([*pose, self.speed, float(self.action.get("acceleration", 0.0)), steering])

    # -- tracked mode ----------------------------------------------------------------------------
    @property
    def tracking(self) -> bool:
        return self.tracker is not None

    def place(self, state: np.ndarray) -> None:
        """Teleport to a bicycle state [x, y, heading, speed, acceleration, steering] (simdrive frame);
        the ego is then tracked and waits for `set_plan`."""
        self.state = np.asarray(state, dtype=float).copy()
        self.position, self.heading = frames.ego_pose_to_hw(self.state[:3])
        self.speed = float(self.state[3])
        self.crashed, self.impact = False, None
        self.tracker, self.reference = LQRTracker(), None
        self.on_state_update()

    def set_plan(self, plan_poses: np.ndarray) -> None:
        """Follow a plan (8 ego-frame poses at 0.5 s) from now on; the tracker takes over from the human."""
        if self.tracker is None:
            self.tracker = LQRTracker()
            self.state = self._state_from_highway_env()
        # Past the plan's end the tracker keeps to the last segment of the reference (it clamps the step).
        self.reference = interpolate_plan(np.asarray(plan_poses, dtype=float), self.state[:3])
        self.tracker.set_reference(self.reference)
        self.plan_step = 0

    def act(self, action=None) -> None:
        if not self.tracking:
            super().act(action)

    def step(self, dt: float) -> None:
        if self.tracking:
            self._step_tracked(dt)
            return
        # The human's pedal has the bicycle's first-order lag (IDM's command jumps; real cars do not).
        lag = getattr(self, "ACCEL_TIME_CONSTANT", 0.0)
        command = float(self.action["acceleration"])
        self.action["acceleration"] = self._applied_accel + dt / (dt + lag) * (command - self._applied_accel)
        # No reversing: brake at most to a standstill.
        self.action["acceleration"] = max(float(self.action["acceleration"]), -self.speed / dt)
        self._applied_accel = self.action["acceleration"]
        super().step(dt)
        self.speed = max(self.speed, 0.0)
        self.state = self._state_from_highway_env()

    def _step_tracked(self, dt: float) -> None:
        if self.reference is None:
            raise RuntimeError("the placed ego has no plan: call set_plan before stepping")
        accel, steering_rate = self.tracker.command(self.state, self.reference, self.plan_step)
        self.state = propagate(self.state, accel, steering_rate)
        self.plan_step += 1
        center, heading = frames.ego_pose_to_hw(self.state[:3])
        self.position = center
        self.heading = heading
        self.speed = float(self.state[3])
        if self.impact is not None:  # highway-env's collision response; the ego keeps to its plan
            self.crashed = True
            self.impact = None
        self.on_state_update()

    def on_state_update(self) -> None:
        pending = getattr(self.road, "_pending", None)
        if pending is not None:  # the fast road finds everyone's closest lane at once after the moves
            pending.append(self)
        else:
            super().on_state_update()

    # -- records ---------------------------------------------------------------------------------
    def record(self) -> np.ndarray:
        """[x, y, heading, vx, vy, ax, ay, yaw_rate, steering] of the current state (ego's own frame)."""
        x, y, heading, speed, accel, steering = self.state
        rate = yaw_rate(self.state)
        return np.array([x, y, heading, speed, 0.0, accel, speed * rate, rate, steering])


assert abs(SIM_DT - 0.1) < 1e-12
