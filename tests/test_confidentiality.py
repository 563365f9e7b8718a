"""Confidential payloads (flame_transport.confidentiality): weights sealed to their receiver.

The codec's end (a record opens with its receiver's payload key and nothing else; tampering, a wrong key,
a record in clear where the fleet seals are each refused by name), and a real fleet's: a listener on its
network that captures every packet of a keyed run recovers none of the weights, where the same run with
sealing off hands them over (the control, so the test can fail).
"""

import sys

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from fleet import TESTS_DIR
from flwr.app import Array, ArrayRecord, Message, MetricRecord, RecordDict
from netns import fleet_on_network
from rclpy.serialization import deserialize_message, serialize_message

from flame_msgs import msg as ros
from flame_server.run_records import load_model
from flame_transport.codec import (
    Route,
    decode_message,
    encode_message,
    read_record_cdr,
    record_cdr,
    record_envelope,
    seal,
    seal_record,
    sealed_array_records,
    tensors_digest,
    wire_record,
)
from flame_transport.confidentiality import CIPHER, PayloadKeyPair, SealError
from flame_transport.errors import PayloadError
from flame_transport.flower_compat import assign_message_id, set_task_identity
from flame_transport.trust import Signer, model_refusal, sign_model

ROUTE = Route(src_node_id=1, dst_node_id=42)
RUN_ID = 7


@pytest.fixture(autouse=True)
def flower_identity():
    set_task_identity(run_id=RUN_ID, node_id=1)


def agreed_keys(robot: str = "robot_0", incarnation: str = "inc-1") -> tuple[bytes, bytes]:
    """The payload key as the aggregator and as the robot derive it."""
    aggregator, robot_pair = PayloadKeyPair(), PayloadKeyPair()
    fields = dict(run_id=RUN_ID, client_id=robot, incarnation=incarnation, epoch="epoch-1")
    return aggregator.agree(robot_pair.public_bytes, **fields), robot_pair.agree(aggregator.public_bytes, **fields)


def update() -> Message:
    rng = np.random.default_rng(3)
    arrays = ArrayRecord({"w": Array(rng.standard_normal((16, 8)).astype(np.float32)),
                          "b": Array(rng.standard_normal(8).astype(np.float64)),
                          "steps": Array(np.array(4, dtype=np.int64))})
    return Message(RecordDict({"arrays": arrays, "metrics": MetricRecord({"num-examples": 10})}), 42, "train")


def sealed_update(payload_key: bytes) -> tuple[Message, ros.FlowerMessage]:
    message = update()
    assign_message_id(message)
    return message, encode_message(message, sender="robot_0", server_round=2,
                                   array_records=sealed_array_records(message.content, payload_key))


def test_both_ends_agree_one_payload_key_per_robot_process_and_refuse_a_key_that_is_none():
    aggregator, robot = agreed_keys()
    assert aggregator == robot and len(aggregator) == 32
    assert agreed_keys()[0] != aggregator  # fresh processes, fresh keys
    pair, peer = PayloadKeyPair(), PayloadKeyPair()
    fields = dict(run_id=RUN_ID, client_id="robot_0", incarnation="a", epoch="e")
    assert pair.agree(peer.public_bytes, **fields) != pair.agree(peer.public_bytes, **{**fields, "incarnation": "b"})
    with pytest.raises(SealError, match="of 5 bytes"):
        pair.agree(b"short", **fields)
    with pytest.raises(SealError, match="unusable"):
        pair.agree(bytes(32), **fields)  # a low-order point: the shared secret would be zero


def test_a_sealed_update_opens_with_its_receivers_key_only():
    key, robot_key = agreed_keys()
    message, sealed = sealed_update(robot_key)
    plain = encode_message(update(), sender="robot_0", server_round=2)
    wire = serialize_message(sealed)
    for name, array in message.content["arrays"].items():
        assert array.numpy().tobytes() in serialize_message(plain), name
        if array.numpy().nbytes >= 32:  # a scalar's 8 bytes may turn up by chance (rclpy leaves padding unset)
            assert array.numpy().tobytes() not in wire, name  # nothing of the weights on the wire
    (record,) = sealed.content.array_records
    assert record.cipher == CIPHER and len(record.sealed_key) == 12 + 32 + 16
    assert [len(t.data) for t in record.tensors] == [16 * 8 * 4 + 16, 8 * 8 + 16, 8 + 16]

    opened = decode_message(sealed, ROUTE, payload_key=key)
    for name, array in message.content["arrays"].items():
        np.testing.assert_array_equal(opened.content["arrays"][name].numpy(), array.numpy())
    assert opened.content["metrics"]["num-examples"] == 10

    other_key, _ = agreed_keys("robot_1")
    with pytest.raises(PayloadError, match="not sealed for this receiver") as err:
        decode_message(sealed, ROUTE, payload_key=other_key)
    assert err.value.code == PayloadError.UNSEALED
    with pytest.raises(PayloadError, match="no payload key was agreed"):
        decode_message(sealed, ROUTE)
    with pytest.raises(PayloadError, match="travels in clear; this fleet seals"):
        decode_message(plain, ROUTE, payload_key=key)


def test_sealed_bytes_changed_on_the_way_do_not_open_even_with_every_hash_made_to_match():
    key, robot_key = agreed_keys()
    _message, sealed = sealed_update(robot_key)
    (record,) = sealed.content.array_records
    tensor = record.tensors[0]
    data = bytearray(tensor.data)
    data[5] ^= 0x01
    tensor.data = data
    record.digest = tensors_digest(list(record.tensors))
    seal(sealed)  # an attacker without the key can redo every hash; the content key is bound to the record's
    with pytest.raises(PayloadError, match="not sealed for this receiver's payload key .* or tampered with"):
        decode_message(sealed, ROUTE, payload_key=key)

    # A content key sealed for one record does not open another's.
    _m, first = sealed_update(robot_key)
    _m, second = sealed_update(robot_key)
    first.content.array_records[0].sealed_key = second.content.array_records[0].sealed_key
    seal(first)
    with pytest.raises(PayloadError, match="not sealed for this receiver's payload key"):
        decode_message(first, ROUTE, payload_key=key)


def test_a_sealed_global_model_reads_as_rclpy_would_send_it_and_opens_with_the_instructions_key():
    key, robot_key = agreed_keys()
    record = update().content["arrays"]
    sealed = seal_record(wire_record(record).tensors)
    signer = Signer(Ed25519PrivateKey.generate())
    envelope = record_envelope(ros.GlobalModel, "arrays", sealed.wire, run_id=RUN_ID, server_round=2,
                               sender="aggregator", cipher=CIPHER)
    sign_model(signer, envelope)
    data = record_cdr(envelope.header, "arrays", sealed.wire, CIPHER)
    typed = ros.GlobalModel(header=envelope.header, arrays=ros.ArrayRecord(
        key="arrays", digest=sealed.wire.digest, cipher=CIPHER,
        tensors=[ros.Tensor(name=t.name, dtype=t.dtype, shape=list(t.shape), data=bytes(t.data))
                 for t in sealed.wire.tensors]))
    assert deserialize_message(data, ros.GlobalModel) == typed  # ROS tools read it as any GlobalModel
    assert record["w"].numpy().tobytes() not in data

    received = read_record_cdr(data)
    assert received.sealed and model_refusal(signer.public_key, received.envelope) == ""
    received.envelope.arrays.cipher = ""  # the signature covers the cipher: a model cannot be declared clear
    assert "does not verify" in model_refusal(signer.public_key, received.envelope)
    received = read_record_cdr(data)
    with pytest.raises(PayloadError, match="its key comes with the message naming it"):
        received.decode()
    with pytest.raises(PayloadError, match="array 'w' does not open with the record's key"):
        received.decode(seal_record(wire_record(record).tensors).content_key)  # another record's key
    opened = received.decode(sealed.content_key)
    np.testing.assert_array_equal(opened["w"].numpy(), record["w"].numpy())


# -- a listener on a keyed fleet's network -----------------------------------------------------

@pytest.fixture
def network(tmp_path):
    yield from fleet_on_network(tmp_path / "logs", ["robot"])


def weights_bytes(run_dir, server_round: int) -> dict[str, bytes]:
    return {name: tensor.numpy().tobytes() for name, tensor in load_model(run_dir, server_round).items()}


@pytest.mark.slow
@pytest.mark.parametrize("sealed", [True, False], ids=["sealed", "clear (the control)"])
def test_a_listener_capturing_a_keyed_fleets_traffic_recovers_no_weights(network, tmp_path, sealed):
    """The aggregator on the hub, one robot on a host across a link (tests/netns.py: UDP only, so every byte
    crosses it) and a packet capture on the hub. One round: the initial model goes out on the model topic,
    the robot's update (the aggregate of one: round 1's model, exactly) comes back in its action result,
    and round 1's model goes out again for the evaluation."""
    fleet, net = network
    fleet.authenticate(["robot_0"])
    traffic_file = tmp_path / "traffic.bin"
    capture = fleet.start("capture", [sys.executable, str(TESTS_DIR / "packet_capture.py"), str(traffic_file)],
                          netns=net.netns("hub"))
    capture.wait_for_log("capturing", timeout=30)
    aggregator = fleet.toy_aggregator(tmp_path / "run", num_rounds=1, min_clients=1, seal_payloads=sealed,
                                      **net.on("hub"))
    fleet.client("robot_0", **net.on("robot"))
    assert aggregator.wait(timeout=180) == 0, aggregator.log[-3000:]
    capture.stop()
    traffic = traffic_file.read_bytes()

    assert ("weights sealed to their receivers" in aggregator.log) == sealed
    # The toy's arrays of 3 values or more (its last bias, 8 bytes, could turn up by chance).
    weights = {f"round {r} {name}": data for r in (0, 1)
               for name, data in weights_bytes(tmp_path / "run", r).items() if len(data) >= 12}
    assert len(weights) == 2 * 3
    assert weights["round 0 0.weight"] != weights["round 1 0.weight"]  # the update moved them
    assert traffic.count(b"0.weight") >= 3  # the capture saw the model twice and the update: names go in clear
    leaked = sorted(name for name, data in weights.items() if data in traffic)
    if sealed:
        assert leaked == [], f"{leaked} can be read off the network"
    else:
        assert leaked == sorted(weights), f"the control leaked only {leaked}: the capture missed traffic"
