"""What every FLAME task defines: its objects, their random placement, success and expert."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from ..factors import Factors

# Where the task base may be placed on the table, in front of the robot (world frame, metres).
WORKSPACE_X = (-0.12, 0.12)
WORKSPACE_Y = (-0.2, 0.2)


@dataclass(frozen=True)
class Waypoint:
    """A tool-centre-point target in the world frame, gripper pointing down, and the gripper command."""

    position: tuple[float, float, float]
    yaw: float
    gripper: float            # 1 open, 0 closed (ELSA's action convention)
    tolerance: float = 0.01   # metres: when the TCP is this close, go on
    settle_steps: int = 0     # control steps to hold here before going on (e.g. to let the gripper close)
    max_speed: float = 0.25   # m/s
    orientation_tolerance: float = 0.05  # rad; pushing waypoints may not care
    give_up_after: int | None = None  # control steps; for pushes where contact stops short of the point
    rotation: tuple | None = None  # a full 3x3 tool orientation instead of top-down at `yaw`


class Task(ABC):
    name: str
    max_steps: int
    scale_range: tuple[float, float] = (1.0, 1.0)
    # A full turn about z: RLBench's default Task.base_rotation_bounds, (0, 0, -3.14)..(0, 0, 3.14).
    yaw_range: tuple[float, float] = (-math.pi, math.pi)
    # Bodies that stick to the hand once both fingers close on them, as RLBench (PyRep) attaches a
    # grasped object to the gripper: for tools that must not turn in the hand.
    attach_on_grasp: tuple[str, ...] = ()
    workspace_x: tuple[float, float] = WORKSPACE_X
    workspace_y: tuple[float, float] = WORKSPACE_Y
    # The geoms a policy must see in the front camera to do the task (flame_sim.camera_view measures it).
    in_view: tuple[str, ...] = ()
    # RLBench's variation_count: Factors.variation picks one (FLAME's data: 0).
    variations: int = 1
    # Bumped whenever the expert's demonstrations change; it enters the scene's fingerprint
    # (flame_sim.scene.scene_digest), so bags of an older expert are refused, not mixed with new ones.
    expert_revision: int = 1

    def assets_xml(self, factors: Factors) -> str:
        return ""

    @abstractmethod
    def base_xml(self, factors: Factors) -> str:
        """Static geoms (and hinged parts) fixed to the task base, in its frame."""

    def objects_xml(self, factors: Factors) -> str:
        """Free bodies (direct children of the world)."""
        return ""

    def contact_xml(self, factors: Factors) -> str:
        """Explicit contact pairs (e.g. a low-friction pair for a part that must slide)."""
        return ""

    def custom_xml(self, factors: Factors) -> str:
        """The model's own <custom> record of the scene, e.g. which variation it is; it enters the scene's
        fingerprint (flame_sim.scene.scene_digest), so recordings of another variation are refused."""
        return ""

    def base_ok(self, sim) -> bool:
        """Whether the freshly drawn base pose suits the task (e.g. all it needs is in reach)."""
        return True

    @abstractmethod
    def place_objects(self, sim, rng: np.random.Generator) -> None:
        """Set the free objects' poses for a new episode, after the base was placed."""

    @abstractmethod
    def success(self, sim) -> bool:
        ...

    @abstractmethod
    def key_objects(self, sim) -> dict[str, np.ndarray]:
        """What a policy has to find in the image to do the task: two objects by name, each one's world
        position now (flame_learning.objects labels scenes with them, relative to the gripper)."""

    @abstractmethod
    def expert_waypoints(self, sim) -> list[Waypoint]:
        """The scripted expert's plan for the scene as it is at the start of the episode."""


# Horizontal distance from the robot's base that the hand reaches at table height.
REACH = (0.40, 0.72)


def within_reach(world_xy, reach: tuple[float, float] = REACH) -> bool:
    from ..scene import ROBOT_BASE

    return reach[0] <= float(np.hypot(world_xy[0] - ROBOT_BASE[0], world_xy[1] - ROBOT_BASE[1])) <= reach[1]


def base_to_world(sim, x: float, y: float, z: float) -> tuple[float, float, float]:
    """A point given in the task base's frame, in world coordinates."""
    return (*(sim.base_pos[:2] + rotate_z([x, y], sim.base_yaw)), z)


def world_to_base_xy(sim, world_xy) -> np.ndarray:
    return rotate_z(np.asarray(world_xy) - sim.base_pos[:2], -sim.base_yaw)


def rectangles_overlap(centre_a, yaw_a: float, half_a: float, centre_b, yaw_b: float, half_b: float) -> bool:
    """Whether two squares in the plane (centre, yaw, half side) share any area (separating axes)."""
    corners = lambda c, yaw, h: [np.asarray(c) + rotate_z([sx * h, sy * h], yaw)  # noqa: E731
                                 for sx in (-1, 1) for sy in (-1, 1)]
    a, b = corners(centre_a, yaw_a, half_a), corners(centre_b, yaw_b, half_b)
    for yaw in (yaw_a, yaw_b):
        for axis in (rotate_z([1.0, 0.0], yaw), rotate_z([0.0, 1.0], yaw)):
            pa, pb = [float(np.dot(p, axis)) for p in a], [float(np.dot(p, axis)) for p in b]
            if max(pa) <= min(pb) or max(pb) <= min(pa):
                return False
    return True


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def rotate_z(vec, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    x, y = vec[0], vec[1]
    return np.array([c * x - s * y, s * x + c * y, *vec[2:]])
