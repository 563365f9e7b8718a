"""Online evaluation: a policy drives a robot through one episode.

Two robots behind one interface: `SimRobot` steps a FlameSim in this process (fast);
`RosRobot` drives a sim node over the ROS 2 robot contract exactly as a real robot would be
driven. Both are lockstep and deterministic, so the same policy, environment and seed give
the same episode on either.
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Bool, Float64, Float64MultiArray

from flame_client.controller import PolicyController
from flame_client.lockstep import StepInbox, call
from flame_msgs.srv import ResetEpisode
from flame_sim.envs import make_env
from flame_sim.sim import FlameSim
from flame_sim.tasks import make_task

CAMERA_SIZE = 128  # the sim node's default camera; the policy resamples to its own input size


def rollout_seed(env_seed: int, episode: int) -> int:
    digest = hashlib.sha256(f"rollout/{env_seed}/{episode}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


@dataclass
class Frame:
    image: np.ndarray        # (H, W, 3) uint8
    arm_positions: np.ndarray  # (7,)
    success: bool


class SimRobot:
    """An in-process simulated robot; one FlameSim per environment, kept for reuse."""

    def __init__(self, task: str, index_seed: int = 0, camera_size: int = CAMERA_SIZE):
        self.task, self.index_seed, self.camera_size = task, index_seed, camera_size
        self._sims: dict[int, FlameSim] = {}
        self.sim: FlameSim | None = None

    def reset(self, env_id: int, seed: int) -> Frame:
        if env_id not in self._sims:
            spec = make_env(self.task, env_id, self.index_seed)
            self._sims[env_id] = FlameSim(make_task(self.task), spec.factors, self.camera_size)
        self.sim = self._sims[env_id]
        self.sim.reset(seed)
        return self._frame()

    def step(self, velocity: np.ndarray, gripper: float) -> Frame:
        self.sim.step(velocity, gripper)
        return self._frame()

    def _frame(self) -> Frame:
        return Frame(self.sim.render(), self.sim.arm_positions(), self.sim.success())

    def close(self) -> None:
        for sim in self._sims.values():
            sim.close()
        self._sims.clear()


class RosRobot:
    """A robot behind the ROS 2 robot contract (a lockstep sim node in `namespace`)."""

    def __init__(self, namespace: str, sim_node: str = "sim_node", timeout: float = 10.0):
        self.timeout = timeout
        self.node = rclpy.create_node("policy_driver", namespace=namespace)
        qos = QoSProfile(depth=50)
        self._velocity = self.node.create_publisher(Float64MultiArray, "forward_velocity_controller/commands", qos)
        self._gripper = self.node.create_publisher(Float64, "gripper/command", qos)
        self._reset = self.node.create_client(ResetEpisode, f"{sim_node}/reset")
        self._inbox = StepInbox(self.node, {"joints": (JointState, "joint_states"),
                                            "image": (Image, "camera/front/image_raw"),
                                            "success": (Bool, f"{sim_node}/task_success")}, qos)
        # A single-threaded executor of its own: lockstep traffic is latency-bound.
        self._executor = SingleThreadedExecutor()
        self._executor.add_node(self.node)
        self._spinner = threading.Thread(target=self._executor.spin, daemon=True)
        self._spinner.start()
        self._step = 0

    def reset(self, env_id: int, seed: int) -> Frame:
        if not self._reset.wait_for_service(timeout_sec=60.0):
            raise RuntimeError(f"no sim node answers {self._reset.srv_name}")
        self._inbox.clear()
        response = call(self._reset, ResetEpisode.Request(env_id=env_id, seed=seed), self.timeout)
        if not response.success:
            raise RuntimeError(f"the sim node refused reset to env {env_id}: {response.message}")
        self._step = 0
        return self._frame()

    def step(self, velocity: np.ndarray, gripper: float) -> Frame:
        self._gripper.publish(Float64(data=float(gripper)))
        self._velocity.publish(Float64MultiArray(data=[float(v) for v in velocity]))
        self._step += 1
        return self._frame()

    def _frame(self) -> Frame:
        state = self._inbox.wait(self._step, self.timeout)
        joints, image, success = state["joints"], state["image"], state["success"]
        pixels = np.frombuffer(image.data, dtype=np.uint8).reshape(image.height, image.width, 3)
        return Frame(pixels, np.asarray(joints.position[:7]), bool(success.data))

    def close(self) -> None:
        self._executor.shutdown()
        self.node.destroy_node()


def run_episode(robot, controller: PolicyController, env_id: int, seed: int, max_steps: int,
                frames: list | None = None) -> tuple[bool, int]:
    """Roll the policy out until success or the task's step limit; (success, steps)."""
    frame = robot.reset(env_id, seed)
    controller.reset()
    if frames is not None:
        frames.append(frame.image)
    steps = 0
    while not frame.success and steps < max_steps:
        frame = robot.step(*controller.act(frame.image, frame.arm_positions))
        steps += 1
        if frames is not None:
            frames.append(frame.image)
    return frame.success, steps
