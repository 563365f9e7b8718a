"""The policy node: a trained global policy driving a robot over the robot contract.

    ./flame run flame_client policy_node --ros-args -r __ns:=/robot_1 -p checkpoint:=RUN/round_007.pt
    ./flame run flame_client policy_node --ros-args -r __ns:=/robot_1 -p run_dir:=RUN -p round:=best
    # it starts disabled; then, with ros2cli:  ros2 service call /robot_1/policy_node/enable \
    #     std_srvs/srv/SetBool "{data: true}"

It reads the robot's camera (with the wrist camera too for a policy of `cameras` front_wrist) and
joint states and sends velocity and gripper commands: in `realtime` mode at `rate` Hz with the
latest observation, in `lockstep` mode one command per state the robot publishes (as the evaluator
drives a lockstep sim node). Between the policy and the arm sits a safety layer: velocities clamped
to the Panda's limits times `max_speed_scale`, zero velocity once the observations are older than
`stale_timeout`, and `~/enable` (std_srvs/SetBool), off at start, without which nothing is sent. An
episode starts when the robot's clock goes back (a lockstep robot's reset); the gripper state the
policy sees then starts open, as in training.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np
from rclpy.node import Node
from std_srvs.srv import SetBool

from flame_learning.checkpoints import CheckpointError, best_round, load_policy, model_path
from flame_learning.controller import PolicyController
from flame_transport import robot_contract as contract
from flame_transport.node_runner import StartupError, run_node
from flame_transport.panda_spec import CONTROL_DT, VELOCITY_LIMITS
from flame_transport.parameters import AUTO_DECLARE, ParameterSpec, declare_parameters
from flame_transport.throttled_log import ThrottledLog

MODES = ("realtime", "lockstep")

PARAMETERS = [
    ParameterSpec("checkpoint", "", "the policy's checkpoint (a round_NNN.pt of a run folder); or run_dir and round"),
    ParameterSpec("run_dir", "", "a FLAME run folder, with round"),
    ParameterSpec("round", "best", "with run_dir: a round number, or best (the run's best round on validation)"),
    ParameterSpec("image_size", 0, "the policy's input size; 0: the checkpoint's. A checkpoint for another size is "
                  "refused", low=0),
    ParameterSpec("mode", "realtime", "realtime: commands at `rate` Hz from the latest observation; lockstep: one "
                  "command per state the robot publishes"),
    ParameterSpec("rate", 1.0 / CONTROL_DT, "realtime: commands per second", low=0.1, high=1000.0),
    ParameterSpec("max_speed_scale", 0.5, "velocities are clamped to the Panda's limits times this", low=0.0,
                  high=1.0),
    ParameterSpec("stale_timeout", 0.5, "seconds: older observations stop the arm (zero velocity)", low=1e-3),
]


JOINTS = "joints"  # a step's part beside its cameras' images


def _observation(step: dict, views: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The cameras' frames (H, W, 3 × views) RGB, stacked as the policy reads them, and the 7 arm
    positions; ValueError naming what cannot be used."""
    frames = [contract.image_pixels(step[camera]) for camera in views]
    if any(f.shape != frames[0].shape for f in frames):
        raise ValueError(f"camera frames of different sizes {', '.join(str(f.shape[:2]) for f in frames)}")
    joints = step[JOINTS]
    positions = np.asarray(joints.position[:7], dtype=float)
    if len(positions) < 7 or not np.isfinite(positions).all():
        raise ValueError(f"joint_states with {len(joints.position)} positions, 7 finite wanted")
    return (frames[0] if len(frames) == 1 else np.concatenate(frames, axis=2)), positions


class PolicyNode(Node):
    def __init__(self):
        super().__init__("policy_node", **AUTO_DECLARE)
        p = declare_parameters(self, PARAMETERS)
        if p["mode"] not in MODES:
            raise StartupError(f"mode must be one of {', '.join(MODES)}, got '{p['mode']}'")
        try:
            path = self._checkpoint(p)
            self.model = load_policy(path, p["image_size"])
        except CheckpointError as err:
            raise StartupError(str(err)) from None
        self.controller = PolicyController(self.model)
        self.mode, self.stale_timeout = p["mode"], p["stale_timeout"]
        self.limits = VELOCITY_LIMITS * p["max_speed_scale"]
        self.enabled = False
        self._lock = threading.Lock()  # observations arrive on executor threads; the timer reads them
        self.views = self.model.config.views
        self._latest: dict[str, tuple[object, float]] = {}  # each part's latest message and when it came
        self._last_stamp = None
        self._pending: dict[tuple[int, int], dict] = {}  # lockstep: a step's messages by stamp
        self._stale = ThrottledLog(self.get_logger())
        self.velocity_pub = self.create_publisher(contract.VELOCITY_COMMAND.msg_type, contract.VELOCITY_COMMAND.name,
                                                  contract.QOS)
        self.gripper_pub = self.create_publisher(contract.GRIPPER_COMMAND.msg_type, contract.GRIPPER_COMMAND.name,
                                                 contract.QOS)
        for camera in self.views:
            topic = contract.IMAGE_OF_CAMERA[camera]
            self.create_subscription(topic.msg_type, topic.name, lambda msg, c=camera: self._on_part(msg, c),
                                     contract.QOS)
        self.create_subscription(contract.JOINT_STATES.msg_type, contract.JOINT_STATES.name,
                                 lambda msg: self._on_part(msg, JOINTS), contract.QOS)
        self.create_service(SetBool, "~/enable", self._on_enable)
        if self.mode == "realtime":
            self.create_timer(1.0 / p["rate"], self._tick)
        self.get_logger().info(f"policy {path} ({self.model.config.image_size}x{self.model.config.image_size}, "
                               f"camera(s) {' + '.join(self.views)}), "
                               f"{self.mode}, speed at most {p['max_speed_scale']:g} of the limits; disabled until "
                               f"{self.resolve_service_name('~/enable')} is called with true")

    @staticmethod
    def _checkpoint(p: dict) -> Path:
        if bool(p["checkpoint"]) == bool(p["run_dir"]):
            raise StartupError("give checkpoint:=FILE, or run_dir:=RUN with round:=N|best (not both)")
        if p["checkpoint"]:
            return Path(p["checkpoint"])
        if p["round"] == "best":
            return model_path(p["run_dir"], best_round(p["run_dir"]))
        if not p["round"].isdigit():
            raise StartupError(f"round must be a round number or 'best', got '{p['round']}'")
        return model_path(p["run_dir"], int(p["round"]))

    # -- safety ----------------------------------------------------------------------------
    def _on_enable(self, request, response):
        self.enabled = bool(request.data)
        if not self.enabled and self.mode == "realtime":
            self._send(np.zeros(7), None)  # stop now, not when the robot notices the silence
        response.success, response.message = True, "enabled" if self.enabled else "disabled"
        self.get_logger().info(f"policy {response.message}")
        return response

    def _send(self, velocity: np.ndarray, gripper: float | None) -> None:
        if gripper is not None:  # the gripper first: a lockstep robot steps on the velocity command
            self.gripper_pub.publish(contract.GRIPPER_COMMAND.msg_type(data=float(gripper)))
        clamped = np.clip(velocity, -self.limits, self.limits)
        self.velocity_pub.publish(contract.VELOCITY_COMMAND.msg_type(data=[float(v) for v in clamped]))

    def _act(self, step: dict) -> None:
        try:
            image, positions = _observation(step, self.views)
        except ValueError as problem:  # any peer may publish on the robot's topics: named, and the arm held still
            self._stale.warning(f"observation refused: {problem}; the arm is stopped")
            if self.mode == "realtime":
                self._send(np.zeros(7), None)
            return
        stamp = (step[JOINTS].header.stamp.sec, step[JOINTS].header.stamp.nanosec)
        if self._last_stamp is None or stamp < self._last_stamp:
            self.controller.reset()  # the robot's clock went back: a new episode
        self._last_stamp = stamp
        velocity, gripper = self.controller.act(image, positions)
        self._send(velocity, gripper)

    # -- observations ----------------------------------------------------------------------
    def _on_part(self, msg, part: str) -> None:
        with self._lock:
            self._latest[part] = msg, time.monotonic()
        self._on_step_part(msg, part)

    def _on_step_part(self, msg, part: str) -> None:
        """Lockstep: act once every camera's image and the joint state of a step are in (same stamp)."""
        if self.mode != "lockstep":
            return
        stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        with self._lock:
            step = self._pending.setdefault(stamp, {})
            step[part] = msg
            if len(step) < len(self.views) + 1:
                return
            del self._pending[stamp]
            for old in [s for s in self._pending if s < stamp]:  # parts of steps that will not complete
                del self._pending[old]
        if self.enabled:
            self._act(step)

    def _tick(self) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        with self._lock:
            latest = dict(self._latest)
        missing = [part for part in (*self.views, JOINTS) if part not in latest]
        age = now - min((at for _msg, at in latest.values()), default=now)
        if missing or age > self.stale_timeout:
            self._stale.warning((f"no {', '.join(missing)} observation yet" if missing else
                                 f"observations {age:.2f} s old (more than {self.stale_timeout:g})")
                                + ": the arm is stopped")
            self._send(np.zeros(7), None)
            return
        self._act({part: msg for part, (msg, _at) in latest.items()})


def main() -> int:
    return run_node("policy_node", PolicyNode, parameters=PARAMETERS, summary=__doc__)


if __name__ == "__main__":
    sys.exit(main())
