"""A bystander on the fleet's domain that prints what it hears, one line each, stamped with the wall-clock
time (time.time()): when each robot's heartbeats are first heard and when they are heard again after a
silence, and the stages of the instructions the robots named serve (their action feedback).

    python probe.py [--gap S] [ROBOT ...]

    1712345678.123 first robot_a0
    1712345680.001 feedback robot_b0 received
    1712345701.456 back robot_b0 after 26.1 s

A silence is a gap between heartbeats longer than S seconds (default 1.5; robots beat every 0.5 s).
"""

import argparse
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.qos import QoSProfile

from flame_msgs.action import Instruction
from flame_msgs.msg import Heartbeat
from flame_transport import names


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--gap", type=float, default=1.5)
    parser.add_argument("robots", nargs="*", help="robots (in /<id>) whose instruction feedback to print")
    args = parser.parse_args()
    rclpy.init()
    node = rclpy.create_node("probe")
    last: dict[str, float] = {}

    def heard(msg: Heartbeat) -> None:
        now = time.time()
        before = last.get(msg.client_id)
        if before is None:
            print(f"{now:.3f} first {msg.client_id}", flush=True)
        elif now - before > args.gap:
            print(f"{now:.3f} back {msg.client_id} after {now - before:.1f} s", flush=True)
        last[msg.client_id] = now

    node.create_subscription(Heartbeat, names.heartbeat_topic(names.AGGREGATOR_NODE), heard, names.HEARTBEAT_QOS)
    for robot in args.robots:
        node.create_subscription(
            Instruction.Impl.FeedbackMessage, f"/{robot}/instruction/_action/feedback",
            lambda msg, robot=robot: print(f"{time.time():.3f} feedback {robot} {msg.feedback.stage}", flush=True),
            QoSProfile(depth=10))  # as rclpy's action clients subscribe
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


if __name__ == "__main__":
    main()
