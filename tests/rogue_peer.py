"""A peer on the fleet's DDS domain that lies: bad registrations and poisoned global models.

    python rogue_peer.py registrations   # malformed, oversized and repeated RegisterClient requests
    python rogue_peer.py models          # global models that must not decode, and junk of another run
    python rogue_peer.py burst           # 500 registrations at once

It prints what the aggregator answered, one line per request, and exits 0 when done.
"""

import sys
import time

import numpy as np
import rclpy

from flame_msgs.msg import GlobalModel, Header, Tensor
from flame_msgs.msg import ArrayRecord as RosArrayRecord
from flame_msgs.srv import RegisterClient
from flame_transport import names
from flame_transport.codec import tensors_digest


def registrations(node) -> None:
    client = node.create_client(RegisterClient, names.register_service(names.AGGREGATOR_NODE))
    assert client.wait_for_service(timeout_sec=60), "no aggregator"
    requests = {
        "bad action name": RegisterClient.Request(client_id="rogue_a", instruction_action="/not a valid//name!"),
        "huge client id": RegisterClient.Request(client_id="x" * 100_000, instruction_action="/rogue_b/instruction"),
        "absurd samples": RegisterClient.Request(client_id="rogue_c", num_samples=10**15,
                                                 instruction_action="/rogue_c/instruction"),
        "empty id": RegisterClient.Request(client_id="", instruction_action="/rogue_d/instruction"),
    }
    # The same id again and again (a robot restarting in a loop), then under another action name.
    requests.update({f"repeat {i}": RegisterClient.Request(client_id="rogue_e", instruction_action="/rogue_e/instruction")
                     for i in range(30)})
    requests["moved"] = RegisterClient.Request(client_id="rogue_e", instruction_action="/elsewhere/instruction")
    for what, request in requests.items():
        future = client.call_async(request)
        rclpy.spin_until_future_complete(node, future, timeout_sec=30)
        response = future.result()
        print(f"{what}: accepted={response.accepted} reason={response.reason[:200]}", flush=True)


def burst(node, count: int = 500) -> None:
    # Its own reader keeps every answer: the burst is of requests, and this one client stands for many.
    client = node.create_client(RegisterClient, names.register_service(names.AGGREGATOR_NODE),
                                qos_profile=names.REGISTRATION_QOS)
    assert client.wait_for_service(timeout_sec=60), "no aggregator"
    started = time.monotonic()
    futures = [client.call_async(RegisterClient.Request(client_id=f"burst_{i}",
                                                        instruction_action=f"/burst_{i}/instruction"))
               for i in range(count)]
    deadline = started + 120
    while not all(f.done() for f in futures) and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    answered = [f for f in futures if f.done()]
    print(f"burst: {len(answered)} of {count} answered, {sum(f.result().accepted for f in answered)} accepted, "
          f"in {time.monotonic() - started:.1f} s", flush=True)


def _model(run_id: int, tensors: list[Tensor]) -> GlobalModel:
    record = RosArrayRecord(key="arrays", tensors=tensors)
    record.sha256 = tensors_digest(tensors)  # a valid checksum: only the content is poison
    return GlobalModel(header=Header(run_id=run_id, round=1, sender="aggregator", message_id="rogue",
                                     checksum=record.sha256), arrays=record)


def models(node) -> None:
    publisher = node.create_publisher(GlobalModel, names.model_topic(names.AGGREGATOR_NODE), names.MODEL_QOS)
    deadline = time.monotonic() + 60
    while publisher.get_subscription_count() < 2:
        assert time.monotonic() < deadline, "no robots subscribed to the model topic"
        rclpy.spin_once(node, timeout_sec=0.1)
    poison = [
        _model(0, [Tensor(name="w", dtype="float32", shape=[1] * 65, data=[0, 0, 0, 0])]),
        _model(0, [Tensor(name="w", dtype="float32", shape=[0, 2**63], data=[])]),
        _model(0, [Tensor(name="w", dtype="complex512", shape=[1], data=[0] * 8)]),
    ]
    for round_ in range(20):  # and a flood of junk from "another run"
        junk = np.random.default_rng(round_).standard_normal(4).astype(np.float32)
        poison.append(_model(12345, [Tensor(name="w", dtype="float32", shape=[4], data=junk.tobytes())]))
    for i in range(3):
        for msg in poison:  # paced: the model topic keeps only the last few for a busy reader
            publisher.publish(msg)
            time.sleep(0.05)
        print(f"published {len(poison)} poisoned models (wave {i + 1})", flush=True)


def main() -> int:
    rclpy.init()
    node = rclpy.create_node("rogue_peer")
    try:
        {"registrations": registrations, "models": models, "burst": burst}[sys.argv[1]](node)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
