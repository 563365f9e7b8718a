"""slide_block_to_target: push a 5.6 cm cube onto a 10x10 cm target (RLBench semantics)."""

from __future__ import annotations

import numpy as np

from ..factors import Factors
from .base import Task, Waypoint, base_to_world, rectangles_overlap, rotate_z, world_to_base_xy

BLOCK_HALF = 0.028
BLOCK_START = np.array([0.025, -0.025])
TARGET = np.array([0.025, 0.15])
TARGET_HALF = 0.05
# RLBench's success is a proximity sensor over the target that detects the block (DetectedCondition):
# it fires as soon as any part of the block is over the target area, so that is success here too.
DETECTED_BELOW = 0.1  # block centre height (m): the sensor's volume is a flat slab over the target


class SlideBlockToTarget(Task):
    name = "slide_block_to_target"
    max_steps = 200
    in_view = ("block", "target")
    # yaw_range: Task's default, a full turn about z, as RLBench's default base_rotation_bounds
    # (slide_block_to_target keeps it); placed anywhere on the shared workspace.

    def base_xml(self, factors: Factors) -> str:
        return (f'<geom name="target" type="box" pos="{TARGET[0]} {TARGET[1]} 0.0005" '
                f'size="{TARGET_HALF} {TARGET_HALF} 0.0005" rgba="0.1 0.8 0.2 1" class="marker"/>')

    def objects_xml(self, factors: Factors) -> str:
        return (f'<body name="block" pos="0 0 {BLOCK_HALF}"><freejoint name="block_joint"/>'
                f'<geom name="block" type="box" size="{BLOCK_HALF} {BLOCK_HALF} {BLOCK_HALF}" mass="0.36" '
                f'material="object" class="object"/></body>')

    def place_objects(self, sim, rng: np.random.Generator) -> None:
        xy = sim.base_pos[:2] + rotate_z(BLOCK_START, sim.base_yaw)
        sim.set_free_pose("block_joint", [*xy, BLOCK_HALF], sim.base_yaw)

    def key_objects(self, sim) -> dict[str, np.ndarray]:
        return {"block": sim.body_pos("block"), "target": sim.data.geom("target").xpos.copy()}

    def success(self, sim) -> bool:
        pos = sim.body_pos("block")
        block = world_to_base_xy(sim, pos[:2])
        quat = sim.body_quat("block")
        block_yaw = 2 * np.arctan2(quat[3], quat[0]) - sim.base_yaw  # the block stays upright when pushed
        return bool(pos[2] < DETECTED_BELOW and
                    rectangles_overlap(block, block_yaw, BLOCK_HALF, TARGET, 0.0, TARGET_HALF))

    def expert_waypoints(self, sim) -> list[Waypoint]:
        yaw = sim.base_yaw
        to_world = lambda x, y, z: base_to_world(sim, x, y, z)  # noqa: E731
        x0, y0 = world_to_base_xy(sim, sim.body_pos("block")[:2])
        behind = y0 - BLOCK_HALF - 0.05
        push_to = TARGET[1] - 0.01 - BLOCK_HALF
        # Closed fingers across the push direction (yaw + 90 degrees) make a flat pusher.
        grip_yaw = yaw + np.pi / 2
        return [
            Waypoint(to_world(x0, behind, 0.12), grip_yaw, 0.0, tolerance=0.02),
            Waypoint(to_world(x0, behind, 0.025), grip_yaw, 0.0, max_speed=0.2),
            Waypoint(to_world(x0, push_to, 0.025), grip_yaw, 0.0, tolerance=0.008, max_speed=0.12),
            Waypoint(to_world(x0, push_to - 0.05, 0.10), grip_yaw, 0.0, tolerance=0.02),
        ]
