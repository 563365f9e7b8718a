"""The robot contract: what a robot driver offers on ROS 2, the sim node now and a real Panda's later.

Names are relative to the robot's namespace (`/robot_3/joint_states`), modelled on ros2_control
and franka_ros2. Everything that drives, records or replays a robot takes its names, types and
QoS from here, so a driver that speaks this contract can stand in for the sim node. What the
numbers on these topics mean on the arm (joint names and limits, the control period) is in
`panda_spec.py`.

A **lockstep** robot (the sim node's default mode) publishes exactly one message on each state
topic after its reset and after each velocity command, so the k-th message of each topic since
the reset is the state after k commands. `StepInbox` and `LockstepDriver` drive such a robot.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Bool, Float64, Float64MultiArray

from flame_msgs.srv import ResetEpisode


@dataclass(frozen=True)
class Topic:
    name: str        # relative to the robot's namespace
    msg_type: type

    @property
    def type_name(self) -> str:
        """The ROS type name, e.g. 'sensor_msgs/msg/Image' (as bags and `ros2 topic` write it)."""
        return f"{self.msg_type.__module__.split('.')[0]}/msg/{self.msg_type.__name__}"


# State, published by the robot.
JOINT_STATES = Topic("joint_states", JointState)          # 7 arm + 2 finger joints; position, velocity
IMAGE = Topic("camera/front/image_raw", Image)             # rgb8
CAMERA_INFO = Topic("camera/front/camera_info", CameraInfo)
TASK_SUCCESS = Topic("task_success", Bool)                 # the current episode's success flag
# Beyond the paper, where the robot has one: the camera on the hand (the sim node's wrist_camera).
WRIST_IMAGE = Topic("camera/wrist/image_raw", Image)       # rgb8
WRIST_CAMERA_INFO = Topic("camera/wrist/camera_info", CameraInfo)
# Commands, subscribed by the robot.
VELOCITY_COMMAND = Topic("forward_velocity_controller/commands", Float64MultiArray)  # 7 joint velocities, rad/s
GRIPPER_COMMAND = Topic("gripper/command", Float64)        # 1 open, 0 closed
# Reset to (environment id, episode seed); answers once the scene is settled and its first state is out.
RESET_SERVICE, RESET_TYPE = "reset_episode", ResetEpisode

STATE_TOPICS = (IMAGE, CAMERA_INFO, JOINT_STATES, TASK_SUCCESS)
WRIST_TOPICS = (WRIST_IMAGE, WRIST_CAMERA_INFO)
# Each camera's image topic by the name policies and sims give the camera (flame_sim.sim.CAMERAS).
IMAGE_OF_CAMERA = {"front": IMAGE, "wrist": WRIST_IMAGE}


def state_topics(wrist_camera: bool = False) -> tuple[Topic, ...]:
    """The state topics of a robot with or without the wrist camera."""
    return STATE_TOPICS + (WRIST_TOPICS if wrist_camera else ())
COMMAND_TOPICS = (VELOCITY_COMMAND, GRIPPER_COMMAND)

# Lockstep traffic is one message per step and every one matters: reliable, and deep enough
# that a reader busy for a few steps loses nothing.
QOS = QoSProfile(depth=50, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.VOLATILE)


def image_pixels(msg) -> np.ndarray:
    """An rgb8 or bgr8 sensor_msgs/Image as (H, W, 3) uint8 RGB; ValueError naming what does not fit."""
    if msg.encoding not in ("rgb8", "bgr8"):
        raise ValueError(f"image encoding {msg.encoding[:40]!r}, rgb8 or bgr8 wanted")  # a peer's string, escaped
    if not (msg.width and msg.height and msg.step >= 3 * msg.width and len(msg.data) == msg.height * msg.step):
        raise ValueError(f"image {msg.width}x{msg.height}, step {msg.step}, holds {len(msg.data)} bytes")
    rows = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.step)[:, :3 * msg.width]
    frame = rows.reshape(msg.height, msg.width, 3)
    return frame[..., ::-1].copy() if msg.encoding == "bgr8" else frame


class StepInbox:
    """Collects what a lockstep robot publishes on its state topics, by step."""

    def __init__(self, node, topics=STATE_TOPICS, raw: bool = False):
        """With `raw`, messages stay the CDR bytes that travelled (for recording)."""
        self._received: dict[Topic, list] = {topic: [] for topic in topics}
        self._arrived = threading.Condition()
        for topic in topics:
            node.create_subscription(topic.msg_type, topic.name, lambda msg, t=topic: self._on_message(t, msg),
                                     QOS, raw=raw)

    def _on_message(self, topic: Topic, msg) -> None:
        with self._arrived:
            queue = self._received[topic]
            queue.append(msg)
            # A waiter wants whole steps: wake it only when this message completes one (the last of
            # the step's topics to arrive), not once per topic.
            if all(len(q) >= len(queue) for q in self._received.values()):
                self._arrived.notify_all()

    def clear(self) -> None:
        """Call before a reset: what follows is the new episode's."""
        with self._arrived:
            for queue in self._received.values():
                queue.clear()

    def wait(self, step: int, timeout: float) -> dict[Topic, object]:
        """The step-th message of every topic; TimeoutError naming the topics that stayed silent."""
        with self._arrived:
            if not self._arrived.wait_for(lambda: all(len(q) > step for q in self._received.values()), timeout):
                missing = [t.name for t, q in self._received.items() if len(q) <= step]
                raise TimeoutError(f"the robot published no {', '.join(missing)} for step {step} "
                                   f"within {timeout:g} s")
            return {topic: queue[step] for topic, queue in self._received.items()}


def command_messages(velocity, gripper: float) -> tuple[Float64MultiArray, Float64]:
    """One step's commands: 7 joint velocities (rad/s) and the gripper's (1 open, 0 closed)."""
    return Float64MultiArray(data=[float(v) for v in velocity]), Float64(data=float(gripper))


def call_service(client, request, timeout: float):
    """Call a service from outside the executor's threads and wait for its answer."""
    future = client.call_async(request)
    deadline = time.monotonic() + timeout
    while not future.done():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{client.srv_name} did not answer within {timeout:g} s")
        time.sleep(0.001)
    return future.result()


class RobotRefused(RuntimeError):
    """The robot refused a reset, or no robot answers in the namespace."""


class LockstepDriver:
    """Drives one lockstep robot from a node in its namespace: reset, then a command per step.

    The node must be spun by an executor on another thread; the driver's calls block on it."""

    def __init__(self, node, raw: bool = False, timeout: float = 10.0, topics: tuple[Topic, ...] = STATE_TOPICS):
        """`topics`: the state topics a step waits for (`state_topics`)."""
        self.timeout = timeout
        self.inbox = StepInbox(node, topics, raw=raw)
        self._velocity = node.create_publisher(VELOCITY_COMMAND.msg_type, VELOCITY_COMMAND.name, QOS)
        self._gripper = node.create_publisher(GRIPPER_COMMAND.msg_type, GRIPPER_COMMAND.name, QOS)
        self._reset = node.create_client(RESET_TYPE, RESET_SERVICE)
        self.step = 0

    def wait_for_robot(self, timeout: float = 60.0) -> None:
        if not self._reset.wait_for_service(timeout_sec=timeout):
            raise RobotRefused(f"no robot answers {self._reset.srv_name} within {timeout:g} s")

    def reset(self, env_id: int, seed: int) -> dict[Topic, object]:
        """Reset to an environment and episode seed; the episode's first state."""
        self.wait_for_robot()
        self.inbox.clear()
        response = call_service(self._reset, RESET_TYPE.Request(env_id=env_id, seed=seed), self.timeout)
        if not response.success:
            raise RobotRefused(f"the robot refused reset to env {env_id}: {response.message}")
        self.step = 0
        return self.state()

    def command(self, velocity, gripper: float) -> tuple[Float64MultiArray, Float64]:
        """Send one step's commands (the gripper first: a lockstep robot steps on the velocity
        command, with the gripper command in force); returns the two messages sent."""
        velocity_msg, gripper_msg = command_messages(velocity, gripper)
        self.send(velocity_msg, gripper_msg)
        return velocity_msg, gripper_msg

    def send(self, velocity: Float64MultiArray | bytes, gripper: Float64 | bytes) -> None:
        """Send one step's commands, as messages or as their CDR bytes (a recorder sends the very
        bytes it records); the gripper first, as in `command`."""
        self._gripper.publish(gripper)
        self._velocity.publish(velocity)
        self.step += 1

    def state(self) -> dict[Topic, object]:
        """The state after the commands sent so far (TimeoutError if the robot stays silent)."""
        return self.inbox.wait(self.step, self.timeout)
