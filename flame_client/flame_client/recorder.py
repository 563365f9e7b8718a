"""The demo recorder: a scripted expert teleoperates the robot over ROS 2 and the robot's
topics are recorded, as they travel, into one rosbag2 (MCAP) bag per successful episode.

    ./flame run flame_client demo_recorder --ros-args -r __ns:=/robot_3 \
        -p task:=close_box -p env_ids:=[3] -p demos:=10 -p bag_root:=bags

With `-p wrist_camera:=true` (a sim node with wrist_camera) the wrist camera's topics are recorded too.
It drives the robot of its namespace through the robot contract (the sim node, or a real
robot's driver with the same contract). The expert plans in its own copy of the scene (a physics-only
FlameSim of the same environment and seed): the scene is deterministic, so the copy tracks the robot exactly, and
the recorder checks that it does at every step — a robot that drifts from the copy (a lost or
reordered command) ends the episode, which is then not kept. Failed episodes are not kept
either; a fresh seed is tried instead.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rclpy.node import Node
from rclpy.serialization import deserialize_message, serialize_message

from flame_learning import bags
from flame_sim.envs import EnvSpec, demo_seed, load_index, make_env
from flame_sim.expert import WaypointExpert
from flame_sim.scene import scene_digest
from flame_sim.sim import CAMERAS, FRONT, WRIST, FlameSim
from flame_sim.tasks import TASKS, make_task
from flame_transport import robot_contract as contract
from flame_transport.node_runner import StartupError, run_node
from flame_transport.parameters import AUTO_DECLARE, ParameterSpec, declare_parameters

DRIFT_TOLERANCE = 1e-6  # rad between the robot's joints and the expert's copy of the scene


class RecordingError(RuntimeError):
    """The robot did not behave as a lockstep robot should; recording cannot go on."""


class DriftError(RecordingError):
    """The robot left the expert's copy of the scene; only this episode is lost."""


@dataclass(frozen=True)
class Expected:
    """A step as the expert's copy of the scene has it: the arm's joints the robot must match, and
    the expert's command for the step (None: the episode ends here)."""

    arm: np.ndarray
    command: tuple[np.ndarray, float] | None


PARAMETERS = [
    ParameterSpec("task", "slide_block_to_target", "the FLAME task whose expert teleoperates the robot"),
    ParameterSpec("env_ids", [0], "the environments to record, one after the other (the robot is reset to each)"),
    ParameterSpec("demos", 10, "successful demonstrations wanted per environment", low=1),
    ParameterSpec("env_demos", [], "successful demonstrations wanted of each of env_ids, in their order "
                  "(a job of environments that want different numbers); empty: `demos` of each"),
    ParameterSpec("bag_root", "bags", "folder of the bags: <bag_root>/<task>/env_<id>/episode_<k>/"),
    ParameterSpec("index_seed", 0, "seed of the environment index, as the sim node's"),
    ParameterSpec("env_index", "", "a JSON environment index (./flame envs); empty: derived from task and index_seed"),
    ParameterSpec("max_attempts", 3, "episodes tried per demonstration wanted before giving up on an environment",
                  low=1),
    ParameterSpec("step_timeout", 10.0, "seconds to wait for the robot's state after a command", low=0.001),
    ParameterSpec("max_steps", 0, "control steps per episode; 0: the task's own step limit", low=0),
    ParameterSpec("wrist_camera", False, "also record the robot's wrist camera (camera/wrist/*: a sim node with "
                  "wrist_camera, beyond the paper); an environment's bags all have it or all lack it"),
]


class DemoRecorder(Node):
    def __init__(self):
        super().__init__("demo_recorder", **AUTO_DECLARE)
        p = declare_parameters(self, PARAMETERS)
        self.task, self.env_ids = p["task"], p["env_ids"]
        self.bag_root, self.index_seed, index_path = Path(p["bag_root"]), p["index_seed"], p["env_index"]
        self.max_attempts, self.step_timeout, self.max_steps = p["max_attempts"], p["step_timeout"], p["max_steps"]
        self.cameras = list(CAMERAS) if p["wrist_camera"] else [FRONT]
        if self.task not in TASKS:
            raise StartupError(f"unknown task '{self.task}'; known: {', '.join(TASKS)}")
        if not self.env_ids or min(self.env_ids) < 0:
            raise StartupError(f"env_ids must list non-negative environment ids, got {self.env_ids}")
        self.wanted = self._wanted(self.env_ids, p["demos"], p["env_demos"])
        try:
            self.index = load_index(Path(index_path)) if index_path else None
        except ValueError as err:
            raise StartupError(str(err)) from None

        # Raw: the robot's state is recorded as the bytes that travelled.
        self.robot = contract.LockstepDriver(self, raw=True, timeout=self.step_timeout,
                                             topics=contract.state_topics(p["wrist_camera"]))
        self.namespace = self.get_namespace()

    # -- the whole job ---------------------------------------------------------------------
    def record_all(self) -> None:
        try:
            self.robot.wait_for_robot()
        except contract.RobotRefused as err:
            raise RecordingError(f"{err} (is a sim node running in namespace {self.namespace}?)") from None
        for env_id, demos in self.wanted.items():
            self._record_env(self._spec(env_id), demos)

    @staticmethod
    def _wanted(env_ids: list[int], demos: int, env_demos: list[int]) -> dict[int, int]:
        if len(set(env_ids)) != len(env_ids):
            raise StartupError(f"env_ids names an environment twice: {env_ids}")
        if not env_demos:
            return {e: demos for e in env_ids}
        if len(env_demos) != len(env_ids) or not all(isinstance(n, int) and n >= 1 for n in env_demos):
            raise StartupError(f"env_demos must give a number of at least 1 for each of the {len(env_ids)} "
                               f"env_ids, got {env_demos}")
        return dict(zip(env_ids, env_demos))

    def _spec(self, env_id: int) -> EnvSpec:
        if self.index is not None:
            if env_id not in self.index:
                raise RecordingError(f"env id {env_id} is not in the environment index")
            return self.index[env_id]
        return make_env(self.task, env_id, self.index_seed)

    def _record_env(self, spec: EnvSpec, demos: int) -> None:
        directory = bags.env_dir(self.bag_root, spec.task, spec.env_id)
        listing = bags.list_bags(directory)
        for half in listing.half_written:
            self.get_logger().warning(f"ignoring half-written bag {half} (its recorder was stopped)")
        scene = scene_digest(make_task(spec.task), spec.factors)
        try:
            bags.refuse_another_scene(directory, scene)
            bags.refuse_other_cameras(directory, self.cameras)
        except bags.BagError as err:
            raise RecordingError(str(err)) from None
        have = len(listing.complete)
        attempt = max((bags.read_description(b)["attempt"] + 1 for b in listing.complete), default=0)
        shadow = FlameSim(make_task(spec.task), spec.factors)  # physics only: never rendered
        failures = 0
        if have < demos:
            self.get_logger().info(f"{spec.task} env {spec.env_id}: recording {demos - have} demonstration(s)")
        while have < demos:
            if failures >= self.max_attempts * demos:
                raise RecordingError(f"env {spec.env_id}: {failures} failed expert episodes, only {have} of "
                                     f"{demos} demonstrations recorded")
            seed = demo_seed(spec.seed, attempt)
            started = time.perf_counter()
            steps = self._record_episode(spec, shadow, directory, have, attempt, seed, scene)
            attempt += 1
            if steps is None:
                failures += 1
                continue
            have += 1
            print(f"{spec.task} env {spec.env_id}: demonstration {have}/{demos} recorded "
                  f"({steps} steps, {time.perf_counter() - started:.1f} s)", flush=True)
        shadow.close()

    def _record_episode(self, spec: EnvSpec, shadow: FlameSim, directory: Path, episode: int, attempt: int,
                        seed: int, scene: str) -> int | None:
        """Record one episode; its number of steps if it succeeded and was kept, else None."""
        try:
            first_state = self.robot.reset(spec.env_id, seed)
        except (TimeoutError, contract.RobotRefused) as err:
            raise RecordingError(str(err)) from None
        shadow.reset_scene(seed)
        expert = WaypointExpert(shadow, shadow.task.expert_waypoints(shadow))
        bag = bags.EpisodeBag(directory, episode, {
            **spec.to_json(), "index_seed": self.index_seed, "episode": episode, "attempt": attempt,
            "episode_seed": seed, "scene": scene, "namespace": self.namespace,
            "expert": "flame_sim.expert.WaypointExpert", bags.CAMERAS_KEY: self.cameras},
            namespace=self.namespace, topics=bags.recorded_topics(WRIST in self.cameras))
        try:
            step, success, state = 0, False, first_state
            expected = self._expect(shadow, expert, step)
            while True:
                joints, success, stamp = self._record_state(bag, state)
                drift = float(np.max(np.abs(joints[:7] - expected.arm)))
                if drift > DRIFT_TOLERANCE:
                    raise DriftError(f"env {spec.env_id} seed {seed} step {step}: the robot drifted "
                                         f"{drift:.2e} rad from the expert's copy of the scene")
                if success or expected.command is None:
                    break
                self._command(bag, stamp, *expected.command)
                # While the robot steps, the copy takes the same step and the expert plans the next.
                shadow.step(*expected.command)
                step += 1
                expected = self._expect(shadow, expert, step)
                state = self._next_state()
        except DriftError as err:
            bag.discard()
            self.get_logger().error(f"{err}; episode not kept")
            return None
        except BaseException:
            bag.discard()
            raise
        if not (success and shadow.success()):
            bag.discard()
            self.get_logger().warning(f"env {spec.env_id} seed {seed}: the expert failed after {step} steps; "
                                      "episode not kept")
            return None
        bag.commit(success=True, steps=step)
        return step

    def _expect(self, shadow: FlameSim, expert: WaypointExpert, step: int) -> Expected:
        """What the copy of the scene says of this step, before the robot's state for it arrives: the
        expert plans only in the copy, so its next command does not wait for the robot."""
        stop = shadow.done or expert.finished or 0 < self.max_steps <= step
        return Expected(shadow.arm_positions(), None if stop else expert.act())

    def _next_state(self) -> dict:
        try:
            return self.robot.state()
        except TimeoutError as err:
            raise RecordingError(str(err)) from None

    @staticmethod
    def _record_state(bag: bags.EpisodeBag, state: dict) -> tuple[np.ndarray, bool, int]:
        """Write one step's state to the bag as received; the joints, success flag and stamp."""
        joints = deserialize_message(state[contract.JOINT_STATES], contract.JOINT_STATES.msg_type)
        stamp = joints.header.stamp.sec * 1_000_000_000 + joints.header.stamp.nanosec
        for topic, data in state.items():
            bag.write(topic, stamp, data)
        success = deserialize_message(state[contract.TASK_SUCCESS], contract.TASK_SUCCESS.msg_type).data
        return np.asarray(joints.position), success, stamp

    def _command(self, bag: bags.EpisodeBag, stamp: int, velocity: np.ndarray, gripper: float) -> None:
        """Send one step's commands and record them, as the same bytes (padding zeroed)."""
        velocity_msg, gripper_msg = contract.command_messages(velocity, gripper)
        velocity_cdr = bags.canonical_cdr(contract.VELOCITY_COMMAND, serialize_message(velocity_msg))
        gripper_cdr = bags.canonical_cdr(contract.GRIPPER_COMMAND, serialize_message(gripper_msg))
        self.robot.send(velocity_cdr, gripper_cdr)
        bag.write(contract.GRIPPER_COMMAND, stamp, gripper_cdr)
        bag.write(contract.VELOCITY_COMMAND, stamp, velocity_cdr)


def _record(node: DemoRecorder) -> None:
    try:
        node.record_all()
    except RecordingError as err:
        node.get_logger().fatal(str(err))
        raise SystemExit(1) from None


def main() -> int:
    return run_node("demo_recorder", DemoRecorder, main_thread=_record, threads=1, parameters=PARAMETERS,
                    summary=__doc__, event_driven=True)


if __name__ == "__main__":
    sys.exit(main())
