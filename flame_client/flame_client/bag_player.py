"""The bag player: plays a rosbag2 bag back onto its topics, as `ros2 bag play` does.

    ./flame run flame_client bag_player --ros-args -p bag:=bags/close_box/env_3/episode_000 -p rate:=2.0
    ./flame run flame_client bag_player --ros-args -r __ns:=/robot_9 \
        -p bag:=bags/close_box/env_3/episode_000 -p mode:=lockstep

`timed` (the default) plays any bag, MCAP or sqlite3, ours or a stock `ros2 bag record`, with the
recorded timing scaled by `rate`, from `start_offset` seconds in, over and over with `loop`; only
`topics` if given, renamed by `remap` ("/from:=/to") and put under `namespace`; /clock carries the
bag's time for `use_sim_time` nodes. The messages go out as the bytes that were recorded.

`lockstep` replays a demonstration into a lockstep robot in the node's namespace: the robot is
reset to the bag's environment and episode seed (its FLAME description), then sent the recorded
commands one control step at a time, each after the robot's state for the step before. It then
says how far the robot's joints strayed from the recorded ones and whether the episode ended in
success as it did when recorded (and writes that to `report`, JSON, when given).
"""

from __future__ import annotations

import importlib
import json
import sys
import time
from pathlib import Path

import numpy as np
from builtin_interfaces.msg import Time
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosbags.rosbag2 import Reader
from rosgraph_msgs.msg import Clock

from flame_learning import bags
from flame_learning.dataset import decode_bag
from flame_transport import robot_contract as contract
from flame_transport.node_runner import StartupError, run_node
from flame_transport.parameters import AUTO_DECLARE, ParameterSpec, declare_parameters

MODES = ("timed", "lockstep")
PLAYBACK_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
SUBSCRIBER_WAIT_S = 30.0
# Discovery is two-sided: the player sees a subscriber before that subscriber has always seen the player, and a
# reliable message sent in between reaches it only on a later resend (~0.3 s late measured on 2 cores) — the first
# message's timing lost. A moment after the match lets the other side catch up.
DISCOVERY_SETTLE_S = 0.5

PARAMETERS = [
    ParameterSpec("bag", "", "the bag folder to play (holding metadata.yaml), MCAP or sqlite3 (required)"),
    ParameterSpec("mode", "timed", "timed: play the topics with the recorded timing; lockstep: replay the "
                  "recorded commands into a lockstep robot in this node's namespace, a step at a time"),
    ParameterSpec("rate", 1.0, "timed: playback speed, 1.0 as recorded", low=1e-3, high=1000.0),
    ParameterSpec("loop", False, "timed: play the bag again and again until stopped"),
    ParameterSpec("start_offset", 0.0, "timed: seconds into the bag to start from", low=0.0),
    ParameterSpec("topics", [""], "timed: the topics to play, as recorded; [''] plays every topic"),
    ParameterSpec("remap", [""], "timed: renames, each '/recorded:=/played'"),
    ParameterSpec("namespace", "", "timed: a namespace put in front of every played topic, e.g. /robot_9"),
    ParameterSpec("wait_for_subscribers", 0, f"timed: before playing, wait (up to {SUBSCRIBER_WAIT_S:g} s) until "
                  f"every played topic has this many subscribers (then {DISCOVERY_SETTLE_S:g} s more, for their "
                  "side of discovery), so that the first messages are neither lost nor late", low=0),
    ParameterSpec("delay", 0.0, "timed: seconds to wait before playing (for discovery)", low=0.0),
    ParameterSpec("clock", True, "timed: publish /clock with the bag's time (for use_sim_time nodes)"),
    ParameterSpec("clock_rate", 40.0, "timed: /clock messages per second of wall time between messages", low=1.0),
    ParameterSpec("step_timeout", 10.0, "lockstep: seconds to wait for the robot's state after a command",
                  low=1e-3),
    ParameterSpec("report", "", "lockstep: a JSON file to write the replay's outcome to"),
]


def message_class(type_name: str):
    """'sensor_msgs/msg/JointState' -> the installed Python message class."""
    package, kind, name = (type_name.split("/") + ["", ""])[:3]
    try:
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ImportError, AttributeError, ValueError):
        return None


def _stamp(nanoseconds: int) -> Time:
    return Time(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


class BagPlayer(Node):
    def __init__(self):
        super().__init__("bag_player", **AUTO_DECLARE)
        p = declare_parameters(self, PARAMETERS)
        if not p["bag"]:
            raise StartupError("parameter 'bag' is required (e.g. -p bag:=bags/close_box/env_3/episode_000)")
        if p["mode"] not in MODES:
            raise StartupError(f"mode must be one of {', '.join(MODES)}, got '{p['mode']}'")
        self.bag = Path(p["bag"])
        if not (self.bag / "metadata.yaml").is_file():
            raise StartupError(f"bag {self.bag} holds no metadata.yaml (not a rosbag2 bag folder, or half-written)")
        self.p = p
        self.remap = {}
        for rule in filter(None, p["remap"]):
            source, sep, target = rule.partition(":=")
            if not sep or not source.startswith("/") or not target.startswith("/"):
                raise StartupError(f"remap rule '{rule}' is not '/recorded:=/played'")
            self.remap[source] = target
        self.wanted = set(filter(None, p["topics"]))
        self.clock = self.create_publisher(Clock, "/clock", 10) if p["clock"] and p["mode"] == "timed" else None
        self.driver = (contract.LockstepDriver(self, timeout=p["step_timeout"]) if p["mode"] == "lockstep"
                       else None)

    def played_name(self, recorded: str) -> str:
        name = self.remap.get(recorded, recorded)
        return f"{self.p['namespace'].rstrip('/')}{name}" if self.p["namespace"] else name

    # -- timed -----------------------------------------------------------------------------
    def play(self) -> None:
        try:
            reader = Reader(self.bag)
            reader.open()
        except Exception as err:  # noqa: BLE001 - rosbags raises many types for a bad bag
            raise StartupError(f"cannot open bag {self.bag}: {type(err).__name__}: {err}") from None
        try:
            connections = self._open_publishers(reader)
            self._wait_for_subscribers(set(connections.values()))
            time.sleep(self.p["delay"])
            first = reader.start_time + int(self.p["start_offset"] * 1e9)
            chosen = [c for c in reader.connections if c.id in connections]
            self.get_logger().info(
                f"playing {self.bag}: {sum(c.msgcount for c in chosen)} message(s) on {len(chosen)} topic(s), "
                f"{(reader.end_time - first) / 1e9:.1f} s of bag time at rate {self.p['rate']:g}"
                + (", looping" if self.p["loop"] else ""))
            while True:
                started = time.monotonic()
                played = self._play_once(reader, connections, first)
                self.get_logger().info(f"played {played} message(s) in {time.monotonic() - started:.1f} s")
                if not self.p["loop"]:
                    return
        finally:
            reader.close()

    def _open_publishers(self, reader: Reader) -> dict:
        publishers, skipped = {}, []
        unknown = self.wanted - {c.topic for c in reader.connections}
        if unknown:
            raise StartupError(f"bag {self.bag} has no topic(s) {', '.join(sorted(unknown))}; it has: "
                               f"{', '.join(sorted({c.topic for c in reader.connections}))}")
        by_topic = {}
        for connection in reader.connections:
            if self.wanted and connection.topic not in self.wanted:
                continue
            cls = message_class(connection.msgtype)
            if cls is None:
                skipped.append(f"{connection.topic} ({connection.msgtype})")
                continue
            name = self.played_name(connection.topic)
            if name not in by_topic:
                by_topic[name] = self.create_publisher(cls, name, PLAYBACK_QOS)
            publishers[connection.id] = by_topic[name]
        if skipped:  # named, never dropped in silence
            self.get_logger().warning(f"not playing {len(skipped)} topic(s) whose message types are not "
                                      f"installed: {', '.join(skipped)}")
        if not publishers:
            raise StartupError(f"bag {self.bag}: nothing to play")
        return publishers

    def _wait_for_subscribers(self, publishers: set) -> None:
        wanted, deadline = self.p["wait_for_subscribers"], time.monotonic() + SUBSCRIBER_WAIT_S
        while wanted and any(p.get_subscription_count() < wanted for p in publishers):
            if time.monotonic() > deadline:
                lonely = sorted(p.topic_name for p in publishers if p.get_subscription_count() < wanted)
                self.get_logger().warning(f"playing although {', '.join(lonely)} has fewer than {wanted} "
                                          f"subscriber(s) after {SUBSCRIBER_WAIT_S:g} s")
                return
            time.sleep(0.05)
        if wanted:
            time.sleep(DISCOVERY_SETTLE_S)

    def _play_once(self, reader: Reader, publishers: dict, first: int) -> int:
        wall_start, rate, played = time.monotonic(), self.p["rate"], 0
        clock_period = 1.0 / self.p["clock_rate"]
        chosen = [c for c in reader.connections if c.id in publishers]
        for connection, stamp, raw in reader.messages(connections=chosen, start=first):
            due = wall_start + (stamp - first) / 1e9 / rate
            while (wait := due - time.monotonic()) > 0:
                if self.clock is not None:  # the bag's time advances between messages too
                    elapsed = (time.monotonic() - wall_start) * rate
                    self.clock.publish(Clock(clock=_stamp(first + int(elapsed * 1e9))))
                time.sleep(min(wait, clock_period))
            if self.clock is not None:
                self.clock.publish(Clock(clock=_stamp(stamp)))
            publishers[connection.id].publish(bytes(raw))
            played += 1
        return played

    # -- lockstep --------------------------------------------------------------------------
    def replay(self) -> None:
        try:
            episode = decode_bag(self.bag)
        except bags.BagError as err:
            raise StartupError(f"lockstep replay needs a FLAME demonstration bag: {err}") from None
        description = episode.description
        env_id, seed = int(description["env_id"]), int(description["episode_seed"])
        self.get_logger().info(f"replaying {self.bag} ({description.get('task')} env {env_id}, episode seed "
                               f"{seed}, {episode.steps} steps) into {self.get_namespace()}")
        self.driver.wait_for_robot()
        state = self.driver.reset(env_id, seed)
        deviations = [self._deviation(state, episode.arm_positions[0])]
        for step in range(episode.steps):
            self.driver.command(episode.velocities[step], episode.gripper[step])
            state = self.driver.state()
            deviations.append(self._deviation(state, episode.arm_positions[step + 1]))
        success = bool(state[contract.TASK_SUCCESS].data)
        outcome = {"bag": str(self.bag), "env_id": env_id, "episode_seed": seed, "steps": episode.steps,
                   "max_joint_deviation": max(deviations), "success": success,
                   "recorded_success": bool(description.get("success", True))}
        self.get_logger().info(f"replayed {episode.steps} steps: the joints strayed at most "
                               f"{outcome['max_joint_deviation']:.3g} rad from the recording; "
                               f"success {success} (recorded: {outcome['recorded_success']})")
        if self.p["report"]:
            Path(self.p["report"]).write_text(json.dumps(outcome, indent=1) + "\n")

    @staticmethod
    def _deviation(state: dict, recorded: np.ndarray) -> float:
        return float(np.max(np.abs(np.asarray(state[contract.JOINT_STATES].position[:7]) - recorded)))


def _run(node: BagPlayer) -> None:
    node.play() if node.driver is None else node.replay()


def main() -> int:
    return run_node("bag_player", BagPlayer, main_thread=_run, parameters=PARAMETERS, summary=__doc__)


if __name__ == "__main__":
    sys.exit(main())
