"""Online evaluation: a policy drives a robot through one episode.

Two robots behind one interface: `SimRobot` steps a FlameSim in this process (fast);
`RosRobot` drives a sim node over the ROS 2 robot contract exactly as a real robot would be
driven. Both are lockstep and deterministic, so the same policy, environment and seed give
the same episode on either.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import rclpy

from flame_sim.envs import make_env
from flame_sim.sim import FRONT, WRIST, FlameSim
from flame_sim.tasks import make_task
from flame_transport import robot_contract as contract
from flame_transport.node_runner import BackgroundSpinner

from .controller import PolicyController

CAMERA_SIZE = 128  # the sim node's default camera; the policy resamples to its own input size
FRONT_ONLY = (FRONT,)


@dataclass
class Frame:
    image: np.ndarray        # (H, W, 3 × views) uint8: what the policy is given, its views stacked
    arm_positions: np.ndarray  # (7,)
    success: bool
    view: np.ndarray | None = None  # a larger frame of the same camera, to look at (SimRobot's display_size)


class SimRobot:
    """An in-process simulated robot; one FlameSim per environment, kept for reuse. Its cameras `views` (a
    policy's PolicyConfig.views) render at `camera_size`; with `display_size`, every frame also carries a
    front view of that size to look at."""

    def __init__(self, task: str, index_seed: int = 0, camera_size: int = CAMERA_SIZE,
                 display_size: int | None = None, views: tuple[str, ...] = FRONT_ONLY):
        self.task, self.index_seed, self.camera_size = task, index_seed, camera_size
        self.display_size, self.views = display_size, views
        self._sims: dict[int, FlameSim] = {}
        self.sim: FlameSim | None = None

    def reset(self, env_id: int, seed: int) -> Frame:
        if env_id not in self._sims:
            spec = make_env(self.task, env_id, self.index_seed)
            self._sims[env_id] = FlameSim(make_task(self.task), spec.factors, self.camera_size)
        self.sim = self._sims[env_id]
        self.sim.reset(seed)
        return self.frame()

    def step(self, velocity: np.ndarray, gripper: float) -> Frame:
        self.sim.step(velocity, gripper)
        return self.frame()

    def frame(self) -> Frame:
        """What the robot sees and knows now."""
        view = None if self.display_size is None else self.sim.render(size=self.display_size)
        image = (self.sim.render() if self.views == FRONT_ONLY
                 else np.concatenate([self.sim.render(camera) for camera in self.views], axis=2))
        return Frame(image, self.sim.arm_positions(), self.sim.success(), view)

    def close(self) -> None:
        for sim in self._sims.values():
            sim.close()
        self._sims.clear()


class RosRobot:
    """A robot behind the ROS 2 robot contract in `namespace` (a lockstep sim node, or a driver
    with the same contract), driven exactly as a real robot would be; `views` the cameras the policy
    reads (the wrist one from a robot that publishes it)."""

    def __init__(self, namespace: str, timeout: float = 10.0, views: tuple[str, ...] = FRONT_ONLY):
        self.node = rclpy.create_node("policy_driver", namespace=namespace)
        self.views = views
        self._driver = contract.LockstepDriver(self.node, timeout=timeout,
                                               topics=contract.state_topics(WRIST in views))
        # A single-threaded executor of its own: lockstep traffic is latency-bound.
        self._spinner = BackgroundSpinner(self.node)

    def reset(self, env_id: int, seed: int) -> Frame:
        return self._frame(self._driver.reset(env_id, seed))

    def step(self, velocity: np.ndarray, gripper: float) -> Frame:
        self._driver.command(velocity, gripper)
        return self._frame(self._driver.state())

    def _frame(self, state: dict) -> Frame:
        joints = state[contract.JOINT_STATES]
        images = [contract.image_pixels(state[contract.IMAGE_OF_CAMERA[camera]]) for camera in self.views]
        return Frame(np.concatenate(images, axis=2) if len(images) > 1 else images[0].copy(),
                     np.asarray(joints.position[:7]), bool(state[contract.TASK_SUCCESS].data))

    def close(self) -> None:
        self._spinner.close()


def run_episode(robot, controller: PolicyController, env_id: int, seed: int, max_steps: int,
                frames: list | None = None) -> tuple[bool, int]:
    """Roll the policy out until success or the task's step limit; (success, steps). `frames` collects
    what there is to look at: each frame's view where the robot gives one, else its front image."""
    frame = robot.reset(env_id, seed)
    controller.reset()
    if frames is not None:
        frames.append(_to_look_at(frame))
    steps = 0
    while not frame.success and steps < max_steps:
        frame = robot.step(*controller.act(frame.image, frame.arm_positions))
        steps += 1
        if frames is not None:
            frames.append(_to_look_at(frame))
    return frame.success, steps


def _to_look_at(frame: Frame) -> np.ndarray:
    return frame.image[..., :3] if frame.view is None else frame.view
