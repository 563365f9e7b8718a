"""The Franka Emika Panda's facts behind the robot contract: joint names, limits, the control period.

`robot_contract.py` says which topics a driver offers; this says what their numbers mean on the
arm. The sim builds its MuJoCo Panda from these, the policy scales its actions by them and
`check-robot` holds a driver to them; a real Panda's driver has the same (Franka's datasheet).
Plain numbers and names (numpy only), so that code needing them imports neither ROS nor a simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# rad, per arm joint 1..7 (Franka's datasheet).
JOINT_LIMITS = np.array([
    (-2.8973, 2.8973), (-1.7628, 1.7628), (-2.8973, 2.8973), (-3.0718, -0.0698),
    (-2.8973, 2.8973), (-0.0175, 3.7525), (-2.8973, 2.8973),
])
VELOCITY_LIMITS = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])  # rad/s
ARM_JOINTS = len(JOINT_LIMITS)
FINGER_OPEN = 0.04  # metres per finger: the hand's full opening
# Seconds per action (20 Hz): a lockstep robot's step, a realtime robot's and the policy's rate.
CONTROL_DT = 0.05

# franka_ros2 names the Panda's joints `panda_joint1..7`; the FR3's are `fr3_`.
PREFIXES = ("panda_", "fr3_")


@dataclass(frozen=True)
class PandaJoints:
    """The joint names of a Panda whose names start with `prefix` (franka_ros2's convention)."""

    prefix: str = PREFIXES[0]

    def joint(self, i: int) -> str:
        return f"{self.prefix}joint{i}"

    def finger(self, i: int) -> str:
        return f"{self.prefix}finger_joint{i}"

    @property
    def arm_joints(self) -> list[str]:
        return [self.joint(i) for i in range(1, ARM_JOINTS + 1)]

    @property
    def finger_joints(self) -> list[str]:
        return [self.finger(1), self.finger(2)]

    @property
    def joint_states(self) -> list[str]:
        """The names `joint_states` carries, in its order: the arm's joints, then the fingers'."""
        return self.arm_joints + self.finger_joints
