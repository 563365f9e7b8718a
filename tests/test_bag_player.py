"""The bag player (flame_client bag_player): a recorded demonstration replayed in lockstep into a
fresh sim node reproduces it, and any rosbag2 bag — ours, or a stock one without FLAME's metadata,
MCAP or sqlite3 — plays onto its topics with its timing, renamed, filtered and with /clock."""

from __future__ import annotations

import json
import time

import pytest
import rclpy
from fleet import Fleet
from rosbags.rosbag2 import StoragePlugin, Writer
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from flame_bringup.processes import resolve_executable, ros_params
from flame_learning import bags
from flame_learning.dataset import decode_bag

# The whole module is slow-tier: every test records or replays through sim nodes (~75 s).
pytestmark = pytest.mark.slow

TASK, ENV = "slide_block_to_target", 6


def _sim(fleet: Fleet, name: str, namespace: str):
    sim = fleet.start(name, [str(resolve_executable("flame_sim", "sim_node")), "--ros-args", "-r",
                             f"__ns:={namespace}", *ros_params(task=TASK, env_id=ENV, image_size=64)])
    sim.wait_for_log("commands on", timeout=120)
    return sim


def _player(fleet: Fleet, name: str, *args: str, **params):
    return fleet.start(name, [str(resolve_executable("flame_client", "bag_player")), "--ros-args", *args,
                              *ros_params(**params)])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One demonstration recorded through a lockstep sim node."""
    tmp = tmp_path_factory.mktemp("recorded")
    fleet = Fleet(tmp / "logs")
    try:
        _sim(fleet, "sim", "/robot_6")
        recorder = fleet.start("recorder", [str(resolve_executable("flame_client", "demo_recorder")), "--ros-args",
                                            "-r", "__ns:=/robot_6", *ros_params(task=TASK, env_ids=[ENV], demos=1,
                                                                                bag_root=str(tmp / "bags"))])
        assert recorder.wait(timeout=240) == 0, recorder.log[-3000:]
    finally:
        fleet.close()
    return bags.env_dir(tmp / "bags", TASK, ENV) / "episode_000"


def test_a_demonstration_replayed_in_lockstep_into_a_fresh_sim_node_reproduces_it(recorded, fleet, tmp_path):
    _sim(fleet, "replay_sim", "/replay")  # another robot, another namespace: only the bag says what to do
    report = tmp_path / "replay.json"
    player = _player(fleet, "player", "-r", "__ns:=/replay", bag=str(recorded), mode="lockstep", report=str(report))
    assert player.wait(timeout=180) == 0, player.log[-3000:]
    outcome = json.loads(report.read_text())
    assert outcome["steps"] == decode_bag(recorded).steps > 10
    assert outcome["max_joint_deviation"] <= 1e-6, outcome
    assert outcome["success"] is True and outcome["recorded_success"] is True


class _Listener:
    def __init__(self, node, msg_type, topic: str):
        self.messages, self.arrivals = [], []
        node.create_subscription(msg_type, topic, self._on, 100)

    def _on(self, msg) -> None:
        self.messages.append(msg)
        self.arrivals.append(time.monotonic())


def _listen(fleet: Fleet, monkeypatch, topics: dict, start_player, until, timeout: float = 120.0):
    monkeypatch.setenv("ROS_DOMAIN_ID", fleet.env["ROS_DOMAIN_ID"])
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    rclpy.init()
    try:
        node = rclpy.create_node("listener")
        listeners = {topic: _Listener(node, msg_type, topic) for topic, msg_type in topics.items()}
        player = start_player()
        deadline = time.monotonic() + timeout
        while not until(listeners) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        node.destroy_node()
    finally:
        rclpy.shutdown()
    return listeners, player


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_a_stock_bag_without_flame_metadata_plays_with_its_timing_remapped_and_with_a_clock(
        fleet, tmp_path, monkeypatch, storage):
    bag = tmp_path / f"stock_{storage.name.lower()}"
    with Writer(bag, version=8, storage_plugin=storage) as writer:  # what `ros2 bag record` would write
        chatter = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=bags.TYPESTORE)
        other = writer.add_connection("/other", "std_msgs/msg/String", typestore=bags.TYPESTORE)
        for i in range(6):
            stamp = 1_000_000_000 * 1000 + i * 200_000_000  # every 0.2 s of bag time
            writer.write(chatter, stamp, bags.TYPESTORE.serialize_cdr(String(data=f"hello {i}"), "std_msgs/msg/String"))
            writer.write(other, stamp, bags.TYPESTORE.serialize_cdr(String(data="no"), "std_msgs/msg/String"))
    # Half speed, from 0.2 s in, only /chatter, renamed and namespaced.
    listeners, player = _listen(
        fleet, monkeypatch, {"/robot_9/talk": String, "/robot_9/other": String, "/clock": Clock},
        lambda: _player(fleet, "player", bag=str(bag), rate=0.5, start_offset=0.2, topics=["/chatter"],
                        remap=["/chatter:=/talk"], namespace="/robot_9", wait_for_subscribers=1),
        until=lambda ls: len(ls["/robot_9/talk"].messages) >= 5)
    assert player.wait(timeout=60) == 0, player.log[-3000:]
    talk = listeners["/robot_9/talk"]
    assert [m.data for m in talk.messages] == [f"hello {i}" for i in range(1, 6)]
    gaps = [b - a for a, b in zip(talk.arrivals, talk.arrivals[1:])]
    assert all(0.25 < gap < 0.7 for gap in gaps), gaps  # 0.2 s of bag time at rate 0.5: 0.4 s
    assert not listeners["/robot_9/other"].messages
    clock = [c.clock.sec + c.clock.nanosec / 1e9 for c in listeners["/clock"].messages]
    assert clock and clock == sorted(clock) and 1000.2 <= clock[0] and clock[-1] <= 1001.0 + 1e-6


def test_our_bag_plays_onto_the_robots_topics(recorded, fleet, tmp_path, monkeypatch):
    from sensor_msgs.msg import JointState

    steps = decode_bag(recorded).steps
    listeners, player = _listen(
        fleet, monkeypatch, {"/robot_6/joint_states": JointState},
        lambda: _player(fleet, "player", bag=str(recorded), rate=20.0, clock=False, wait_for_subscribers=1,
                        topics=["/robot_6/joint_states"]),
        until=lambda ls: len(ls["/robot_6/joint_states"].messages) >= steps + 1)
    assert player.wait(timeout=60) == 0, player.log[-3000:]
    assert len(listeners["/robot_6/joint_states"].messages) == steps + 1
    assert "played" in player.log


def test_bad_bags_and_topics_are_named(fleet, tmp_path, recorded):
    missing = _player(fleet, "missing", bag=str(tmp_path / "nowhere"))
    assert missing.wait(timeout=60) == 2 and "holds no metadata.yaml" in missing.log
    wrong = _player(fleet, "wrong", bag=str(recorded), topics=["/nope"])
    assert wrong.wait(timeout=60) == 2 and "has no topic(s) /nope; it has: /robot_6/camera" in wrong.log
