"""The sim node driven over ROS 2 from another process, like a real robot driver."""

import time

import numpy as np
import pytest
import rclpy
from std_msgs.msg import Float64, Float64MultiArray, String

from flame_sim.envs import make_env
from flame_sim.expert import WaypointExpert
from flame_sim.sim import FlameSim
from flame_sim.tasks import make_task
from flame_transport import robot_contract as contract
from flame_transport.node_runner import BackgroundSpinner

TASK, ENV_ID, SEED = "slide_block_to_target", 5, 21


class Driver:
    """A teleoperator's view of one robot: publishes commands, listens to state."""

    def __init__(self, namespace: str, domain_id: int):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node("driver", namespace=namespace, context=self.context)
        qos = contract.QOS
        self.velocity = self.node.create_publisher(Float64MultiArray, contract.VELOCITY_COMMAND.name, qos)
        self.gripper = self.node.create_publisher(Float64, contract.GRIPPER_COMMAND.name, qos)
        self.reset_client = self.node.create_client(contract.RESET_TYPE, contract.RESET_SERVICE)
        self.joints, self.images, self.infos, self.success, self.errors = [], [], [], [], []
        subscribe = lambda topic, callback: self.node.create_subscription(  # noqa: E731
            topic.msg_type, topic.name, callback, qos)
        subscribe(contract.JOINT_STATES, self.joints.append)
        subscribe(contract.IMAGE, self.images.append)
        subscribe(contract.CAMERA_INFO, self.infos.append)
        subscribe(contract.TASK_SUCCESS, lambda m: self.success.append(m.data))
        self.node.create_subscription(String, "sim_node/errors", lambda m: self.errors.append(m.data), qos)
        self.spinner = BackgroundSpinner(self.node)

    def wait(self, predicate, timeout=30.0, what="condition"):
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}")
            time.sleep(0.005)

    def reset(self, env_id, seed):
        assert self.reset_client.wait_for_service(timeout_sec=60)
        future = self.reset_client.call_async(contract.RESET_TYPE.Request(env_id=env_id, seed=seed))
        self.wait(future.done, timeout=90.0, what="reset")  # a scene is built: slow on a loaded machine
        return future.result()

    def step(self, velocity, gripper):
        count = len(self.joints)
        self.gripper.publish(Float64(data=float(gripper)))
        self.velocity.publish(Float64MultiArray(data=[float(v) for v in velocity]))
        self.wait(lambda: len(self.joints) > count, what="joint_states after a command")

    def close(self):
        self.spinner.close()
        rclpy.shutdown(context=self.context)


@pytest.fixture
def driver(fleet, monkeypatch):
    exe = "flame_sim"
    from flame_bringup.processes import resolve_executable, ros_params
    sim = fleet.start("sim_node", [str(resolve_executable(exe, "sim_node")), "--ros-args", "-r", "__ns:=/robot_1",
                                   *ros_params(task=TASK, env_id=ENV_ID, mode="lockstep")])
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    d = Driver("/robot_1", int(fleet.env["ROS_DOMAIN_ID"]))
    yield d, sim
    d.close()


def expert_commands(env_id, seed):
    """The expert's commands, planned on an identical local sim (the same env and seed)."""
    env = make_env(TASK, env_id)
    local = FlameSim(make_task(TASK), env.factors)
    local.reset(seed)
    expert = WaypointExpert(local, local.task.expert_waypoints(local))
    commands = []
    while not local.done and not expert.finished:
        qdot, gripper = expert.act()
        local.step(qdot, gripper)
        commands.append((qdot, gripper))
    assert local.success()
    return commands, local


def test_replaying_the_experts_commands_over_ros_succeeds(driver):
    d, sim = driver
    response = d.reset(ENV_ID, SEED)
    assert response.success and response.task == TASK
    commands, local = expert_commands(ENV_ID, SEED)
    d.wait(lambda: d.images and d.infos, what="first image")
    image, info = d.images[-1], d.infos[-1]
    assert (image.encoding, image.height, image.width, len(image.data)) == ("rgb8", 128, 128, 128 * 128 * 3)
    assert info.k[0] > 0 and info.width == 128
    assert not d.success[-1]
    for velocity, gripper in commands:
        d.step(velocity, gripper)
    joints = d.joints[-1]
    assert joints.name[:7] == [f"panda_joint{i}" for i in range(1, 8)] and len(joints.position) == 9
    # Lockstep physics over ROS is the same physics as in-process.
    np.testing.assert_allclose(joints.position[:7], local.arm_positions(), atol=1e-9)
    d.wait(lambda: d.success and d.success[-1], timeout=5, what="task_success")
    assert not d.errors


def test_bad_commands_get_a_clear_error_and_the_sim_keeps_running(driver):
    d, sim = driver
    assert d.reset(ENV_ID, SEED).success
    d.velocity.publish(Float64MultiArray(data=[0.1, 0.2]))
    d.wait(lambda: d.errors, what="an error for a short command")
    assert "expected 7 finite joint velocities" in d.errors[-1]
    d.velocity.publish(Float64MultiArray(data=[0.0, float("nan"), 0, 0, 0, 0, 0]))
    d.wait(lambda: len(d.errors) >= 2, what="an error for NaN")
    d.gripper.publish(Float64(data=7.0))
    d.wait(lambda: len(d.errors) >= 3, what="an error for a bad gripper command")
    assert "expected 1 (open) or 0 (closed)" in d.errors[-1]
    response = d.reset(-4, 0)
    assert not response.success and "env id must be non-negative" in response.message
    d.step(np.zeros(7), 1.0)  # still running, still answering
    assert sim.popen.poll() is None


def test_realtime_mode_steps_on_its_own_clock(fleet, monkeypatch):
    from flame_bringup.processes import resolve_executable, ros_params
    fleet.start("sim_node", [str(resolve_executable("flame_sim", "sim_node")), "--ros-args", "-r", "__ns:=/robot_2",
                             *ros_params(task=TASK, env_id=1, mode="realtime")])
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    d = Driver("/robot_2", int(fleet.env["ROS_DOMAIN_ID"]))
    try:
        d.wait(lambda: len(d.joints) >= 5, timeout=60, what="joint_states without any command")
        start, t0 = len(d.joints), time.monotonic()
        time.sleep(1.0)
        rate = (len(d.joints) - start) / (time.monotonic() - t0)
        assert 10 <= rate <= 30, f"{rate:.1f} steps/s; the control rate is 20 Hz"
        before = d.joints[-1].position[0]
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:  # a teleoperator streaming commands
            d.velocity.publish(Float64MultiArray(data=[0.4, 0, 0, 0, 0, 0, 0]))
            time.sleep(0.05)
        assert d.joints[-1].position[0] - before > 0.2
    finally:
        d.close()
