"""Flower `Message` <-> `flame_msgs/FlowerMessage`, with checksums.

Arrays travel as raw little-endian bytes with name, dtype and shape (no pickles, no .npy
headers), so any ROS 2 tool can introspect them. Every record carries a digest of its
tensors and every message a digest over its header and content (BLAKE3, hex); `decode_message`
recomputes both and raises `PayloadError` naming what does not match. BLAKE3 rather than sha256:
on these 2-core machines it hashes a 35 MB model in 40 % of sha256's time (`./flame bench
transport`, part 3), and each side hashes every update once.

The weights are the only large part, and they are touched as few times as the checks allow:
`wire_record` views a Flower Array's .npy bytes as the raw bytes that travel and hashes them
once (`WireRecords` remembers the records last sent); a typed message may carry those views
instead of copies (`copy=False`); the global model and the robots' updates go out pre-serialized
(`record_cdr`) and come in from CDR bytes (`read_record_cdr`), one copy from the wire into each Array.

In a confidential fleet a record's tensors travel sealed (flame_transport.confidentiality): `seal_record`
seals a wire record under a fresh content key, `sealed_array_record` and `sealed_reference` carry it to one
receiver, and `decode_message` with a payload key opens every record and refuses one in clear. Hashes are
over what travels, the sealed bytes; the checks before decoding see the same bytes.
"""

from __future__ import annotations

import array as array_module
import math
import struct
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from blake3 import blake3
from flwr.app import ArrayRecord, ConfigRecord, Error, Message, Metadata, MetricRecord, RecordDict

from flame_msgs import msg as ros

from . import confidentiality
from .confidentiality import SealError
from .errors import PayloadError, short
from .flower_compat import ndarray_to_array, ndarray_view

MAX_DIMS, MAX_DIM_SIZE = 32, 2**40  # NumPy allows 64 dimensions; no honest model comes near either
SUPPORTED_DTYPES = frozenset(
    ["float16", "float32", "float64", "int8", "int16", "int32", "int64",
     "uint8", "uint16", "uint32", "uint64", "bool"]
)

# A record an instruction names by digest, and its content key when sealed (None in clear).
ReferenceResolver = Callable[[str, bytes | None], ArrayRecord]


# ----------------------------------------------------------------------------- hashing

def _feed(h: blake3, data: bytes | memoryview) -> None:
    """Length-prefixed update, so that field boundaries cannot be shifted."""
    h.update(len(data).to_bytes(8, "little"))
    h.update(data)


def _digest(tensors) -> str:
    """The digest over (name, dtype, shape, raw bytes) of each tensor, in order."""
    h = blake3()
    for name, dtype, shape, data in tensors:
        _feed(h, name.encode())
        _feed(h, dtype.encode())
        _feed(h, struct.pack(f"<{len(shape)}Q", *shape))
        _feed(h, data)
    return h.hexdigest()


def tensors_digest(tensors: list[ros.Tensor]) -> str:
    return _digest((t.name, t.dtype, t.shape, memoryview(t.data).cast("B")) for t in tensors)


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
    if t == ros.Value.TYPE_UNSIGNED:
        return struct.pack("<Q", v.unsigned_value)
    if t == ros.Value.TYPE_UNSIGNED_ARRAY:
        return struct.pack(f"<{len(v.unsigned_array_value)}Q", *v.unsigned_array_value)
    if t == ros.Value.TYPE_BYTES_ARRAY:  # each length-prefixed: [b"ab"] and [b"a", b"b"] differ
        return b"".join(struct.pack("<Q", len(item.data)) + bytes(item.data) for item in v.bytes_array_value)
    raise PayloadError(PayloadError.MALFORMED, f"value of unknown type {t}")


def message_checksum(header: ros.Header, content: ros.RecordDict, error: ros.Error | None) -> str:
    """The digest over the identifying header fields and the whole content."""
    h = blake3()
    for field in (str(header.run_id), str(header.round), header.sender, header.message_id,
                  header.reply_to, header.message_type, header.group_id):
        _feed(h, field.encode())
    for record in content.array_records:
        _feed(h, record.key.encode())
        _feed(h, record.digest.encode())
        _feed(h, record.cipher.encode())
        _feed(h, memoryview(record.sealed_key).cast("B"))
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

@dataclass(frozen=True)
class WireTensor:
    """One array as it travels: name, dtype name, shape and its raw little-endian C-order bytes."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    data: memoryview  # format 'B', one dimension


@dataclass(frozen=True)
class WireRecord:
    """A record's arrays as they travel and their digest (`ArrayRecord.digest`). The data are views of
    the Flower Arrays' own bytes where those are already raw, C-order and little-endian: no copy."""

    tensors: tuple[WireTensor, ...]
    digest: str

    @property
    def nbytes(self) -> int:
        return sum(len(t.data) for t in self.tensors)


def _raw_bytes(nd: np.ndarray) -> memoryview:
    """The elements as flat bytes (no copy when already C-contiguous)."""
    return memoryview(np.ascontiguousarray(nd).reshape(-1).view(np.uint8))


def wire_record(record: ArrayRecord) -> WireRecord:
    """The record's arrays as they travel, hashed once."""
    tensors = wire_tensors(record)
    return WireRecord(tensors=tensors, digest=_digest((t.name, t.dtype, t.shape, t.data) for t in tensors))


def wire_tensors(record: ArrayRecord) -> tuple[WireTensor, ...]:
    """The record's arrays as they travel, not hashed (for a record that is sealed before it goes)."""
    tensors = []
    for name, array in record.items():
        nd = np.require(ndarray_view(array), requirements="C")  # ascontiguousarray would make scalars 1-d
        if nd.dtype.name not in SUPPORTED_DTYPES:
            raise PayloadError(PayloadError.MALFORMED,
                               f"array '{name}' has unsupported dtype {nd.dtype.name}")
        nd = nd.astype(nd.dtype.newbyteorder("<"), copy=False)
        tensors.append(WireTensor(name=name, dtype=nd.dtype.name, shape=tuple(int(d) for d in nd.shape),
                                  data=_raw_bytes(nd)))
    return tuple(tensors)


class WireRecords:
    """The wire forms of the last few records encoded, by identity, so that a record sent again (the
    global model of a train and then an evaluate push; a model no round changed) is not hashed again.
    Flower's Arrays hold immutable bytes, and an entry holds those bytes, so a record whose Arrays
    carry the same bytes objects has the same content."""

    def __init__(self, size: int = 2):
        self._size = size
        self._entries: OrderedDict[tuple, tuple[tuple, WireRecord]] = OrderedDict()

    def get(self, record: ArrayRecord) -> WireRecord:
        datas = tuple(array.data for array in record.values())
        key = tuple(zip(record.keys(), map(id, datas)))
        entry = self._entries.get(key)
        if entry is not None and all(a is b for a, b in zip(entry[0], datas)):
            self._entries.move_to_end(key)
            return entry[1]
        wire = wire_record(record)
        self._entries[key] = (datas, wire)
        while len(self._entries) > self._size:
            self._entries.popitem(last=False)
        return wire


@dataclass(frozen=True)
class SealedRecord:
    """A wire record's tensors sealed under a content key of their own (their digest is over the sealed
    bytes), and that key, which goes to each receiver sealed under its payload key."""

    wire: WireRecord
    content_key: bytes


def seal_record(plain: Sequence[WireTensor]) -> SealedRecord:
    """A record's tensors in clear, sealed under a fresh content key."""
    content_key = confidentiality.new_content_key()
    sealed = confidentiality.seal_tensors(content_key, [(t.name, t.dtype, t.shape, t.data) for t in plain])
    tensors = tuple(WireTensor(name=t.name, dtype=t.dtype, shape=t.shape, data=memoryview(data))
                    for t, data in zip(plain, sealed))
    return SealedRecord(WireRecord(tensors, _digest((t.name, t.dtype, t.shape, t.data) for t in tensors)),
                        content_key)


def _for_receiver(record: ros.ArrayRecord, sealed: SealedRecord, payload_key: bytes) -> ros.ArrayRecord:
    record.cipher = confidentiality.CIPHER
    record.sealed_key = array_module.array("B", confidentiality.seal_content_key(payload_key, sealed.content_key,
                                                                                 sealed.wire.digest))
    return record


def sealed_array_record(key: str, sealed: SealedRecord, payload_key: bytes, copy: bool = False) -> ros.ArrayRecord:
    """A sealed record inline (views of its sealed bytes, or copies), its content key sealed for one receiver."""
    return _for_receiver(encode_array_record(key, None, wire=sealed.wire, copy=copy), sealed, payload_key)


def sealed_array_records(content: RecordDict, payload_key: bytes, copy: bool = False) -> list[ros.ArrayRecord]:
    """Every array record of a message's content sealed for its one receiver, in the content's order."""
    return [sealed_array_record(key, seal_record(wire_tensors(record)), payload_key, copy)
            for key, record in content.array_records.items()]


def sealed_reference(key: str, sealed: SealedRecord, payload_key: bytes) -> ros.ArrayRecord:
    """A sealed record on a topic of its own (model, update), named by its digest, its content key sealed for one
    receiver."""
    return _for_receiver(reference(key, sealed.wire.digest), sealed, payload_key)


def _content_key(record: ros.ArrayRecord, payload_key: bytes | None) -> bytes | None:
    """The content key of a received record: None in clear (PayloadError where the fleet seals, or where a
    sealed record cannot be opened)."""
    key = short(record.key, 80)
    if not record.cipher:
        if payload_key is not None:
            raise PayloadError(PayloadError.UNSEALED, f"array record '{key}' travels in clear; this fleet seals "
                               "its weights (flame_transport.confidentiality)")
        return None
    if record.cipher != confidentiality.CIPHER:
        raise PayloadError(PayloadError.UNSEALED, f"array record '{key}' is sealed with '{short(record.cipher, 40)}'; "
                           f"only {confidentiality.CIPHER} is known")
    if payload_key is None:
        raise PayloadError(PayloadError.UNSEALED, f"array record '{key}' is sealed, but no payload key was agreed "
                           "with its sender (an open fleet, or registered before the sender sealed)")
    try:
        return confidentiality.open_content_key(payload_key, record.sealed_key, record.digest)
    except SealError as err:
        raise PayloadError(PayloadError.UNSEALED, f"array record '{key}': {err}") from None


def _opened(key: str, tensors: list, content_key: bytes | None) -> list:
    """Verified (name, dtype, shape, data) tensors with their data opened, when sealed."""
    if content_key is None:
        return tensors
    try:
        plain = confidentiality.open_tensors(content_key, tensors)
    except SealError as err:
        raise PayloadError(PayloadError.UNSEALED, f"array record '{short(key, 80)}': {err}") from None
    return [(name, dtype, shape, memoryview(data)) for (name, dtype, shape, _), data in zip(tensors, plain)]


def _share(tensor: ros.Tensor, data: memoryview) -> None:
    """Let a typed Tensor carry a view of the bytes instead of a copy. The generated `data` setter
    would copy anything but an array.array element by element; rclpy's conversion to the wire reads
    the field through the buffer protocol, so a read-only view serializes the same."""
    tensor._data = data


def encode_array_record(key: str, record: ArrayRecord | None, *, wire: WireRecord | None = None,
                        copy: bool = True) -> ros.ArrayRecord:
    """An ArrayRecord with its tensors inline and its digest set. `copy=False` leaves each tensor's data
    a read-only view of the Flower Array's bytes (for a message that is sent, not edited)."""
    wire = wire or wire_record(record)
    out = ros.ArrayRecord(key=key, digest=wire.digest)
    for t in wire.tensors:
        tensor = ros.Tensor(name=t.name, dtype=t.dtype, shape=list(t.shape))
        if copy:
            data = array_module.array("B")
            data.frombytes(t.data)  # one buffer copy; a list would be slow
            tensor.data = data
        else:
            _share(tensor, t.data)
        out.tensors.append(tensor)
    return out


def reference(key: str, digest: str) -> ros.ArrayRecord:
    """A record named by its digest instead of carried (the receiver has it from the model topic)."""
    return ros.ArrayRecord(key=key, digest=digest, by_reference=True)


def reference_to(record: ros.ArrayRecord) -> ros.ArrayRecord:
    """The same record, named by its digest instead of carried."""
    return reference(record.key, record.digest)


def _to_ndarray(name: str, dtype_name: str, shape_in, data) -> np.ndarray:
    """The array a tensor's fields describe, as a view of its bytes, once they are consistent."""
    if dtype_name not in SUPPORTED_DTYPES:
        raise PayloadError(PayloadError.MALFORMED, f"array '{short(name, 80)}' has unsupported dtype "
                                                   f"'{short(dtype_name, 40)}'")
    dtype = np.dtype(dtype_name).newbyteorder("<")
    shape = tuple(int(d) for d in shape_in)
    if len(shape) > MAX_DIMS or any(d >= MAX_DIM_SIZE for d in shape):
        raise PayloadError(PayloadError.MALFORMED, f"array '{short(name, 80)}' has shape {short(shape, 80)}: "
                                                   f"at most {MAX_DIMS} dimensions below {MAX_DIM_SIZE} each")
    expected = math.prod(shape) * dtype.itemsize
    buffer = memoryview(data).cast("B")
    if len(buffer) != expected:
        raise PayloadError(PayloadError.MALFORMED,
                           f"array '{name}': {len(buffer)} bytes of data, but dtype {dtype_name} "
                           f"and shape {shape} need {expected}")
    return np.frombuffer(buffer, dtype=dtype).reshape(shape)


def tensor_to_ndarray(t: ros.Tensor) -> np.ndarray:
    return _to_ndarray(t.name, t.dtype, t.shape, t.data)


def _verify(key: str, tensors, declared: str) -> None:
    actual = _digest(tensors)
    if actual != declared:
        raise PayloadError(PayloadError.CHECKSUM_MISMATCH,
                           f"checksum mismatch in array record '{short(key, 80)}': "
                           f"declared {declared[:12]}…, content hashes to {actual[:12]}…")


def _flower_record(key: str, tensors) -> ArrayRecord:
    """A Flower ArrayRecord from verified tensor fields (name, dtype, shape, data): one copy of the
    data, into each Array's .npy bytes."""
    names = [t[0] for t in tensors]
    if len(set(names)) != len(names):
        raise PayloadError(PayloadError.MALFORMED, f"array record '{key}' repeats array names")
    return ArrayRecord({name: ndarray_to_array(_to_ndarray(name, dtype, shape, data))
                        for name, dtype, shape, data in tensors})


def decode_array_record(record: ros.ArrayRecord, content_key: bytes | None = None) -> ArrayRecord:
    """Verify the record's digest, open its tensors with `content_key` when sealed, and rebuild the Flower
    ArrayRecord."""
    if record.by_reference:
        raise PayloadError(PayloadError.MALFORMED,
                           f"array record '{record.key}' is a reference; resolve it instead")
    tensors = [(t.name, t.dtype, t.shape, memoryview(t.data).cast("B")) for t in record.tensors]
    _verify(record.key, tensors, record.digest)
    return _flower_record(record.key, _opened(record.key, tensors, content_key))


# ----------------------------------------------------------------------------- values

def _encode_value(key: str, value) -> ros.Value:
    V = ros.Value
    if isinstance(value, bool):
        return V(type=V.TYPE_BOOL, bool_value=value)
    if isinstance(value, int):
        if _unsigned(key, [value]):
            return V(type=V.TYPE_UNSIGNED, unsigned_value=value)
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
            if _unsigned(key, value):
                return V(type=V.TYPE_UNSIGNED_ARRAY, unsigned_array_value=value)
            return V(type=V.TYPE_INTEGER_ARRAY, integer_array_value=value)
        if kinds == {str}:
            return V(type=V.TYPE_STRING_ARRAY, string_array_value=value)
        if kinds == {bytes}:
            return V(type=V.TYPE_BYTES_ARRAY, bytes_array_value=[ros.Bytes(data=v) for v in value])
        mixed = " and ".join(sorted(k.__name__ for k in kinds))
        raise PayloadError(PayloadError.MALFORMED, f"'{key}': a list of {mixed} cannot be sent (a list holds one "
                           "type: bool, int, float, str or bytes)")
    raise PayloadError(PayloadError.MALFORMED,
                       f"'{key}': values of type {type(value).__name__} cannot be sent")


def _unsigned(key: str, values: list[int]) -> bool:
    """Whether these integers go as uint64, as Flower sends any above int64's range; refused if they fit in
    neither (Flower's records hold nothing wider)."""
    low, high = min(values), max(values)
    if low < -2**63 or high >= 2**64 or (high >= 2**63 and low < 0):
        raise PayloadError(PayloadError.MALFORMED, f"'{key}': integers from {low} to {high} fit in neither int64 "
                           "nor uint64, the widest Flower's records hold")
    return high >= 2**63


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
        V.TYPE_BYTES_ARRAY: lambda: [bytes(item.data) for item in v.bytes_array_value],
        V.TYPE_UNSIGNED: lambda: v.unsigned_value,
        V.TYPE_UNSIGNED_ARRAY: lambda: list(v.unsigned_array_value),
    }.get(v.type, lambda: _bad_type(v.type))()


def _bad_type(t: int):
    raise PayloadError(PayloadError.MALFORMED, f"value of unknown type {t}")


def _encode_entries(record: Mapping) -> list[ros.NamedValue]:
    return [ros.NamedValue(key=k, value=_encode_value(k, v)) for k, v in record.items()]


def _decode_entries(entries) -> dict:
    return {e.key: _decode_value(e.value) for e in entries}


def encode_config(key: str, values: Mapping) -> ros.ConfigRecord:
    """A Flower ConfigRecord's values (or a run config, Flower's `UserConfig`) as a typed record."""
    return ros.ConfigRecord(key=key, entries=_encode_entries(values))


def decode_config(record: ros.ConfigRecord) -> dict:
    return _decode_entries(record.entries)


def config_digest(record: ros.ConfigRecord) -> str:
    """The digest over a typed config record's keys, types and values (what a signature over it covers)."""
    h = blake3()
    _feed(h, record.key.encode())
    for entry in record.entries:
        _feed(h, entry.key.encode())
        _feed(h, bytes([entry.value.type]))
        _feed(h, _value_bytes(entry.value))
    return h.hexdigest()


# ----------------------------------------------------------------------------- messages

@dataclass(frozen=True)
class Route:
    """Flower node ids of the two ends, which ROS names do not carry."""

    src_node_id: int
    dst_node_id: int


def encode_message(message: Message, *, sender: str, server_round: int,
                   array_records: Sequence[ros.ArrayRecord] | None = None, copy: bool = True) -> ros.FlowerMessage:
    """Typed form of a Flower Message. `array_records` are its array records already in their wire form
    (inline or by reference), in the content's order; without them records go inline, their tensors
    copied or, with `copy=False`, read-only views of the Arrays' bytes (for a message that is sent as it
    is: nothing may edit its tensors' data in place)."""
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
        out.content.array_records = _wire_array_records(content, array_records, copy)
        for key, record in content.metric_records.items():
            out.content.metric_records.append(ros.MetricRecord(key=key, entries=_encode_entries(record)))
        for key, record in content.config_records.items():
            out.content.config_records.append(ros.ConfigRecord(key=key, entries=_encode_entries(record)))
    seal(out)
    return out


def _wire_array_records(content: RecordDict, given: Sequence[ros.ArrayRecord] | None,
                        copy: bool) -> list[ros.ArrayRecord]:
    if given is None:
        return [encode_array_record(key, record, copy=copy) for key, record in content.array_records.items()]
    given = list(given)
    if [r.key for r in given] != list(content.array_records.keys()):
        raise ValueError(f"array records {[r.key for r in given]} given for a message whose content has "
                         f"{list(content.array_records.keys())}")
    return given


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
                   resolve_reference: ReferenceResolver | None = None, payload_key: bytes | None = None) -> Message:
    """Verify checksums, open sealed records with the key agreed with the sender (`payload_key`: then every
    array record must be sealed), and rebuild the Flower Message (raises PayloadError)."""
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
        content_key = _content_key(record, payload_key)
        if record.by_reference:
            if resolve_reference is None:
                raise PayloadError(PayloadError.UNKNOWN_REFERENCE,
                                   f"array record '{record.key}' is sent by reference, which is not allowed here")
            content[record.key] = resolve_reference(record.digest, content_key)
        else:
            content[record.key] = decode_array_record(record, content_key)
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


# ----------------------------------------------------------------------------- pre-serialized messages
#
# rclpy publishes CDR bytes as they are (`Publisher.publish(bytes)`) and hands a raw subscription the
# CDR bytes it received (`create_subscription(..., raw=True)`). For a GlobalModel or an Update that saves the
# typed message's copies of the weights (into array.array, into the C message, out of it); the bytes are the
# same as rclpy's own serialization, so typed publishers and subscribers interoperate. The layout is
# plain CDR (XCDR1) as Fast DDS writes it: a 4-byte encapsulation header, then the fields in order,
# each primitive aligned to its size (8 at most) from the end of that header, strings as a uint32
# length with the terminating NUL counted, sequences as a uint32 count.

_CDR_LE = b"\x00\x01"  # plain CDR, little-endian: what Fast DDS writes on every host ROS 2 Jazzy runs on
_MAX_TENSORS = 1 << 20  # more arrays than any honest record has; bounds what a forged count may cost


class _CdrWriter:
    def __init__(self):
        self._parts: list = [_CDR_LE + b"\x00\x00"]
        self._pos = 0  # offset from the end of the encapsulation header

    def _put(self, data) -> None:
        self._parts.append(data)
        self._pos += len(data)

    def align(self, n: int) -> None:
        pad = -self._pos % n
        if pad:
            self._put(bytes(pad))

    def u32(self, v: int) -> None:
        self.align(4)
        self._put(struct.pack("<I", v))

    def u64(self, v: int) -> None:
        self.align(8)
        self._put(struct.pack("<Q", v))

    def f64(self, v: float) -> None:
        self.align(8)
        self._put(struct.pack("<d", v))

    def boolean(self, v: bool) -> None:
        self._put(b"\x01" if v else b"\x00")

    def string(self, v: str) -> None:
        data = v.encode()
        self.u32(len(data) + 1)
        self._put(data + b"\x00")

    def octets(self, data) -> None:
        """A uint8[]: the buffer is joined at the end, not copied now."""
        self.u32(len(data))
        if len(data):
            self._put(data)

    def u64s(self, values) -> None:
        self.u32(len(values))
        if len(values):
            self.align(8)
            self._put(struct.pack(f"<{len(values)}Q", *values))

    def getvalue(self) -> bytes:
        return b"".join(self._parts)


class _CdrReader:
    """Bounds-checked reads of CDR bytes; data comes back as views of them."""

    def __init__(self, data: bytes, what: str):
        self._view = memoryview(data).cast("B")
        self._what = what
        if len(self._view) < 4 or bytes(self._view[:2]) != _CDR_LE:
            self._bad(f"not little-endian CDR (encapsulation {bytes(self._view[:4]).hex() or 'missing'})")
        self._pos = 4

    def _bad(self, why: str):
        raise PayloadError(PayloadError.MALFORMED, f"malformed {self._what}: {why}")

    def _take(self, n: int) -> memoryview:
        end = self._pos + n
        if n < 0 or end > len(self._view):
            self._bad(f"{n} bytes needed at offset {self._pos}, {len(self._view) - self._pos} left")
        out = self._view[self._pos:end]
        self._pos = end
        return out

    def align(self, n: int) -> None:
        self._take(-(self._pos - 4) % n)

    def _unpack(self, fmt: str, size: int):
        self.align(size)
        return struct.unpack("<" + fmt, self._take(size))[0]

    def u32(self) -> int:
        return self._unpack("I", 4)

    def u64(self) -> int:
        return self._unpack("Q", 8)

    def f64(self) -> float:
        return self._unpack("d", 8)

    def boolean(self) -> bool:
        return self._take(1)[0] != 0

    def string(self) -> str:
        size = self.u32()
        if size == 0:
            return ""  # some writers send an empty string as no bytes at all
        data = self._take(size)
        if data[-1] != 0:
            self._bad("a string without its terminating NUL")
        try:
            return str(data[:-1], "utf-8")
        except UnicodeDecodeError:
            self._bad("a string that is not UTF-8")

    def octets(self) -> memoryview:
        return self._take(self.u32())

    def count(self, limit: int, what: str) -> int:
        n = self.u32()
        if n > limit:
            self._bad(f"{n} {what} (at most {limit})")
        return n

    def u64s(self, limit: int, what: str) -> tuple[int, ...]:
        n = self.count(limit, what)
        if not n:
            return ()
        self.align(8)
        return struct.unpack(f"<{n}Q", self._take(8 * n))

    def end(self) -> None:
        if len(self._view) - self._pos >= 4:  # a writer may pad the end to 4
            self._bad(f"{len(self._view) - self._pos} bytes after the message")


_HEADER_STRINGS = ("sender", "message_id", "reply_to", "message_type", "group_id")


def _write_header(w: _CdrWriter, h: ros.Header) -> None:
    w.u64(h.run_id)
    w.u32(h.round)
    for name in _HEADER_STRINGS:
        w.string(getattr(h, name))
    w.f64(h.created_at)
    w.f64(h.ttl)
    w.string(h.checksum)
    w.octets(memoryview(h.signature).cast("B"))


def _read_header(r: _CdrReader) -> ros.Header:
    h = ros.Header(run_id=r.u64(), round=r.u32())
    for name in _HEADER_STRINGS:
        setattr(h, name, r.string())
    h.created_at, h.ttl, h.checksum = r.f64(), r.f64(), r.string()
    h.signature = array_module.array("B", bytes(r.octets()))
    return h


_RECORD_KINDS = {ros.GlobalModel: "global model", ros.Update: "update"}  # one CDR layout: a Header, an ArrayRecord


def record_envelope(kind: type, key: str, wire: WireRecord, *, run_id: int, server_round: int, sender: str,
                    cipher: str = "", message_id: str = "", reply_to: str = ""):
    """A GlobalModel or an Update (`kind`) announcing `wire` under `key` (its tensors sealed with `cipher`, or
    in clear), without its tensors: what is signed (`trust.sign_model`, `trust.sign_update`) before its header
    goes out with the tensors (`record_cdr`). An update names its reply (`message_id`) and the instruction
    that reply answers (`reply_to`)."""
    header = ros.Header(run_id=run_id, round=server_round, sender=sender, message_id=message_id or str(uuid.uuid4()),
                        reply_to=reply_to, created_at=time.time(), checksum=wire.digest)
    return kind(header=header, arrays=ros.ArrayRecord(key=key, digest=wire.digest, cipher=cipher))


def record_cdr(header: ros.Header, key: str, wire: WireRecord, cipher: str = "") -> bytes:
    """A flame_msgs/GlobalModel or flame_msgs/Update (the same layout) carrying `wire` under `key`,
    serialized: what rclpy would send for the typed message, built from the arrays' bytes in one copy.
    `header` is sent as it is (signed or not); `cipher` says how the tensors are sealed ("": in clear)."""
    w = _CdrWriter()
    _write_header(w, header)
    w.string(key)
    w.u32(len(wire.tensors))
    for t in wire.tensors:
        w.string(t.name)
        w.string(t.dtype)
        w.u64s(t.shape)
        w.octets(t.data)
    w.string(wire.digest)
    w.boolean(False)
    w.string(cipher)
    w.octets(b"")  # no sealed key on the topic: each message naming the record carries it for its receiver
    return w.getvalue()


@dataclass(frozen=True)
class ReceivedRecord:
    """A GlobalModel or an Update read from CDR bytes, before its arrays are verified. `envelope` is the
    typed message without its tensors (header, record key, declared digest), for the checks that come first
    (the signature, `trust.model_refusal` or `trust.update_refusal`, the run and round, the sizes); `verify()`
    then hashes the tensors and `decode()` rebuilds the arrays."""

    envelope: ros.GlobalModel | ros.Update
    tensors: tuple[WireTensor, ...]

    @property
    def sealed(self) -> bool:
        return bool(self.envelope.arrays.cipher)

    @property
    def nbytes(self) -> int:
        return sum(len(t.data) for t in self.tensors)

    def verify(self) -> None:
        """Check the record's digest over the tensors as they came (sealed or in clear)."""
        record = self.envelope.arrays
        if record.by_reference:
            raise PayloadError(PayloadError.MALFORMED,
                               f"array record '{short(record.key, 80)}' is a reference; resolve it instead")
        if record.cipher and record.cipher != confidentiality.CIPHER:
            raise PayloadError(PayloadError.UNSEALED, f"the record is sealed with '{short(record.cipher, 40)}'; "
                               f"only {confidentiality.CIPHER} is known")
        _verify(record.key, [(t.name, t.dtype, t.shape, t.data) for t in self.tensors], record.digest)

    def decode(self, content_key: bytes | None = None, *, verified: bool = False) -> ArrayRecord:
        """The Flower ArrayRecord (one copy of the data), verified unless `verified` says that was done; a
        sealed record opens with the content key the message naming it carried."""
        if not verified:
            self.verify()
        if self.sealed and content_key is None:
            raise PayloadError(PayloadError.UNSEALED, "the record is sealed; its key comes with the message naming it")
        tensors = [(t.name, t.dtype, t.shape, t.data) for t in self.tensors]
        return _flower_record(self.envelope.arrays.key,
                              _opened(self.envelope.arrays.key, tensors, content_key if self.sealed else None))


def read_record_cdr(data: bytes, kind: type = ros.GlobalModel) -> ReceivedRecord:
    """Parse a serialized flame_msgs/GlobalModel or flame_msgs/Update (raises PayloadError); its arrays stay
    views of `data`."""
    r = _CdrReader(data, _RECORD_KINDS[kind])
    envelope = kind(header=_read_header(r), arrays=ros.ArrayRecord(key=r.string()))
    tensors = []
    for _ in range(r.count(_MAX_TENSORS, "arrays")):
        name, dtype = r.string(), r.string()
        shape = r.u64s(MAX_DIMS, f"dimensions in array '{short(name, 80)}'")
        tensors.append(WireTensor(name=name, dtype=dtype, shape=shape, data=r.octets()))
    envelope.arrays.digest = r.string()
    envelope.arrays.by_reference = r.boolean()
    envelope.arrays.cipher = r.string()
    envelope.arrays.sealed_key = array_module.array("B", bytes(r.octets()))
    r.end()
    return ReceivedRecord(envelope=envelope, tensors=tuple(tensors))


def decode_record_cdr(data: bytes, kind: type = ros.GlobalModel):
    """A serialized GlobalModel's (or Update's) envelope (see ReceivedRecord) and its verified arrays."""
    received = read_record_cdr(data, kind)
    return received.envelope, received.decode()
