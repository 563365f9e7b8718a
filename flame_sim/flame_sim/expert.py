"""Scripted experts: waypoints followed by a resolved-rate (Jacobian) controller that outputs
joint velocities and gripper commands, exactly the actions a teleoperator would send."""

from __future__ import annotations

import math

import numpy as np

from . import panda
from .tasks.base import Waypoint

POSITION_GAIN = 4.0
ORIENTATION_GAIN = 3.0
MAX_ANGULAR = 1.5
DAMPING = 0.05
NULLSPACE_GAIN = 0.5


def top_down(yaw: float) -> np.ndarray:
    """Rotation with the tool z axis pointing down and the fingers' opening axis at `yaw`."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]]) @ np.diag([1.0, 1.0, 1.0])


def _closest_yaw(yaw: float, current: np.ndarray) -> float:
    """The gripper is symmetric: of yaw and yaw + pi, take the one nearer the current pose."""
    current_yaw = math.atan2(current[1, 0], current[0, 0])
    options = [yaw, yaw + math.pi]
    return min(options, key=lambda y: abs((y - current_yaw + math.pi) % (2 * math.pi) - math.pi))


def orientation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Axis-angle vector rotating `current` onto `target` (world frame)."""
    r = target @ current.T
    angle = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2)))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * math.sin(angle))
    return axis * angle


class WaypointExpert:
    def __init__(self, sim, waypoints: list[Waypoint]):
        self.sim, self.waypoints = sim, list(waypoints)
        self.index, self._held = 0, 0
        self._yaws = {}

    @property
    def finished(self) -> bool:
        return self.index >= len(self.waypoints)

    def act(self) -> tuple[np.ndarray, float]:
        """Joint velocities (7) and gripper command for the next control step."""
        if self.finished:
            return np.zeros(7), self.waypoints[-1].gripper if self.waypoints else 1.0
        wp = self.waypoints[self.index]
        pos, rot = self.sim.tcp_pose()
        if self.index not in self._yaws:
            self._yaws[self.index] = _closest_yaw(wp.yaw, rot)
        error = np.asarray(wp.position) - pos
        if np.linalg.norm(error) < wp.tolerance:
            if self._held >= wp.settle_steps:
                self.index, self._held = self.index + 1, 0
                return self.act()
            self._held += 1
        linear = POSITION_GAIN * error
        speed = np.linalg.norm(linear)
        if speed > wp.max_speed:
            linear *= wp.max_speed / speed
        angular = ORIENTATION_GAIN * orientation_error(top_down(self._yaws[self.index]), rot)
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
        return np.clip(qdot, -panda.VELOCITY_LIMITS, panda.VELOCITY_LIMITS), wp.gripper
