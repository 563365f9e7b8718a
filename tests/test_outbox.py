"""The aggregator's outbox over a real DDS domain: a model many instructions share goes once on the model
topic and the instructions name it; what goes out is signed and reads back at the robots' end."""

import os
import time

import numpy as np
import pytest
import rclpy
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from flwr.app import Array, ArrayRecord, ConfigRecord, Message, RecordDict
from rclpy.executors import SingleThreadedExecutor

from flame_msgs.msg import GlobalModel, UpdateVerdict
from flame_server.outbox import Outbox
from flame_transport import names
from flame_transport.codec import Route, decode_message, read_record_cdr, wire_record
from flame_transport.errors import PayloadError
from flame_transport.flower_compat import SUPERLINK_NODE_ID, set_task_identity
from flame_transport.trust import Signer, instruction_refusal, model_refusal, verdict_refusal

RUN_ID = 7
ROBOTS = ["robot_0", "robot_1", "robot_2"]


class Ends:
    """The outbox's publishers on one node, and a robot's subscriptions to them on the same domain."""

    def __init__(self, node, executor, aggregator: str):
        self.node = node
        self._executor = executor
        self.models: list[bytes] = []
        self.verdicts: list[UpdateVerdict] = []
        self.model_publisher = node.create_publisher(GlobalModel, names.model_topic(aggregator), names.MODEL_QOS)
        self.verdict_publisher = node.create_publisher(UpdateVerdict, names.verdict_topic(aggregator),
                                                       names.VERDICT_QOS)
        node.create_subscription(GlobalModel, names.model_topic(aggregator), self.models.append,
                                 names.MODEL_READER_QOS, raw=True)
        node.create_subscription(UpdateVerdict, names.verdict_topic(aggregator), self.verdicts.append,
                                 names.VERDICT_QOS)

    def spin_until(self, done, timeout: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout
        while not done() and time.monotonic() < deadline:
            self._executor.spin_once(timeout_sec=0.05)
        return done()


@pytest.fixture
def ends(fleet, monkeypatch):
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    set_task_identity(RUN_ID, SUPERLINK_NODE_ID)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(fleet.env["ROS_DOMAIN_ID"]))
    node = rclpy.create_node("outbox_test", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    ends = Ends(node, executor, "/outbox_test")
    ends.spin_until(lambda: ends.model_publisher.get_subscription_count() and
                    ends.verdict_publisher.get_subscription_count())
    yield ends
    executor.shutdown()
    node.destroy_node()
    rclpy.shutdown(context=context)


def global_model() -> ArrayRecord:
    rng = np.random.default_rng(0)
    return ArrayRecord({"w": Array(rng.standard_normal((64, 32)).astype(np.float32)),
                        "steps": Array(np.array(3, dtype=np.int64))})


def instructions_of(record: ArrayRecord, message_type: str, receivers: list[str], server_round: int = 2):
    return [Message(RecordDict({"arrays": record, "config": ConfigRecord({"server-round": server_round})}),
                    dst_node_id=i + 1, message_type=message_type, group_id=str(server_round))
            for i, _ in enumerate(receivers)]


def test_a_shared_model_is_published_once_and_named_by_every_instruction(ends):
    signer = Signer(Ed25519PrivateKey.generate())
    outbox = Outbox(ends.model_publisher, ends.verdict_publisher, signer)
    record, wire = global_model(), wire_record(global_model())

    sent, stats = outbox.instructions(instructions_of(record, "train", ROBOTS), ROBOTS, run_id=RUN_ID)
    assert (stats.referenced_records, stats.inline_records, stats.bytes_published) == (1, 0, wire.nbytes)
    assert ends.spin_until(lambda: ends.models)
    for receiver, instruction in zip(ROBOTS, sent):
        (arrays,) = instruction.content.array_records
        assert arrays.by_reference and arrays.digest == wire.digest and not arrays.tensors
        assert instruction.header.round == 2 and instruction.header.run_id == RUN_ID
        assert instruction_refusal(signer.public_key, instruction, receiver) == ""
    assert "does not verify" in instruction_refusal(signer.public_key, sent[0], ROBOTS[1])

    # The robots' end: the model from the topic, then the instruction that names it.
    received = read_record_cdr(ends.models[0])
    assert model_refusal(signer.public_key, received.envelope) == ""
    assert (received.envelope.header.run_id, received.envelope.header.round) == (RUN_ID, 2)
    model = received.decode()
    decoded = decode_message(sent[0], Route(SUPERLINK_NODE_ID, 1), resolve_reference={wire.digest: model}.get)
    np.testing.assert_array_equal(decoded.content["arrays"]["w"].numpy(), record["w"].numpy())

    # The evaluate push of the same model names it again and publishes nothing.
    _sent, again = outbox.instructions(instructions_of(record, "evaluate", ROBOTS[:2]), ROBOTS[:2], run_id=RUN_ID)
    assert (again.referenced_records, again.bytes_published) == (1, 0)
    ends.spin_until(lambda: len(ends.models) > 1, timeout=1.0)
    assert len(ends.models) == 1


def test_a_record_one_instruction_carries_goes_inline_and_verdicts_are_signed(ends):
    signer = Signer(Ed25519PrivateKey.generate())
    outbox = Outbox(ends.model_publisher, ends.verdict_publisher, signer)
    record = global_model()
    (instruction,), stats = outbox.instructions(instructions_of(record, "train", ROBOTS[:1]), ROBOTS[:1],
                                                run_id=RUN_ID)
    assert (stats.referenced_records, stats.inline_records, stats.bytes_published) == (0, 1, 0)
    decoded = decode_message(instruction, Route(SUPERLINK_NODE_ID, 1))
    np.testing.assert_array_equal(decoded.content["arrays"]["w"].numpy(), record["w"].numpy())

    outbox.publish_verdict(run_id=RUN_ID, server_round=2, client_id="robot_0", reply_id="r-1",
                           instruction_id=instruction.header.message_id, accepted=False, reason="NaN in 'w'")
    assert ends.spin_until(lambda: ends.verdicts)
    (verdict,) = ends.verdicts
    assert (verdict.client_id, verdict.accepted, verdict.reason) == ("robot_0", False, "NaN in 'w'")
    assert verdict_refusal(signer.public_key, verdict) == ""
    assert not ends.models  # nothing shared, nothing published


def test_an_open_fleet_sends_unsigned():
    outbox = Outbox(model_publisher=None, verdict_publisher=None)
    set_task_identity(RUN_ID, SUPERLINK_NODE_ID)
    (instruction,), _stats = outbox.instructions(instructions_of(global_model(), "train", ROBOTS[:1]), ROBOTS[:1],
                                                 run_id=RUN_ID)
    assert not len(instruction.header.signature)
    with pytest.raises(ValueError, match="2 instructions for 1 receivers"):
        outbox.instructions(instructions_of(global_model(), "train", ROBOTS[:2]), ROBOTS[:1], run_id=RUN_ID)


def test_a_sealing_outbox_publishes_the_model_sealed_once_and_gives_each_robot_its_key(ends):
    signer = Signer(Ed25519PrivateKey.generate())
    outbox = Outbox(ends.model_publisher, ends.verdict_publisher, signer, sealing=True)
    payload_keys = [os.urandom(32) for _ in ROBOTS]
    record = global_model()
    with pytest.raises(ValueError, match="one payload key per receiver"):
        outbox.instructions(instructions_of(record, "train", ROBOTS), ROBOTS, run_id=RUN_ID)

    sent, stats = outbox.instructions(instructions_of(record, "train", ROBOTS), ROBOTS, run_id=RUN_ID,
                                      payload_keys=payload_keys)
    assert (stats.referenced_records, stats.inline_records) == (1, 0)
    assert ends.spin_until(lambda: ends.models)
    received = read_record_cdr(ends.models[0])
    assert received.sealed and record["w"].numpy().tobytes() not in ends.models[0]
    assert model_refusal(signer.public_key, received.envelope) == ""
    sealed_keys = {bytes(i.content.array_records[0].sealed_key) for i in sent}
    assert len(sealed_keys) == len(ROBOTS)  # one content key, sealed for each robot apart
    for instruction, payload_key in zip(sent, payload_keys):
        decoded = decode_message(instruction, Route(SUPERLINK_NODE_ID, 1), payload_key=payload_key,
                                 resolve_reference=lambda sha, key: received.decode(key))
        np.testing.assert_array_equal(decoded.content["arrays"]["w"].numpy(), record["w"].numpy())
    with pytest.raises(PayloadError, match="not sealed for this receiver"):
        decode_message(sent[0], Route(SUPERLINK_NODE_ID, 1), payload_key=payload_keys[1],
                       resolve_reference=lambda sha, key: received.decode(key))

    # The evaluate push of the same model: not sealed again, not published again.
    evaluate, again = outbox.instructions(instructions_of(record, "evaluate", ROBOTS[:1]), ROBOTS[:1],
                                          run_id=RUN_ID, payload_keys=payload_keys[:1])
    assert again.bytes_published == 0 and evaluate[0].content.array_records[0].digest == received.envelope.arrays.digest
    # A record one robot gets goes inline, sealed for it.
    (inline,), _stats = outbox.instructions(instructions_of(global_model(), "train", ROBOTS[:1]), ROBOTS[:1],
                                            run_id=RUN_ID, payload_keys=payload_keys[:1])
    (arrays,) = inline.content.array_records
    assert not arrays.by_reference and arrays.cipher
    assert record["w"].numpy().tobytes() not in bytes(arrays.tensors[0].data)
    decoded = decode_message(inline, Route(SUPERLINK_NODE_ID, 1), payload_key=payload_keys[0])
    np.testing.assert_array_equal(decoded.content["arrays"]["w"].numpy(), record["w"].numpy())
