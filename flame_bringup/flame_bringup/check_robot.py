"""`./flame check-robot --namespace /robot_1 [--move]`: does a running robot driver fit the robot
contract (flame_transport/robot_contract.py)? For driver authors swapping the sim node for a real
Panda. Each check is a row of a pass/fail table; the exit code is 0 when every check passes.

Without `--move` nothing moves: the checker only listens, and sends zero velocities. With `--move`
it turns the wrist (joint 7) by about 0.1 rad and back, at a tenth of its velocity limit.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
import rclpy

from flame_transport import robot_contract as contract
from flame_transport.node_runner import BackgroundSpinner
from flame_transport.panda_spec import PREFIXES, VELOCITY_LIMITS, PandaJoints

MIN_JOINT_STATES_HZ = 10.0
MIN_CAMERA_HZ = 5.0
LISTEN_S = 2.0
STILL = 0.05          # rad/s: joints count as still below this
MOVE_JOINT = 6        # the wrist: the smallest motion of the arm
MOVE_SPEED = 0.1      # of the joint's velocity limit
MOVE_S = 0.5


@dataclass
class Check:
    name: str
    passed: bool
    detail: str


class _Listener:
    """The latest messages and their arrival times on the robot's state topics."""

    def __init__(self, node):
        self.lock = threading.Lock()
        self.arrivals = {topic: [] for topic in contract.STATE_TOPICS}
        self.latest = {}
        for topic in contract.STATE_TOPICS:
            node.create_subscription(topic.msg_type, topic.name, lambda msg, t=topic: self._on(t, msg), contract.QOS)

    def _on(self, topic, msg) -> None:
        with self.lock:
            self.arrivals[topic].append(time.monotonic())
            self.latest[topic] = msg

    def rate(self, topic, since: float) -> float:
        with self.lock:
            times = [t for t in self.arrivals[topic] if t >= since]
        return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 0.0

    def get(self, topic):
        with self.lock:
            return self.latest.get(topic)


def _types(node, namespace: str) -> list[Check]:
    checks = []
    for topic, side in [(t, "publishes") for t in contract.STATE_TOPICS] + \
                       [(t, "subscribes") for t in contract.COMMAND_TOPICS]:
        name = f"{namespace}/{topic.name}"
        infos = (node.get_publishers_info_by_topic(name) if side == "publishes"
                 else node.get_subscriptions_info_by_topic(name))
        infos = [i for i in infos if i.node_name != node.get_name()]
        types = sorted({i.topic_type for i in infos})
        ok = types == [topic.type_name]
        verb = "publishes" if side == "publishes" else "subscribes to"
        detail = (f"the driver {verb} it, {topic.type_name}" if ok else
                  f"types {', '.join(types)}; {topic.type_name} wanted" if types else
                  f"nobody {verb} it")
        if topic == contract.TASK_SUCCESS and not types:  # the sim's judge: a real robot has none
            ok, detail = True, "not published (a simulator's; a real robot need not)"
        checks.append(Check(f"topic {topic.name}", ok, detail))
    return checks


def _joint_names(msg) -> Check:
    if msg is None:
        return Check("joint names", False, "no joint_states received")
    names = list(msg.name)
    for prefix in PREFIXES:
        wanted = PandaJoints(prefix).arm_joints
        if all(n in names for n in wanted):
            return Check("joint names", True, f"{prefix}joint1 … {prefix}joint7" +
                         (f" (+ {len(names) - 7} more)" if len(names) > 7 else ""))
    return Check("joint names", False, f"{names[:9]}: " + " or ".join(f"{p}joint1 … 7" for p in PREFIXES) + " wanted")


def _image(image, info) -> list[Check]:
    if image is None:
        return [Check("image", False, "no image received"), Check("camera_info", False, "no image to compare with")]
    size_ok = image.width > 0 and image.height > 0 and image.step >= 3 * image.width \
        and len(image.data) == image.height * image.step
    checks = [Check("image", image.encoding in ("rgb8", "bgr8") and size_ok,
                    f"{image.encoding} {image.width}x{image.height}, step {image.step}, {len(image.data)} bytes"
                    + ("" if image.encoding in ("rgb8", "bgr8") else "; rgb8 or bgr8 wanted"))]
    if info is None:
        return checks + [Check("camera_info", False, "no camera_info received")]
    fx, fy, cx, cy = info.k[0], info.k[4], info.k[2], info.k[5]
    problems = [p for p, bad in (
        (f"size {info.width}x{info.height} is not the image's",
         (info.width, info.height) != (image.width, image.height)),
        ("focal lengths not positive", not (fx > 0 and fy > 0)),
        ("principal point outside the image", not (0 <= cx <= image.width and 0 <= cy <= image.height)),
        (f"frame '{info.header.frame_id}' is not the image's '{image.header.frame_id}'",
         info.header.frame_id != image.header.frame_id)) if bad]
    return checks + [Check("camera_info", not problems, "; ".join(problems) or
                           f"{info.width}x{info.height}, fx {fx:.1f}, fy {fy:.1f}, frame {info.header.frame_id}")]


def _arm(msg) -> tuple[np.ndarray, np.ndarray]:
    """Arm positions and velocities, by name when named."""
    names = list(msg.name)
    index = [next((i for i, n in enumerate(names) if n.endswith(f"joint{k}") and "finger" not in n), k - 1)
             for k in range(1, 8)] if names else list(range(7))
    velocity = np.asarray(msg.velocity, dtype=float) if len(msg.velocity) else np.zeros(len(msg.position))
    return np.asarray(msg.position, dtype=float)[index], velocity[index]


def _drive(publisher, velocity, seconds: float) -> None:
    message = contract.VELOCITY_COMMAND.msg_type(data=[float(v) for v in velocity])
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        publisher.publish(message)
        time.sleep(0.02)


def _zero_velocity(listener, publisher) -> Check:
    before = time.monotonic()
    _drive(publisher, np.zeros(7), 0.5)
    msg = listener.get(contract.JOINT_STATES)
    if msg is None or listener.rate(contract.JOINT_STATES, before) == 0.0:
        return Check("zero velocity", False, "joint_states stopped while zero velocities were sent")
    _positions, velocities = _arm(msg)
    fastest = float(np.max(np.abs(velocities)))
    return Check("zero velocity", fastest < STILL, f"the fastest arm joint at {fastest:.3f} rad/s"
                 + ("" if fastest < STILL else f" (still means below {STILL})"))


def _move(listener, publisher) -> Check:
    start, _ = _arm(listener.get(contract.JOINT_STATES))
    speed = MOVE_SPEED * VELOCITY_LIMITS[MOVE_JOINT]
    command = np.zeros(7)
    command[MOVE_JOINT] = speed
    _drive(publisher, command, MOVE_S)
    _drive(publisher, np.zeros(7), 0.3)
    middle, _ = _arm(listener.get(contract.JOINT_STATES))
    _drive(publisher, -command, MOVE_S)
    _drive(publisher, np.zeros(7), 0.3)
    end, _ = _arm(listener.get(contract.JOINT_STATES))
    moved, back = middle[MOVE_JOINT] - start[MOVE_JOINT], end[MOVE_JOINT] - start[MOVE_JOINT]
    others = float(np.max(np.abs(np.delete(middle - start, MOVE_JOINT))))
    expected = speed * MOVE_S
    ok = 0.5 * expected <= moved <= 1.5 * expected and abs(back) < 0.25 * expected and others < 0.02
    return Check("move joint 7", ok, f"+{expected:.3f} rad commanded: moved {moved:+.3f}, back to {back:+.3f}, "
                 f"other joints at most {others:.3f}")


def check_robot(namespace: str, move: bool = False, timeout: float = 10.0) -> list[Check]:
    namespace = "/" + namespace.strip("/")
    rclpy.init()
    node = rclpy.create_node("check_robot", namespace=namespace)
    spinner = BackgroundSpinner(node)
    try:
        listener = _Listener(node)
        velocity = node.create_publisher(contract.VELOCITY_COMMAND.msg_type, contract.VELOCITY_COMMAND.name,
                                         contract.QOS)
        deadline = time.monotonic() + timeout
        while listener.get(contract.JOINT_STATES) is None and time.monotonic() < deadline:
            time.sleep(0.05)
        since = time.monotonic()
        time.sleep(LISTEN_S)
        checks = _types(node, namespace)
        checks.append(_joint_names(listener.get(contract.JOINT_STATES)))
        for topic, minimum in ((contract.JOINT_STATES, MIN_JOINT_STATES_HZ), (contract.IMAGE, MIN_CAMERA_HZ)):
            rate = listener.rate(topic, since)
            checks.append(Check(f"rate {topic.name}", rate >= minimum, f"{rate:.1f} Hz (at least {minimum:g})"))
        checks += _image(listener.get(contract.IMAGE), listener.get(contract.CAMERA_INFO))
        if listener.get(contract.JOINT_STATES) is not None:
            checks.append(_zero_velocity(listener, velocity))
            if move:
                checks.append(_move(listener, velocity))
        return checks
    finally:
        spinner.close()
        rclpy.try_shutdown()


def print_checks(namespace: str, checks: list[Check]) -> int:
    width = max(len(c.name) for c in checks)
    print(f"robot contract check of {namespace}:")
    for c in checks:
        print(f"  {'PASS' if c.passed else 'FAIL'}  {c.name:<{width}}  {c.detail}")
    failed = [c.name for c in checks if not c.passed]
    print(f"{len(checks) - len(failed)} of {len(checks)} checks passed" + (f"; failed: {', '.join(failed)}"
                                                                          if failed else ""))
    return 1 if failed else 0
