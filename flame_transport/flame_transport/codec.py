"""Flower `Message` <-> `flame_msgs/FlowerMessage`, with checksums.

Arrays travel as raw little-endian bytes with name, dtype and shape (no pickles, no .npy
headers), so any ROS 2 tool can introspect them. Every record carries a sha256 of its
tensors and every message a sha256 over its header and content; `decode_message`
recomputes both and raises `PayloadError` naming what does not match.
"""

from __future__ import annotations

import array as array_module
import hashlib
import math
import struct
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from flwr.app import ArrayRecord, ConfigRecord, Error, Message, Metadata, MetricRecord, RecordDict

from flame_msgs import msg as ros

from .errors import PayloadError, short
from .flower_compat import ndarray_to_array, ndarray_view

MAX_DIMS, MAX_DIM_SIZE = 32, 2**40  # NumPy allows 64 dimensions; no honest model comes near either
SUPPORTED_DTYPES = frozenset(
    ["float16", "float32", "float64", "int8", "int16", "int32", "int64",
     "uint8", "uint16", "uint32", "uint64", "bool"]
)

ArrayEncoder = Callable[[str, ArrayRecord], ros.ArrayRecord]
ReferenceResolver = Callable[[str], ArrayRecord]


# ----------------------------------------------------------------------------- hashing

def _feed(h: "hashlib._Hash", data: bytes | memoryview) -> None:
    """Length-prefixed update, so that field boundaries cannot be shifted."""
    h.update(len(data).to_bytes(8, "little"))
    h.update(data)


def tensors_digest(tensors: list[ros.Tensor]) -> str:
    h = hashlib.sha256()
    for t in tensors:
        _feed(h, t.name.encode())
        _feed(h, t.dtype.encode())
        _feed(h, struct.pack(f"<{len(t.shape)}Q", *t.shape))
        _feed(h, memoryview(t.data).cast("B"))
    return h.hexdigest()


def _value_bytes(v: ros.Value) -> bytes:
    t = v.type
    if t == ros.Value.TYPE_BOOL:
        return b"\1" if v.bool_value else b"\0"
    if t == ros.Value.TYPE_INTEGER:
        return struct.pack("<q", v.integer_value)
    if t == ros.Value.TYPE_DOUBLE:
        return struct.pack("<d", v.double_value)
    if t == ros.Value.TYPE_STRING:
        return v.string_value.encode()
    if t == ros.Value.TYPE_BYTES:
        return bytes(v.bytes_value)
    if t == ros.Value.TYPE_BOOL_ARRAY:
        return bytes(bool(b) for b in v.bool_array_value)
    if t == ros.Value.TYPE_INTEGER_ARRAY:
        return struct.pack(f"<{len(v.integer_array_value)}q", *v.integer_array_value)
    if t == ros.Value.TYPE_DOUBLE_ARRAY:
        return struct.pack(f"<{len(v.double_array_value)}d", *v.double_array_value)
    if t == ros.Value.TYPE_STRING_ARRAY:
        return b"\0".join(s.encode() for s in v.string_array_value)
    raise PayloadError(PayloadError.MALFORMED, f"value of unknown type {t}")


def message_checksum(header: ros.Header, content: ros.RecordDict, error: ros.Error | None) -> str:
    """sha256 over the identifying header fields and the whole content."""
    h = hashlib.sha256()
    for field in (str(header.run_id), str(header.round), header.sender, header.message_id,
                  header.reply_to, header.message_type, header.group_id):
        _feed(h, field.encode())
    for record in content.array_records:
        _feed(h, record.key.encode())
        _feed(h, record.sha256.encode())
    for records in (content.metric_records, content.config_records):
        _feed(h, str(len(records)).encode())
        for record in records:
            _feed(h, record.key.encode())
            for entry in record.entries:
                _feed(h, entry.key.encode())
                _feed(h, bytes([entry.value.type]))
                _feed(h, _value_bytes(entry.value))
    if error is not None:
        _feed(h, str(error.code).encode())
        _feed(h, error.reason.encode())
    return h.hexdigest()


# ----------------------------------------------------------------------------- arrays

def _raw_bytes(nd: np.ndarray) -> np.ndarray:
    """The elements as a flat uint8 array (no copy when already C-contiguous)."""
    return np.ascontiguousarray(nd).reshape(-1).view(np.uint8)


def encode_array_record(key: str, record: ArrayRecord) -> ros.ArrayRecord:
    """An ArrayRecord with its tensors inline and its sha256 set."""
    out = ros.ArrayRecord(key=key)
    for name, array in record.items():
        nd = np.require(ndarray_view(array), requirements="C")  # ascontiguousarray would make scalars 1-d
        if nd.dtype.name not in SUPPORTED_DTYPES:
            raise PayloadError(PayloadError.MALFORMED,
                               f"array '{name}' has unsupported dtype {nd.dtype.name}")
        nd = nd.astype(nd.dtype.newbyteorder("<"), copy=False)
        tensor = ros.Tensor(name=name, dtype=nd.dtype.name, shape=list(nd.shape))
        data = array_module.array("B")
        data.frombytes(_raw_bytes(nd))  # one buffer copy; a list would be slow
        tensor.data = data
        out.tensors.append(tensor)
    out.sha256 = tensors_digest(out.tensors)
    return out


def reference_to(record: ros.ArrayRecord) -> ros.ArrayRecord:
    """The same record, named by its sha256 instead of carried."""
    return ros.ArrayRecord(key=record.key, sha256=record.sha256, by_reference=True)


def tensor_to_ndarray(t: ros.Tensor) -> np.ndarray:
    if t.dtype not in SUPPORTED_DTYPES:
        raise PayloadError(PayloadError.MALFORMED, f"array '{short(t.name, 80)}' has unsupported dtype "
                                                   f"'{short(t.dtype, 40)}'")
    dtype = np.dtype(t.dtype).newbyteorder("<")
    shape = tuple(int(d) for d in t.shape)
    if len(shape) > MAX_DIMS or any(d >= MAX_DIM_SIZE for d in shape):
        raise PayloadError(PayloadError.MALFORMED, f"array '{short(t.name, 80)}' has shape {short(shape, 80)}: "
                                                   f"at most {MAX_DIMS} dimensions below {MAX_DIM_SIZE} each")
    expected = math.prod(shape) * dtype.itemsize
    buffer = memoryview(t.data).cast("B")
    if len(buffer) != expected:
        raise PayloadError(PayloadError.MALFORMED,
                           f"array '{t.name}': {len(buffer)} bytes of data, but dtype {t.dtype} "
                           f"and shape {shape} need {expected}")
    return np.frombuffer(buffer, dtype=dtype).reshape(shape)


def decode_array_record(record: ros.ArrayRecord) -> ArrayRecord:
    """Verify the record's sha256 and rebuild the Flower ArrayRecord."""
    if record.by_reference:
        raise PayloadError(PayloadError.MALFORMED,
                           f"array record '{record.key}' is a reference; resolve it instead")
    actual = tensors_digest(record.tensors)
    if actual != record.sha256:
        raise PayloadError(PayloadError.CHECKSUM_MISMATCH,
                           f"checksum mismatch in array record '{record.key}': "
                           f"declared {record.sha256[:12]}…, content hashes to {actual[:12]}…")
    names = [t.name for t in record.tensors]
    if len(set(names)) != len(names):
        raise PayloadError(PayloadError.MALFORMED, f"array record '{record.key}' repeats array names")
    return ArrayRecord({t.name: ndarray_to_array(tensor_to_ndarray(t)) for t in record.tensors})


# ----------------------------------------------------------------------------- values

def _encode_value(key: str, value) -> ros.Value:
    V = ros.Value
    if isinstance(value, bool):
        return V(type=V.TYPE_BOOL, bool_value=value)
    if isinstance(value, int):
        return V(type=V.TYPE_INTEGER, integer_value=value)
    if isinstance(value, float):
        return V(type=V.TYPE_DOUBLE, double_value=value)
    if isinstance(value, str):
        return V(type=V.TYPE_STRING, string_value=value)
    if isinstance(value, bytes):
        out = V(type=V.TYPE_BYTES)
        out.bytes_value = value
        return out
    if isinstance(value, list):
        kinds = {type(v) for v in value}
        if not value or kinds == {float} or kinds == {int, float}:
            return V(type=V.TYPE_DOUBLE_ARRAY, double_array_value=[float(v) for v in value])
        if kinds == {bool}:
            return V(type=V.TYPE_BOOL_ARRAY, bool_array_value=value)
        if kinds == {int}:
            return V(type=V.TYPE_INTEGER_ARRAY, integer_array_value=value)
        if kinds == {str}:
            return V(type=V.TYPE_STRING_ARRAY, string_array_value=value)
    raise PayloadError(PayloadError.MALFORMED,
                       f"'{key}': values of type {type(value).__name__} cannot be sent")


def _decode_value(v: ros.Value):
    V = ros.Value
    return {
        V.TYPE_BOOL: lambda: v.bool_value,
        V.TYPE_INTEGER: lambda: v.integer_value,
        V.TYPE_DOUBLE: lambda: v.double_value,
        V.TYPE_STRING: lambda: v.string_value,
        V.TYPE_BYTES: lambda: bytes(v.bytes_value),
        V.TYPE_BOOL_ARRAY: lambda: list(v.bool_array_value),
        V.TYPE_INTEGER_ARRAY: lambda: list(v.integer_array_value),
        V.TYPE_DOUBLE_ARRAY: lambda: list(v.double_array_value),
        V.TYPE_STRING_ARRAY: lambda: list(v.string_array_value),
    }.get(v.type, lambda: _bad_type(v.type))()


def _bad_type(t: int):
    raise PayloadError(PayloadError.MALFORMED, f"value of unknown type {t}")


def _encode_entries(record: Mapping) -> list[ros.NamedValue]:
    return [ros.NamedValue(key=k, value=_encode_value(k, v)) for k, v in record.items()]


def _decode_entries(entries) -> dict:
    return {e.key: _decode_value(e.value) for e in entries}


# ----------------------------------------------------------------------------- messages

@dataclass(frozen=True)
class Route:
    """Flower node ids of the two ends, which ROS names do not carry."""

    src_node_id: int
    dst_node_id: int


def encode_message(message: Message, *, sender: str, server_round: int,
                   encode_arrays: ArrayEncoder = encode_array_record) -> ros.FlowerMessage:
    """Typed form of a Flower Message; `encode_arrays` may send records by reference."""
    md = message.metadata
    out = ros.FlowerMessage()
    out.header = ros.Header(
        run_id=md.run_id, round=server_round, sender=sender,
        message_id=md.message_id or str(uuid.uuid4()), reply_to=md.reply_to_message_id,
        message_type=md.message_type, group_id=md.group_id,
        created_at=float(md.created_at), ttl=float(md.ttl),
    )
    if message.has_error():
        out.has_error = True
        out.error = ros.Error(code=int(message.error.code), reason=message.error.reason or "")
    else:
        content = message.content
        for key, record in content.array_records.items():
            out.content.array_records.append(encode_arrays(key, record))
        for key, record in content.metric_records.items():
            out.content.metric_records.append(ros.MetricRecord(key=key, entries=_encode_entries(record)))
        for key, record in content.config_records.items():
            out.content.config_records.append(ros.ConfigRecord(key=key, entries=_encode_entries(record)))
    seal(out)
    return out


def seal(message: ros.FlowerMessage) -> None:
    """(Re)compute the message checksum after the header or content changed."""
    message.header.checksum = message_checksum(
        message.header, message.content, message.error if message.has_error else None)


def error_reply(instruction: ros.Header, *, sender: str, code: int, reason: str) -> ros.FlowerMessage:
    """A sealed error reply to an instruction that could not be served."""
    out = ros.FlowerMessage(has_error=True, error=ros.Error(code=code, reason=reason))
    out.header = ros.Header(
        run_id=instruction.run_id, round=instruction.round, sender=sender, message_id=str(uuid.uuid4()),
        reply_to=instruction.message_id, message_type=instruction.message_type,
        group_id=instruction.group_id, created_at=time.time(), ttl=instruction.ttl)
    seal(out)
    return out


def decode_message(message: ros.FlowerMessage, route: Route,
                   resolve_reference: ReferenceResolver | None = None) -> Message:
    """Verify checksums and rebuild the Flower Message (raises PayloadError)."""
    header = message.header
    actual = message_checksum(header, message.content, message.error if message.has_error else None)
    if actual != header.checksum:
        raise PayloadError(PayloadError.CHECKSUM_MISMATCH,
                           f"checksum mismatch in message {header.message_id} from '{header.sender}': "
                           f"header says {header.checksum[:12]}…, content hashes to {actual[:12]}…")
    metadata = Metadata(
        run_id=header.run_id, message_id=header.message_id,
        src_node_id=route.src_node_id, dst_node_id=route.dst_node_id,
        reply_to_message_id=header.reply_to, group_id=header.group_id,
        created_at=header.created_at, ttl=header.ttl, message_type=header.message_type,
    )
    if message.has_error:
        return Message(metadata=metadata, error=Error(code=message.error.code, reason=message.error.reason))
    content = RecordDict()
    for record in message.content.array_records:
        if record.by_reference:
            if resolve_reference is None:
                raise PayloadError(PayloadError.UNKNOWN_REFERENCE,
                                   f"array record '{record.key}' is sent by reference, which is not allowed here")
            content[record.key] = resolve_reference(record.sha256)
        else:
            content[record.key] = decode_array_record(record)
    for record in message.content.metric_records:
        content[record.key] = MetricRecord(_decode_entries(record.entries))
    for record in message.content.config_records:
        content[record.key] = ConfigRecord(_decode_entries(record.entries))
    return Message(metadata=metadata, content=content)


def array_specs(content: RecordDict) -> dict[str, list[tuple[str, str, tuple[int, ...]]]]:
    """Name, dtype and shape of every array, per record: what a reply must match."""
    return {
        key: [(name, a.dtype, tuple(a.shape)) for name, a in record.items()]
        for key, record in content.array_records.items()
    }
