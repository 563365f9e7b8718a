"""close_box: swing a box's free hinged lid shut (RLBench semantics).

The lid hinges along x on the box's -y edge, which faces the robot; it starts fully open
(2.365 rad), leaning out over that side, and is shut at -0.253 rad.
"""

from __future__ import annotations

import math

import numpy as np

from ..factors import Factors
from .base import Task, Waypoint, base_to_world

# Sizes at scale 1. Colosseum's object-size factor scales the box model (box_base and its lid) as a whole.
BOX = np.array([0.36, 0.26, 0.15])  # outer size
WALL = 0.01
LID = np.array([0.35, 0.27, 0.01])
HINGE_RANGE = (-0.253, 2.365)
SHUT_BELOW = -0.235


class CloseBox(Task):
    name = "close_box"
    max_steps = 250
    in_view = ("lid", "lid_handle")
    scale_range = (0.75, 1.15)
    # RLBench's close_box narrows base_rotation_bounds to ±pi/8 about z, about the pose the box
    # has in its .ttm (the hinge side facing the robot: here base -y points to world -x).
    yaw_range = (-math.pi / 2 - math.pi / 8, -math.pi / 2 + math.pi / 8)
    # Narrower than the shared workspace: with the box nearer the robot (the whole workspace and
    # reach-checked redraws) the expert's sweep over the open lid failed 4 of 50 episodes.
    workspace_x = (0.08, 0.16)
    workspace_y = (-0.12, 0.12)
    # 2: the gripper stays open (revision 1 closed it before the sweep).
    expert_revision = 2

    def _size(self, factors: Factors) -> tuple[np.ndarray, np.ndarray]:
        return BOX * factors.object_scale, LID * factors.object_scale

    def base_xml(self, factors: Factors) -> str:
        box, lid = self._size(factors)
        hx, hy, h = box[0] / 2, box[1] / 2, box[2]
        wall = WALL * factors.object_scale
        walls = [
            ("box_bottom", (0, 0, wall / 2), (hx, hy, wall / 2)),
            ("box_front", (0, -hy + wall / 2, h / 2), (hx, wall / 2, h / 2)),
            ("box_back", (0, hy - wall / 2, h / 2), (hx, wall / 2, h / 2)),
            ("box_left", (-hx + wall / 2, 0, h / 2), (wall / 2, hy, h / 2)),
            ("box_right", (hx - wall / 2, 0, h / 2), (wall / 2, hy, h / 2)),
        ]
        geoms = "".join(f'<geom name="{n}" type="box" pos="{p[0]} {p[1]} {p[2]}" size="{s[0]} {s[1]} {s[2]}" '
                        f'material="object" class="static"/>' for n, p, s in walls)
        # The lid body is defined shut; the hinge's ref makes that pose the joint's -0.253.
        k = factors.object_scale
        lid_geom = (f'<geom name="lid" type="box" pos="0 {lid[1] / 2} {lid[2] / 2}" '
                    f'size="{lid[0] / 2} {lid[1] / 2} {lid[2] / 2}" mass="0.94" material="object" class="object"/>'
                    f'<geom name="lid_handle" type="box" pos="0 {lid[1] - 0.01 * k} {lid[2] + 0.005 * k}" '
                    f'size="{0.03 * k} {0.008 * k} {0.005 * k}" '
                    f'rgba="0.2 0.2 0.2 1" class="object"/>')
        return (geoms + f'<body name="lid" pos="0 {-hy} {h}">'
                f'<joint name="lid_hinge" type="hinge" axis="1 0 0" ref="{HINGE_RANGE[0]}" '
                f'range="{HINGE_RANGE[0]} {HINGE_RANGE[1]}" damping="0.05"/>{lid_geom}</body>')

    def place_objects(self, sim, rng: np.random.Generator) -> None:
        sim.data.qpos[sim.model.joint("lid_hinge").qposadr[0]] = HINGE_RANGE[1]

    def hinge_angle(self, sim) -> float:
        return float(sim.data.qpos[sim.model.joint("lid_hinge").qposadr[0]])

    def key_objects(self, sim) -> dict[str, np.ndarray]:
        # The box, not the lid's handle: the handle is on the open lid's far face, out of the camera's view.
        return {"lid": sim.data.geom("lid").xpos.copy(), "box": sim.data.geom("box_bottom").xpos.copy()}

    def success(self, sim) -> bool:
        return self.hinge_angle(sim) < SHUT_BELOW

    def expert_waypoints(self, sim) -> list[Waypoint]:
        box, lid = self._size(sim.factors)
        hinge_y, hinge_z = -box[1] / 2, box[2]
        length = lid[1]
        grip_yaw = sim.base_yaw  # fingers' opening axis along the hinge: a wide pusher
        # Open all along, as RLBench's Panda begins every episode and close_box grasps nothing. Closed,
        # every ELSA gripper label is 0, exactly on ELSA's rollout threshold ((p + 1)/2 > 0.5), and a
        # policy's noise about it opened and shut the hand over the lid (docs/results/table_ii, probe actuation).
        gripper = 1.0
        start = self.hinge_angle(sim) - HINGE_RANGE[0]  # angle from shut

        def on_arc(phi: float, radius: float) -> tuple[float, float, float]:
            y = hinge_y + radius * math.cos(phi)
            z = hinge_z + radius * math.sin(phi)
            return base_to_world(sim, 0.0, y, z)

        outside = length + 0.03
        plan = [Waypoint(on_arc(start + 0.12, outside + 0.05), grip_yaw, gripper, tolerance=0.02),
                Waypoint(on_arc(start + 0.12, length - 0.01), grip_yaw, gripper, tolerance=0.01, max_speed=0.15)]
        for phi in np.linspace(start, math.radians(70), 9):
            # The lid pushes back and twists the hand: close enough is enough.
            plan.append(Waypoint(on_arc(phi, length - 0.02), grip_yaw, gripper, tolerance=0.025, max_speed=0.2,
                                 orientation_tolerance=1.0, give_up_after=20))
        plan.append(Waypoint(on_arc(math.radians(70), length + 0.08), grip_yaw, gripper, tolerance=0.03))
        plan.append(Waypoint(base_to_world(sim, 0.0, hinge_y - 0.15, hinge_z + 0.25), grip_yaw, gripper,
                             tolerance=0.03, settle_steps=25))
        return plan
