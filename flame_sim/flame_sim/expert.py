"""Scripted experts: waypoints followed by a resolved-rate (Jacobian) controller that outputs
joint velocities and gripper commands, exactly the actions a teleoperator would send."""

from __future__ import annotations

import math

import numpy as np

from flame_transport.panda_spec import JOINT_LIMITS, VELOCITY_LIMITS

from . import panda

POSITION_GAIN = 4.0
ORIENTATION_GAIN = 3.0
MAX_ANGULAR = 1.5
DAMPING = 0.05
NULLSPACE_GAIN = 0.5
WRIST_MARGIN = 0.3  # rad kept free at each end of joint 7's range


def top_down(yaw: float) -> np.ndarray:
    """Rotation with the tool z axis pointing down and the fingers' opening axis at `yaw`."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]]) @ np.diag([1.0, 1.0, 1.0])


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _closest_yaw(yaw: float, current: np.ndarray, q7: float, holding: bool) -> float:
    """The gripper is symmetric: of yaw and yaw + pi, take the smaller turn, unless it would
    drive the wrist (joint 7, which turns the tool the other way about its pointing-down
    axis) into its limits. Holding something, always the smaller turn: a half turn would
    swing what is held."""
    current_yaw = math.atan2(current[1, 0], current[0, 0])
    options = sorted((current_yaw + _wrap(y - current_yaw) for y in (yaw, yaw + math.pi)),
                     key=lambda y: abs(y - current_yaw))
    low, high = JOINT_LIMITS[6] + np.array([WRIST_MARGIN, -WRIST_MARGIN])
    fits = [y for y in options if holding or low <= q7 - (y - current_yaw) <= high]
    return (fits or options)[0]


def orientation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Axis-angle vector rotating `current` onto `target` (world frame)."""
    r = target @ current.T
    angle = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2)))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * math.sin(angle))
    return axis * angle


class WaypointExpert:
    """Follows a plan of Waypoints; a plan item may instead be a function of the sim that
    returns the next waypoints, evaluated when reached (to plan from where objects really are,
    e.g. after a grasp)."""

    def __init__(self, sim, waypoints: list):
        self.sim, self.waypoints = sim, list(waypoints)
        self.index, self._held, self._spent = 0, 0, 0
        self._targets: dict[int, np.ndarray] = {}  # tool orientation per waypoint, fixed when first reached

    @property
    def finished(self) -> bool:
        return self.index >= len(self.waypoints)

    def act(self) -> tuple[np.ndarray, float]:
        """Joint velocities (7) and gripper command for the next control step."""
        if self.finished:
            return np.zeros(7), self.waypoints[-1].gripper if self.waypoints else 1.0
        wp = self.waypoints[self.index]
        if callable(wp):
            self.waypoints[self.index:self.index + 1] = list(wp(self.sim))
            return self.act()
        pos, rot = self.sim.tcp_pose()
        if self.index not in self._targets:
            self._targets[self.index] = (np.asarray(wp.rotation, dtype=float) if wp.rotation is not None else
                                         top_down(_closest_yaw(wp.yaw, rot, self.sim.arm_positions()[6],
                                                              holding=wp.gripper < 0.5)))
        error = np.asarray(wp.position) - pos
        turn = orientation_error(self._targets[self.index], rot)
        self._spent += 1
        timed_out = wp.give_up_after is not None and self._spent > wp.give_up_after
        if timed_out or (np.linalg.norm(error) < wp.tolerance and np.linalg.norm(turn) < wp.orientation_tolerance):
            if timed_out or self._held >= wp.settle_steps:
                self.index, self._held, self._spent = self.index + 1, 0, 0
                return self.act()
            self._held += 1
        linear = POSITION_GAIN * error
        speed = np.linalg.norm(linear)
        if speed > wp.max_speed:
            linear *= wp.max_speed / speed
        angular = ORIENTATION_GAIN * turn
        norm = np.linalg.norm(angular)
        if norm > MAX_ANGULAR:
            angular *= MAX_ANGULAR / norm
        jac = self.sim.tcp_jacobian()
        twist = np.concatenate([linear, angular])
        jjt = jac @ jac.T + DAMPING ** 2 * np.eye(6)
        qdot = jac.T @ np.linalg.solve(jjt, twist)
        pinv = jac.T @ np.linalg.solve(jjt, np.eye(6))
        q = self.sim.arm_positions()
        qdot += (np.eye(7) - pinv @ jac) @ (NULLSPACE_GAIN * (panda.HOME - q))
        return np.clip(qdot, -VELOCITY_LIMITS, VELOCITY_LIMITS), wp.gripper
