"""The aggregator's update inbox over a real DDS domain: a robot's update, published raw on its host's
topic, is taken for the pending instruction it answers and handed to the reply that names it; an
update that fails a check is refused before it is hashed, and a reply whose update never comes is
refused with the reason the last update refused for it was."""

import threading
import time

import numpy as np
import pytest
import rclpy
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from flwr.app import Array, ArrayRecord

from flame_msgs.msg import Update
from flame_server import update_inbox
from flame_server.registry import ClientEntry
from flame_server.update_inbox import UpdateInbox
from flame_transport import names
from flame_transport.codec import WireRecord, WireTensor, record_cdr, record_envelope, wire_record
from flame_transport.trust import AggregatorKeys, Signer, sign_update
from flame_transport.validation import Expectation, ReplyLimits

RUN_ID, ROUND = 7, 3
TOPIC = "/robot_1/robot_client/updates"


def update_arrays(scale: float = 1.0) -> ArrayRecord:
    rng = np.random.default_rng(0)
    return ArrayRecord({"w": Array((scale * rng.standard_normal((16, 8))).astype(np.float32)),
                        "b": Array(np.zeros(8, np.float32))})


class Robot:
    """A robot host's end: the update topic, and updates for an instruction, honest or not."""

    def __init__(self, node, signer: Signer | None):
        self.publisher = node.create_publisher(Update, TOPIC, names.update_qos(1))
        self.signer = signer

    def update(self, instruction_id: str, *, sender="robot_1", server_round=ROUND, run_id=RUN_ID,
               wire: WireRecord | None = None, signer: Signer | None = None, declared: str = "") -> bytes:
        wire = wire or wire_record(update_arrays())
        envelope = record_envelope(Update, "arrays", wire, run_id=run_id, server_round=server_round, sender=sender,
                                   reply_to=instruction_id)
        if declared:
            envelope.arrays.digest = envelope.header.checksum = declared
        if signer or self.signer:
            sign_update(signer or self.signer, envelope)
        return record_cdr(envelope.header, "arrays", WireRecord(wire.tensors, envelope.arrays.digest))


class Claim:
    """What a claim was handed: the updates, or why they did not come."""

    def __init__(self):
        self.done = threading.Event()
        self.updates: dict | None = None
        self.missing = ""

    def then(self, updates, _verify_s) -> None:
        self.updates = updates
        self.done.set()

    def refused(self, reason: str) -> None:
        self.missing = reason
        self.done.set()


@pytest.fixture
def ends(fleet, monkeypatch):
    """An aggregator node with its inbox, and a robot host's update topic, on one test domain."""
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setattr(update_inbox, "UPDATE_WAIT_S", 1.5)
    monkeypatch.setattr(update_inbox, "WAIT_CHECK_PERIOD_S", 0.1)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(fleet.env["ROS_DOMAIN_ID"]))
    owner = rclpy.create_node("inbox_test", context=context)
    robot_key = Ed25519PrivateKey.generate()
    keys = AggregatorKeys(Signer(Ed25519PrivateKey.generate()), {"robot_1": robot_key.public_key()}, "test")
    inboxes = []

    def make(keyed: bool):
        inbox = UpdateInbox(owner, limits=ReplyLimits(), keys=keys if keyed else None)
        inboxes.append(inbox)
        return inbox, Robot(owner, Signer(robot_key) if keyed else None)

    yield make
    for inbox in inboxes:
        inbox.close()
    owner.destroy_node()
    rclpy.shutdown(context=context)


def pending(inbox: UpdateInbox, instruction_id: str) -> ClientEntry:
    client = ClientEntry(client_id="robot_1", node_id=5, task="", env_id=0, num_samples=10,
                         instruction_action="/robot_1/instruction", update_topic=TOPIC)
    specs = [(name, "float32", tuple(a.shape)) for name, a in update_arrays().items()]
    inbox.expect(client, Expectation(instruction_id=instruction_id, client_id="robot_1", server_round=ROUND,
                                     arrays={"arrays": specs}, mirrors_arrays=True), RUN_ID)
    return client


def publish_when_matched(robot: Robot, *updates: bytes) -> None:
    deadline = time.monotonic() + 10
    while robot.publisher.get_subscription_count() == 0:
        assert time.monotonic() < deadline, "the inbox never subscribed to the robot's topic"
        time.sleep(0.02)
    for data in updates:
        robot.publisher.publish(data)


def claim(inbox: UpdateInbox, instruction_id: str, digest: str) -> Claim:
    c = Claim()
    inbox.claim(instruction_id, {digest}, then=c.then, missing=c.refused)
    assert c.done.wait(10), "the claim was never settled"
    return c


@pytest.mark.parametrize("keyed", [False, True], ids=["open", "authenticated"])
def test_the_robots_update_is_taken_for_its_reply_after_forgeries_and_junk(ends, keyed):
    inbox, robot = ends(keyed)
    pending(inbox, "i-1")
    genuine = wire_record(update_arrays())
    tensors = genuine.tensors
    flipped = bytearray(tensors[0].data)
    flipped[0] ^= 0xFF
    corrupted = WireRecord((WireTensor(tensors[0].name, tensors[0].dtype, tensors[0].shape, memoryview(flipped)),)
                           + tensors[1:], genuine.digest)
    publish_when_matched(robot, b"\x00\x01junk", robot.update("i-1", wire=corrupted), robot.update("i-1"))
    c = claim(inbox, "i-1", genuine.digest)
    assert c.updates is not None, c.missing
    decoded = c.updates[genuine.digest].decode(verified=True)
    np.testing.assert_array_equal(decoded["w"].numpy(), update_arrays()["w"].numpy())


@pytest.mark.parametrize("keyed", [False, True], ids=["open", "authenticated"])
def test_a_reply_may_come_before_its_update(ends, keyed):
    inbox, robot = ends(keyed)
    pending(inbox, "i-2")
    c = Claim()
    inbox.claim("i-2", {wire_record(update_arrays()).digest}, then=c.then, missing=c.refused)
    assert not c.done.is_set()
    publish_when_matched(robot, robot.update("i-2"))
    assert c.done.wait(10) and c.updates is not None, c.missing


@pytest.mark.parametrize("forgery, reason", [
    (dict(sender="robot_0"), "it claims to come from 'robot_0', but the instruction it answers went to 'robot_1'"),
    (dict(server_round=ROUND - 1), f"it is of run {RUN_ID} round {ROUND - 1}, the instruction of run {RUN_ID} "
                                   f"round {ROUND}"),
    (dict(run_id=RUN_ID + 1), f"it is of run {RUN_ID + 1} round {ROUND}"),
    (dict(declared="0" * 64), "checksum mismatch in array record 'arrays'"),
    (dict(wire=wire_record(ArrayRecord({f"a{i}": Array(np.zeros(200, np.float32)) for i in range(3)}))),
     "the updates of the reply: 3 arrays, more than the 2 sent"),
    (dict(wire=wire_record(ArrayRecord({"w": Array(np.zeros(10_000, np.float64))}))),
     "the updates of the reply: 80000 bytes of arrays; the 136 values sent fit in"),
])
def test_a_forged_update_is_refused_and_the_reply_naming_it_says_why(ends, forgery, reason):
    inbox, robot = ends(False)
    pending(inbox, "i-3")
    publish_when_matched(robot, robot.update("i-3", **forgery))
    c = claim(inbox, "i-3", wire_record(update_arrays()).digest)
    assert c.updates is None
    assert "1 of the 1 updates the reply names did not come on /robot_1/robot_client/updates" in c.missing
    assert f"(the last one refused: {reason}" in c.missing, c.missing


def test_an_authenticated_fleet_takes_only_updates_its_robot_signed(ends):
    inbox, robot = ends(True)
    pending(inbox, "i-4")
    intruder = Signer(Ed25519PrivateKey.generate())
    publish_when_matched(robot, robot.update("i-4", signer=intruder))
    c = claim(inbox, "i-4", wire_record(update_arrays()).digest)
    assert c.updates is None
    assert "update of round 3 carries a signature that does not verify by the key of 'robot_1'" in c.missing


def test_an_update_for_no_pending_instruction_is_dropped(ends):
    inbox, robot = ends(False)
    pending(inbox, "i-5")
    publish_when_matched(robot, robot.update("nobody-sent-this"))
    inbox.forget("i-5")
    publish_when_matched(robot, robot.update("i-5"))  # settled: its update is nobody's now
    c = claim(inbox, "i-5", wire_record(update_arrays()).digest)
    assert c.updates is None and "no update is expected for its instruction" in c.missing
