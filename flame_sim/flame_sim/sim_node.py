"""The sim node: a simulated Panda behind the same ROS 2 contract as a real robot driver.

    ./flame run flame_sim sim_node --ros-args -r __ns:=/robot_1 -p env_id:=3 -p task:=slide_block_to_target

It speaks the robot contract (flame_transport/robot_contract.py), relative to its namespace:
joint_states, camera/front/image_raw, camera/front/camera_info and task_success out (and, with
wrist_camera, camera/wrist/image_raw and camera/wrist/camera_info: the camera on the hand);
forward_velocity_controller/commands (7 joint velocities, rad/s) and gripper/command (1 open,
0 closed) in; the reset_episode service. Beyond the contract it reports refused commands on
~/errors (std_msgs/String). In lockstep mode each velocity command advances the physics by
exactly one control step and the clock is published on /clock; in realtime mode a timer steps
at the control rate with the latest command.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
from builtin_interfaces.msg import Time
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Bool, Float64, Float64MultiArray, String

from flame_transport import robot_contract as contract
from flame_transport.errors import short
from flame_transport.node_runner import StartupError, run_node
from flame_transport.panda_spec import CONTROL_DT
from flame_transport.parameters import AUTO_DECLARE, ParameterSpec, declare_parameters

from .envs import EnvSpec, load_index, make_env
from .sim import CommandError, FlameSim
from .tasks import TASKS, make_task

STALE_COMMAND_S = 0.2  # realtime mode: a velocity command older than this counts as zero


PARAMETERS = [
    ParameterSpec("task", "slide_block_to_target", "the FLAME task simulated (slide_block_to_target, close_box, "
                  "insert_onto_square_peg, scoop_with_spatula)"),
    ParameterSpec("env_id", 0, "the environment loaded at start-up; each reset_episode request names its own", low=0),
    ParameterSpec("env_index", "", "a JSON environment index (./flame envs) to take environments from; "
                  "empty: derived from task and index_seed"),
    ParameterSpec("index_seed", 0, "seed of the environment index (FLAME's split of 420 environments per task)"),
    ParameterSpec("image_size", 128, "camera image width and height in pixels (a multiple of 8)", low=8, high=1024),
    ParameterSpec("mode", "lockstep", "lockstep: each velocity command steps the physics once and /clock is "
                  "published; realtime: a timer steps at the control rate with the latest command"),
    ParameterSpec("joint_prefix", "panda_", "prefix of the joint names in joint_states (panda_ or fr3_)"),
    ParameterSpec("seed", 0, "episode seed of the scene loaded at start-up"),
    ParameterSpec("wrist_camera", False, "also publish the camera on the hand (camera/wrist/*, beyond the paper)"),
]


class SimNode(Node):
    def __init__(self):
        super().__init__("sim_node", **AUTO_DECLARE)
        p = declare_parameters(self, PARAMETERS)
        self.task_name, env_id, index_path = p["task"], p["env_id"], p["env_index"]
        self.index_seed, self.image_size, self.mode = p["index_seed"], p["image_size"], p["mode"]
        self.prefix, seed, self.wrist_camera = p["joint_prefix"], p["seed"], p["wrist_camera"]
        if self.task_name not in TASKS:
            raise StartupError(f"unknown task '{self.task_name}'; known: {', '.join(TASKS)}")
        if self.mode not in ("lockstep", "realtime"):
            raise StartupError(f"mode must be 'lockstep' or 'realtime', got '{self.mode}'")
        if self.image_size < 8 or self.image_size % 8:
            raise StartupError(f"image_size must be a positive multiple of 8, got {self.image_size}")
        try:
            self.index = load_index(Path(index_path)) if index_path else None
        except ValueError as err:
            raise StartupError(str(err)) from None

        publisher = lambda topic: self.create_publisher(topic.msg_type, topic.name, contract.QOS)  # noqa: E731
        self.joint_pub, self.image_pub = publisher(contract.JOINT_STATES), publisher(contract.IMAGE)
        self.info_pub, self.success_pub = publisher(contract.CAMERA_INFO), publisher(contract.TASK_SUCCESS)
        self.wrist_pubs = ((publisher(contract.WRIST_IMAGE), publisher(contract.WRIST_CAMERA_INFO))
                           if self.wrist_camera else None)
        self.error_pub = self.create_publisher(String, "~/errors", 10)
        self.clock_pub = self.create_publisher(Clock, "/clock", 10) if self.mode == "lockstep" else None
        # Gripper first: when both commands wait, the executor takes them in creation order, and a
        # lockstep velocity command must step with the gripper command sent just before it.
        self.create_subscription(Float64, contract.GRIPPER_COMMAND.name, self._on_gripper, contract.QOS)
        self.create_subscription(Float64MultiArray, contract.VELOCITY_COMMAND.name, self._on_velocity, contract.QOS)
        self.create_service(contract.RESET_TYPE, contract.RESET_SERVICE, self._on_reset)
        self.gripper = 1.0
        self.velocity = np.zeros(7)
        self.velocity_at = 0.0
        self.sim: FlameSim | None = None
        self.env: EnvSpec | None = None
        try:
            # Not published: a lockstep driver that subscribed early would take this state for
            # that of the episode it asks for; an episode's first state follows its reset.
            self._load(env_id, seed, publish=False)
        except ValueError as err:
            raise StartupError(str(err)) from None
        if self.mode == "realtime":
            self.create_timer(CONTROL_DT, self._tick)
        self.get_logger().info(f"{self.task_name} env {env_id} ({self.mode}); "
                               f"commands on {self.resolve_topic_name(contract.VELOCITY_COMMAND.name)}")

    # -- environments ----------------------------------------------------------------------
    def _spec(self, env_id: int) -> EnvSpec:
        if self.index is not None:
            if env_id not in self.index:
                raise ValueError(f"env id {env_id} is not in the environment index "
                                 f"({len(self.index)} environments, ids {min(self.index)}..{max(self.index)})")
            return self.index[env_id]
        if env_id < 0:
            raise ValueError(f"env id must be non-negative, got {env_id}")
        return make_env(self.task_name, env_id, self.index_seed)

    def _load(self, env_id: int, seed: int, publish: bool = True) -> None:
        spec = self._spec(env_id)
        if self.env is None or spec.env_id != self.env.env_id or spec.task != self.env.task:
            if self.sim is not None:
                self.sim.close()
            self.sim = FlameSim(make_task(spec.task), spec.factors, self.image_size, self.prefix,
                                wrist_camera=self.wrist_camera)
            self.env = spec
        self.sim.reset(seed)
        self.gripper, self.velocity = 1.0, np.zeros(7)
        if publish:
            self._publish()

    def _on_reset(self, request, response):
        try:
            self._load(request.env_id, request.seed)
        except ValueError as err:
            response.success, response.message = False, str(err)
            self._error(f"reset refused: {err}")
            return response
        response.success, response.task = True, self.env.task
        response.message = f"env {request.env_id}, seed {request.seed}"
        return response

    # -- commands --------------------------------------------------------------------------
    def _on_velocity(self, msg: Float64MultiArray) -> None:
        velocity = np.asarray(msg.data, dtype=float)
        if velocity.shape != (7,) or not np.all(np.isfinite(velocity)):
            self._error(f"ignored velocity command of {len(msg.data)} value(s) {short(list(msg.data[:8]), 120)}: "
                        "expected 7 finite joint velocities (rad/s)")
            return
        self.velocity, self.velocity_at = velocity, time.monotonic()
        if self.mode == "lockstep":
            self._advance()

    def _on_gripper(self, msg: Float64) -> None:
        if not math.isfinite(msg.data) or not 0.0 <= msg.data <= 1.0:
            self._error(f"ignored gripper command {msg.data}: expected 1 (open) or 0 (closed)")
            return
        self.gripper = msg.data

    def _tick(self) -> None:
        if time.monotonic() - self.velocity_at > STALE_COMMAND_S:
            self.velocity = np.zeros(7)
        self._advance()

    def _advance(self) -> None:
        try:
            self.sim.step(self.velocity, self.gripper)
        except CommandError as err:
            self._error(str(err))
            return
        self._publish()

    def _error(self, text: str) -> None:
        text = short(text)  # bad input is named, never echoed at length
        self.get_logger().error(text)
        self.error_pub.publish(String(data=text))

    # -- state out -------------------------------------------------------------------------
    def _stamp(self) -> Time:
        if self.mode == "lockstep":
            t = self.sim.data.time
            return Time(sec=int(t), nanosec=int((t % 1) * 1e9))
        return self.get_clock().now().to_msg()

    def _publish(self) -> None:
        obs = self.sim.observation()
        stamp = self._stamp()
        if self.clock_pub is not None:
            self.clock_pub.publish(Clock(clock=stamp))
        joints = JointState()
        joints.header.stamp = stamp
        joints.name = self.sim.names.joint_states
        joints.position, joints.velocity = obs.joint_positions.tolist(), obs.joint_velocities.tolist()
        self.joint_pub.publish(joints)
        self.image_pub.publish(_image(obs.image, stamp, "front_camera"))
        self.info_pub.publish(self._camera_info(stamp, "front_camera", self.sim.model.vis.global_.fovy))
        if self.wrist_pubs is not None:
            fovy = float(self.sim.model.camera(self.sim.names.wrist_camera).fovy[0])
            self.wrist_pubs[0].publish(_image(obs.wrist_image, stamp, "wrist_camera"))
            self.wrist_pubs[1].publish(self._camera_info(stamp, "wrist_camera", fovy))
        self.success_pub.publish(Bool(data=self.sim.success()))

    def _camera_info(self, stamp, frame_id: str, fovy_degrees: float) -> CameraInfo:
        size = self.image_size
        f = size / (2 * math.tan(math.radians(fovy_degrees) / 2))
        info = CameraInfo(height=size, width=size, distortion_model="plumb_bob")
        info.header.stamp, info.header.frame_id = stamp, frame_id
        info.k = [f, 0.0, size / 2, 0.0, f, size / 2, 0.0, 0.0, 1.0]
        info.p = [f, 0.0, size / 2, 0.0, 0.0, f, size / 2, 0.0, 0.0, 0.0, 1.0, 0.0]
        info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        info.d = [0.0] * 5
        return info


def _image(pixels: np.ndarray, stamp, frame_id: str) -> Image:
    image = Image(height=pixels.shape[0], width=pixels.shape[1], encoding="rgb8", step=pixels.shape[1] * 3)
    image.header.stamp, image.header.frame_id = stamp, frame_id
    image.data = pixels.tobytes()
    return image


def main() -> int:
    # One thread: the renderer's EGL context belongs to the thread that created it.
    return run_node("sim_node", SimNode, threads=1, parameters=PARAMETERS, summary=__doc__, event_driven=True)


if __name__ == "__main__":
    sys.exit(main())
