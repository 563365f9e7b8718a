"""Flower Message <-> flame_msgs: round trips, checksums and the checks on updates."""

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from flwr.app import Array, ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from rclpy.serialization import deserialize_message, serialize_message

from flame_msgs import msg as ros
from flame_msgs.msg import GlobalModel
from flame_transport.codec import (
    Route,
    WireRecords,
    array_specs,
    config_digest,
    decode_config,
    decode_message,
    decode_record_cdr,
    encode_array_record,
    encode_config,
    encode_message,
    error_reply,
    read_record_cdr,
    record_cdr,
    reference_to,
    seal,
    wire_record,
)
from flame_transport.errors import PayloadError
from flame_transport.flower_compat import assign_message_id, set_task_identity
from flame_transport.trust import Signer, model_refusal, sign_model
from flame_transport.validation import Expectation, check_arrays, check_routing

ROUTE = Route(src_node_id=1, dst_node_id=42)


@pytest.fixture(autouse=True)
def flower_identity():
    set_task_identity(run_id=7, node_id=1)


def sample_message() -> Message:
    rng = np.random.default_rng(0)
    arrays = ArrayRecord({
        "conv.weight": Array(rng.standard_normal((4, 3, 3, 3)).astype(np.float32)),
        "steps": Array(np.array(12, dtype=np.int64)),
        "mask": Array(np.array([True, False, True])),
        "half": Array(rng.standard_normal(5).astype(np.float16)),
        "empty": Array(np.zeros((0, 3), dtype=np.float32)),
        "fortran": Array(np.asfortranarray(rng.standard_normal((3, 2)))),
    })
    content = RecordDict({
        "arrays": arrays,
        "metrics": MetricRecord({"num-examples": 90, "loss": 0.25, "curve": [0.5, 0.25], "ids": [1, 2]}),
        "config": ConfigRecord({"server-round": 3, "lr": 1e-4, "name": "slide", "on": True,
                                "blob": b"\x00\xff", "tags": ["a", "b"], "flags": [True, False],
                                # SecAgg+ sends keys and shares as list[bytes]; Flower's ints reach 2**64 - 1
                                "shares": [b"\x01\x02", b"", b"\xff" * 40], "big": 2**64 - 1,
                                "bigs": [2**63, 0], "negatives": [-2**63, 5]}),
    })
    return Message(content, 42, "train", group_id="g")


def encoded(message=None):
    message = message or sample_message()
    assigned = assign_message_id(message)
    assert message.metadata.message_id == assigned
    return encode_message(message, sender="aggregator", server_round=3)


def test_round_trip_keeps_every_record_value_and_dtype():
    original = sample_message()
    decoded = decode_message(encoded(original), ROUTE)
    assert decoded.metadata.message_type == "train" and decoded.metadata.run_id == 7
    assert decoded.metadata.message_id == original.metadata.message_id and decoded.metadata.group_id == "g"
    for name, array in original.content["arrays"].items():
        got = decoded.content["arrays"][name].numpy()
        assert got.dtype == array.numpy().dtype and got.shape == array.numpy().shape
        np.testing.assert_array_equal(got, array.numpy())
    assert dict(decoded.content["metrics"]) == dict(original.content["metrics"])
    assert dict(decoded.content["config"]) == dict(original.content["config"])


def test_a_list_of_bytes_is_checksummed_item_by_item():
    a, b = (sample_message() for _ in range(2))
    a.content["config"]["shares"], b.content["config"]["shares"] = [b"ab", b"c"], [b"a", b"bc"]
    assert encoded(a).header.checksum != encoded(b).header.checksum


@pytest.mark.parametrize("value, reason", [
    (2**64, "integers from 18446744073709551616 to 18446744073709551616 fit in neither int64 nor uint64"),
    ([-1, 2**63], "integers from -1 to 9223372036854775808 fit in neither int64 nor uint64"),
    ([b"a", "b"], "a list of bytes and str cannot be sent"),
])
def test_values_no_flower_record_holds_are_refused_by_name(value, reason):
    with pytest.raises(PayloadError, match=f"'bad': {reason}"):  # a run config is a plain dict
        encode_config("run_config", {"ok": 1, "bad": value})


def test_a_run_config_round_trips_and_its_digest_covers_every_value():
    run_config = {"num-server-rounds": 3, "lr": 0.1, "batch-size": 32, "name": "quickstart", "on": True}
    record = encode_config("run_config", run_config)
    assert decode_config(record) == run_config
    changed = encode_config("run_config", {**run_config, "batch-size": 33})
    assert config_digest(record) == config_digest(encode_config("run_config", dict(run_config)))
    assert config_digest(record) != config_digest(changed)


def test_tensors_travel_as_raw_little_endian_bytes():
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    record = encode_array_record("arrays", ArrayRecord({"w": Array(a)}))
    tensor = record.tensors[0]
    assert (tensor.name, tensor.dtype, list(tensor.shape)) == ("w", "float32", [2, 3])
    assert bytes(tensor.data) == a.astype("<f4").tobytes()
    assert len(record.digest) == 64


def test_a_flipped_weight_byte_is_a_checksum_mismatch():
    msg = encoded()
    msg.content.array_records[0].tensors[0].data[5] ^= 0x01
    with pytest.raises(PayloadError, match="checksum mismatch in array record 'arrays'") as err:
        decode_message(msg, ROUTE)
    assert err.value.code == PayloadError.CHECKSUM_MISMATCH


def test_header_changes_without_resealing_are_detected():
    msg = encoded()
    msg.header.round = 2
    with pytest.raises(PayloadError, match=f"checksum mismatch in message {msg.header.message_id}"):
        decode_message(msg, ROUTE)
    seal(msg)
    assert decode_message(msg, ROUTE).metadata.message_id == msg.header.message_id


def test_metric_tampering_is_detected():
    msg = encoded()
    msg.content.metric_records[0].entries[0].value.integer_value = 9000
    with pytest.raises(PayloadError, match="checksum mismatch"):
        decode_message(msg, ROUTE)


def test_data_length_must_match_dtype_and_shape():
    msg = encoded()
    tensor = msg.content.array_records[0].tensors[0]
    tensor.shape = [4, 3, 3, 4]
    record = msg.content.array_records[0]
    from flame_transport.codec import tensors_digest
    record.digest = tensors_digest(record.tensors)
    seal(msg)
    with pytest.raises(PayloadError, match=r"array 'conv.weight': 432 bytes of data, but dtype float32 and shape "
                                           r"\(4, 3, 3, 4\) need 576"):
        decode_message(msg, ROUTE)


def test_unsupported_dtype_is_named():
    record = ArrayRecord({"z": Array(np.zeros(2, dtype=np.complex64))})
    with pytest.raises(PayloadError, match="array 'z' has unsupported dtype complex64"):
        encode_array_record("arrays", record)


def test_by_reference_records_need_a_resolver():
    msg = encoded()
    msg.content.array_records[0] = reference_to(msg.content.array_records[0])
    seal(msg)
    with pytest.raises(PayloadError, match="by reference"):
        decode_message(msg, ROUTE)
    original = sample_message().content["arrays"]
    decoded = decode_message(msg, ROUTE, resolve_reference=lambda sha, _key: original)
    assert decoded.content["arrays"] is original


def test_error_replies_round_trip():
    instruction = encoded()
    reply = error_reply(instruction.header, sender="robot_1", code=200, reason="ClientApp failed")
    decoded = decode_message(reply, ROUTE)
    assert decoded.has_error() and decoded.error.code == 200 and decoded.error.reason == "ClientApp failed"
    assert decoded.metadata.reply_to_message_id == instruction.header.message_id


# -- checks on updates --------------------------------------------------------------------

def expectation(content=None):
    content = content or sample_message().content
    return Expectation(instruction_id="m-1", client_id="robot_1", server_round=3,
                       arrays=array_specs(content), mirrors_arrays=True)


def reply_with(arrays: dict) -> Message:
    return Message(RecordDict({"arrays": ArrayRecord({k: Array(v) for k, v in arrays.items()})}), 1, "train")


def global_arrays():
    return {k: v.numpy() for k, v in sample_message().content["arrays"].items()}


def test_a_faithful_update_passes():
    check_arrays(expectation(), reply_with(global_arrays()))


@pytest.mark.parametrize("corrupt, reason", [
    (lambda a: a.update({"conv.weight": a["conv.weight"].reshape(-1)}),
     r"array 'conv.weight': shape \(108,\), global model has \(4, 3, 3, 3\)"),
    (lambda a: a.update({"half": a["half"].astype(np.float32)}),
     "array 'half': dtype float32, global model has float16"),
    (lambda a: a["conv.weight"].__setitem__((0, 0, 0, 0), np.nan), r"array 'conv.weight' holds 1 NaN/Inf value\(s\)"),
    (lambda a: a["half"].__setitem__(slice(None), np.inf), r"array 'half' holds 5 NaN/Inf value\(s\)"),
    (lambda a: a.pop("mask"), r"names differ from the global model \(missing \['mask'\]"),
])
def test_bad_updates_are_rejected_with_their_cause(corrupt, reason):
    arrays = global_arrays()
    corrupt(arrays)
    with pytest.raises(PayloadError, match=reason):
        check_arrays(expectation(), reply_with(arrays))


def test_non_finite_values_are_counted_exactly_whatever_their_sum():
    from flame_transport.validation import non_finite_count

    huge = np.full(4, 3e38, dtype=np.float32)  # finite, but their sum overflows to inf
    assert non_finite_count(huge) == 0
    assert non_finite_count(np.array([np.inf, -np.inf, 1.0])) == 2  # their sum is NaN
    assert non_finite_count(np.array([[1.0, np.nan], [np.nan, 2.0]])) == 2
    assert non_finite_count(np.array([1 + 1j, complex(np.nan, 0)])) == 1
    assert non_finite_count(np.zeros((3, 0))) == 0


def test_a_positional_array_record_is_refused_with_how_to_fix_it():
    """Flower's list form (ArrayRecord of a list of arrays) names arrays '0'..'N-1'."""
    positional = ArrayRecord(list(global_arrays().values()))
    assert list(positional.keys()) == [str(i) for i in range(len(global_arrays()))]
    reply = Message(RecordDict({"arrays": positional}), 1, "train")
    with pytest.raises(PayloadError, match="names differ from the global model") as refused:
        check_arrays(expectation(), reply)
    assert "Flower's list form" in refused.value.reason and "ArrayRecord(model.state_dict())" in refused.value.reason
    with pytest.raises(PayloadError) as other:  # a wrong name that is not the list form: no such hint
        check_arrays(expectation(), reply_with({**global_arrays(), "extra": np.zeros(1)}))
    assert "list form" not in other.value.reason


@pytest.mark.parametrize("kwargs, reason", [
    (dict(sender="robot_9", reply_to="m-1", server_round=3, registered=False),
     "'robot_9', which is not a registered client"),
    (dict(sender="robot_2", reply_to="m-1", server_round=3, registered=True), "claims to come from 'robot_2'"),
    (dict(sender="robot_1", reply_to="m-1", server_round=2, registered=True),
     "stale round: reply is for round 2, current round is 3"),
    (dict(sender="robot_1", reply_to="m-0", server_round=3, registered=True), "answers instruction 'm-0'"),
])
def test_misrouted_replies_are_rejected(kwargs, reason):
    with pytest.raises(PayloadError, match=reason):
        check_routing(expectation(), **kwargs)


# -- the wire form of records, and pre-serialized global models ----------------------------

def model_header(digest: str):
    return ros.Header(run_id=2**63 + 5, round=4, sender="aggregator", message_id="m-7", created_at=1.25, ttl=3.0,
                      checksum=digest)


def cdr_model():
    record = sample_message().content["arrays"]
    wire = wire_record(record)
    return record, wire, record_cdr(model_header(wire.digest), "arrays", wire)


def test_views_serialize_as_copies_do_and_share_the_flower_bytes():
    record = sample_message().content["arrays"]
    copied = encode_array_record("arrays", record)
    shared = encode_array_record("arrays", record, copy=False)
    assert shared == copied and shared.digest == copied.digest
    weight = shared.tensors[0].data
    assert weight.readonly and weight.obj is not None  # a view, not a copy of the Array's bytes
    assert np.shares_memory(np.asarray(weight), np.frombuffer(record["conv.weight"].data, np.uint8))
    assert serialize_message(GlobalModel(arrays=shared)) == serialize_message(GlobalModel(arrays=copied))
    decoded = decode_message(encode_message(sample_message(), sender="a", server_round=3, copy=False), ROUTE)
    np.testing.assert_array_equal(decoded.content["arrays"]["conv.weight"].numpy(), record["conv.weight"].numpy())


def test_a_record_sent_again_is_not_hashed_again():
    records = WireRecords(size=2)
    record = sample_message().content["arrays"]
    first = records.get(record)
    assert records.get(record) is first
    assert records.get(ArrayRecord(dict(record.items()))) is first  # the same Arrays in another record
    same_values = sample_message().content["arrays"]  # equal content, new bytes: hashed, same digest
    assert records.get(same_values) is not first and records.get(same_values).digest == first.digest
    changed = ArrayRecord({**dict(record.items()), "steps": Array(np.array(13, dtype=np.int64))})
    assert records.get(changed).digest != first.digest


def test_a_pre_serialized_global_model_is_what_rclpy_serializes():
    record = sample_message().content["arrays"]
    wire = wire_record(record)
    header = model_header(wire.digest)
    header.signature = bytes(range(64))
    raw = record_cdr(header, "arrays", wire)
    typed = GlobalModel(header=header, arrays=encode_array_record("arrays", record))
    assert deserialize_message(raw, GlobalModel) == typed  # typed subscribers read it
    for data in (raw, serialize_message(typed)):  # and raw subscribers read what typed publishers send
        envelope, arrays = decode_record_cdr(data)
        assert envelope.header == header and not envelope.arrays.tensors
        assert (envelope.arrays.key, envelope.arrays.digest) == ("arrays", wire.digest)
        assert list(arrays.keys()) == list(record.keys())
        for name, array in record.items():
            got = arrays[name].numpy()
            assert got.dtype == array.numpy().dtype and got.shape == array.numpy().shape
            np.testing.assert_array_equal(got, array.numpy())


def test_a_flipped_weight_byte_in_a_pre_serialized_model_is_a_checksum_mismatch():
    _record, wire, raw = cdr_model()
    corrupted = bytearray(raw)
    corrupted[raw.index(bytes(wire.tensors[0].data)) + 5] ^= 0x01
    received = read_record_cdr(bytes(corrupted))  # parsing alone does not hash
    assert received.envelope.arrays.digest == wire.digest
    for decode in (received.decode, lambda: decode_record_cdr(bytes(corrupted))):
        with pytest.raises(PayloadError, match="checksum mismatch in array record 'arrays'") as err:
            decode()
        assert err.value.code == PayloadError.CHECKSUM_MISMATCH


def test_the_envelope_of_a_pre_serialized_model_carries_its_signature():
    signer = Signer(Ed25519PrivateKey.generate())
    _record, wire, _raw = cdr_model()
    envelope = GlobalModel(header=model_header(wire.digest), arrays=ros.ArrayRecord(key="arrays", digest=wire.digest))
    sign_model(signer, envelope)
    received = read_record_cdr(record_cdr(envelope.header, "arrays", wire))
    assert model_refusal(signer.public_key, received.envelope) == ""
    other = Signer(Ed25519PrivateKey.generate())
    assert "does not verify" in model_refusal(other.public_key, received.envelope)


def test_a_reference_on_the_model_topic_is_refused():
    record = encode_array_record("arrays", sample_message().content["arrays"])
    with pytest.raises(PayloadError, match="is a reference"):
        decode_record_cdr(serialize_message(GlobalModel(arrays=reference_to(record))))


def test_malformed_cdr_is_refused_as_malformed_and_nothing_else():
    _record, _wire, raw = cdr_model()
    for cut in (0, 3, 4, 11, 100, len(raw) // 2, len(raw) - 1):
        with pytest.raises(PayloadError) as err:
            decode_record_cdr(raw[:cut])
        assert err.value.code == PayloadError.MALFORMED
    with pytest.raises(PayloadError, match="not little-endian CDR"):
        decode_record_cdr(b"\x00\x00\x00\x00" + raw[4:])
    with pytest.raises(PayloadError, match="bytes after the message"):
        decode_record_cdr(raw + bytes(8))
    rng = np.random.default_rng(1)
    for _ in range(300):  # any byte, any value: a refusal, or a model whose checks all passed
        damaged = bytearray(raw)
        damaged[int(rng.integers(4, len(raw)))] = int(rng.integers(256))
        try:
            decode_record_cdr(bytes(damaged))
        except PayloadError:
            pass
