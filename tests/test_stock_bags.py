"""Training on any bag with the robot contract's topics: a bag recorded from a real-time sim node by
a plain rosbags-based recorder (not ours: no FLAME metadata, streams at their own rates) is aligned
by the time each message was logged, and its topics may go by other names."""

from __future__ import annotations

import time

import numpy as np
import pytest
import rclpy
from rosbags.rosbag2 import StoragePlugin, Writer
from std_msgs.msg import Float64, Float64MultiArray

from flame_bringup.processes import resolve_executable, ros_params
from flame_learning import bags
from flame_learning.dataset import BagTopics, decode_bag, load_client_data
from flame_learning.policy import make_policy
from flame_learning.training import TrainConfig, train
from flame_transport import robot_contract as contract

# Slow tier: records a realtime robot into stock bags (~25 s).
pytestmark = pytest.mark.slow

NAMESPACE = "/rt"
RENAMED_IMAGE = "/camera/color/image_raw"


def _record_realtime_robot(fleet, monkeypatch, bag, storage, image_topic=None, seconds: float = 3.0) -> dict:
    """Drive the robot with velocity and gripper commands at 10 Hz while writing what goes by, as
    `ros2 bag record` would: every message, raw, with its arrival time. Returns what was logged."""
    monkeypatch.setenv("ROS_DOMAIN_ID", fleet.env["ROS_DOMAIN_ID"])
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    logged = {topic: [] for topic in (contract.IMAGE, contract.JOINT_STATES, contract.VELOCITY_COMMAND,
                                       contract.GRIPPER_COMMAND)}
    rclpy.init()
    try:
        node = rclpy.create_node("plain_recorder", namespace=NAMESPACE)
        with Writer(bag, version=8, storage_plugin=storage) as writer:
            connections = {}
            for topic in logged:
                name = image_topic if topic == contract.IMAGE and image_topic else f"{NAMESPACE}/{topic.name}"
                connections[topic] = writer.add_connection(name, topic.type_name, typestore=bags.TYPESTORE)

            def write(topic, raw):
                stamp = time.time_ns()
                writer.write(connections[topic], stamp, raw)
                logged[topic].append((stamp, bytes(raw)))

            for topic in logged:
                node.create_subscription(topic.msg_type, topic.name, lambda raw, t=topic: write(t, raw),
                                         contract.QOS, raw=True)
            velocity = node.create_publisher(Float64MultiArray, contract.VELOCITY_COMMAND.name, contract.QOS)
            gripper = node.create_publisher(Float64, contract.GRIPPER_COMMAND.name, contract.QOS)
            deadline = time.monotonic() + 60
            while velocity.get_subscription_count() < 2 and time.monotonic() < deadline:  # the robot and us
                rclpy.spin_once(node, timeout_sec=0.05)
            started = next_command = time.monotonic()
            k = 0
            while time.monotonic() - started < seconds:
                if time.monotonic() >= next_command:
                    if k % 10 == 0:
                        gripper.publish(Float64(data=float((k // 10) % 2)))
                    velocity.publish(Float64MultiArray(data=[0.3 * np.sin(0.5 * k)] + [0.0] * 5 + [0.2]))
                    k, next_command = k + 1, next_command + 0.1
                rclpy.spin_once(node, timeout_sec=0.01)
            for _ in range(20):
                rclpy.spin_once(node, timeout_sec=0.02)
        node.destroy_node()
    finally:
        rclpy.shutdown()
    return logged


@pytest.fixture
def realtime_robot(fleet):
    sim = fleet.start("sim", [str(resolve_executable("flame_sim", "sim_node")), "--ros-args", "-r",
                              f"__ns:={NAMESPACE}", *ros_params(task="close_box", env_id=2, mode="realtime",
                                                                image_size=64)])
    sim.wait_for_log("commands on", timeout=120)
    return sim


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_a_stock_bag_of_a_realtime_robot_is_aligned_by_time_and_trains(realtime_robot, fleet, monkeypatch, tmp_path,
                                                                        storage):
    bag = tmp_path / "demos" / "rosbag2_2026_12_15-10_00_00"
    bag.parent.mkdir()
    logged = _record_realtime_robot(fleet, monkeypatch, bag, storage)
    episode = decode_bag(bag)
    assert episode.description == {"aligned": "by time", "steps": episode.steps}
    # Each step: a velocity command, with the latest image and joint state logged before it.
    decoded = {t: [(s, bags.TYPESTORE.deserialize_cdr(raw, t.type_name)) for s, raw in logged[t]] for t in logged}
    first_state = max(decoded[contract.IMAGE][0][0], decoded[contract.JOINT_STATES][0][0])
    commands = [(s, m) for s, m in decoded[contract.VELOCITY_COMMAND] if s >= first_state]
    assert episode.steps == len(commands) >= 20
    np.testing.assert_array_equal(episode.velocities, [m.data for _, m in commands])
    for k, (stamp, _msg) in enumerate(commands):
        joints = [m for s, m in decoded[contract.JOINT_STATES] if s <= stamp][-1]
        np.testing.assert_array_equal(episode.arm_positions[k], joints.position[:7])
        grips = [m.data for s, m in decoded[contract.GRIPPER_COMMAND] if s <= stamp]
        assert episode.gripper[k] == (grips[-1] if grips else 1.0)
    assert len(decoded[contract.JOINT_STATES]) > len(commands)  # the robot's own rate, not the commands'
    assert episode.images.shape == (episode.steps + 1, 64, 64, 3)
    # It trains like any robot's demonstrations.
    data = load_client_data(bag.parent, image_size=64, train_fraction=1.0)
    losses = train(make_policy(64), data.train, TrainConfig(local_epochs=1, batch_size=16))
    assert np.isfinite(losses.behaviour) and losses.objects is None and len(data.train) == episode.steps


def test_a_stock_bag_names_its_own_topics(realtime_robot, fleet, monkeypatch, tmp_path):
    bag = tmp_path / "renamed"
    _record_realtime_robot(fleet, monkeypatch, bag, StoragePlugin.MCAP, image_topic=RENAMED_IMAGE, seconds=2.0)
    with pytest.raises(bags.BagError, match="holds 0 images"):
        decode_bag(bag)
    episode = decode_bag(bag, BagTopics(image=RENAMED_IMAGE))
    assert episode.steps >= 10 and episode.images.shape[1:] == (64, 64, 3)
    assert BagTopics.from_node_config({"topic-image": RENAMED_IMAGE}) == BagTopics(image=RENAMED_IMAGE)
