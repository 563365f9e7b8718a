"""Checks an aggregator makes before a reply may reach the strategy."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from flwr.app import Message

from flame_msgs import msg as ros

from .confidentiality import TAG_BYTES
from .errors import PayloadError, short
from .flower_compat import ndarray_view

ArraySpecs = dict[str, list[tuple[str, str, tuple[int, ...]]]]
MAX_ITEMSIZE = 8  # bytes per value of the widest supported dtype
WEIGHT_KEY = "num-examples"  # Flower's strategies weigh replies by this metric (their `weighted_by_key`)


@dataclass(frozen=True)
class ReplyLimits:
    """Bounds a reply must keep before it is decoded. Under the FLAME protocol its arrays may not exceed what
    was sent; other ServerApps' replies may carry arrays of their own (a client's initial parameters), up to
    `max_array_bytes`."""

    max_string_chars: int = 256      # every header string
    max_entries: int = 1024          # metric and config entries, all records together
    max_num_examples: int = 10_000_000  # where the robot declared no sample count at registration
    # A reply claiming more examples than this many times the median of the round's other replies is
    # refused, unless the operator states the robot's count (0: no such check).
    max_weight_ratio: float = 10.0
    max_array_bytes: int = 256 * 2**20  # the shipped Fast DDS profile's largest message


@dataclass(frozen=True)
class Expectation:
    """What the reply to one instruction must look like."""

    instruction_id: str
    client_id: str
    server_round: int
    # Name, dtype, shape of the arrays sent; under the FLAME protocol a train reply returns exactly these.
    arrays: ArraySpecs
    # The FLAME protocol (its ServerApp's train messages): the reply carries the sent arrays back, mirrored.
    # Other ServerApps' replies are checked by what they hold (SecAgg+ answers train messages with config
    # records, Flower's legacy fit replies rename the record).
    mirrors_arrays: bool
    max_num_examples: int = ReplyLimits.max_num_examples  # the operator's count, the robot's, or the fleet's cap
    num_examples_source: str = "max_num_examples"  # which of the three, for the refusal

    @property
    def array_elements(self) -> int:
        return sum(math.prod(shape) for specs in self.arrays.values() for _name, _dtype, shape in specs)


def check_sizes(expect: Expectation, reply: ros.FlowerMessage, limits: ReplyLimits) -> None:
    """Before decoding: strings, entries and array bytes within bounds (a liar's 50 MiB string
    must cost nothing beyond its own arrival)."""
    check_header_strings(reply.header, limits, "reply")
    content = reply.content
    entries = sum(len(r.entries) for r in list(content.metric_records) + list(content.config_records))
    if entries > limits.max_entries:
        raise PayloadError(PayloadError.OVERSIZED, f"reply holds {entries} metric/config entries "
                           f"(at most {limits.max_entries})")
    check_array_bytes(expect, [len(t.data) for record in content.array_records for t in record.tensors], limits,
                      "reply")


def check_header_strings(header: ros.Header, limits: ReplyLimits, what: str) -> None:
    for name in ("sender", "message_id", "reply_to", "message_type", "group_id", "checksum"):
        if len(getattr(header, name)) > limits.max_string_chars:
            raise PayloadError(PayloadError.OVERSIZED, f"{what} header '{name}' holds {len(getattr(header, name))} "
                               f"characters (at most {limits.max_string_chars})")


def check_array_bytes(expect: Expectation, sizes: list[int], limits: ReplyLimits, what: str) -> None:
    """The arrays of a reply (or of an update it names), by their byte sizes, within what the reply may carry:
    under the FLAME protocol no more arrays and values than were sent."""
    got = sum(sizes)
    if not expect.mirrors_arrays:
        if got > limits.max_array_bytes:
            raise PayloadError(PayloadError.OVERSIZED, f"{what}: {got} bytes of arrays (at most "
                               f"{limits.max_array_bytes})")
        return
    sent = sum(len(specs) for specs in expect.arrays.values())
    if len(sizes) > sent:
        raise PayloadError(PayloadError.OVERSIZED, f"{what}: {len(sizes)} arrays, more than the {sent} sent")
    # A wrong dtype is named later, by check_arrays; a sealed tensor carries its tag besides its values.
    bound = expect.array_elements * MAX_ITEMSIZE + len(sizes) * TAG_BYTES
    if got > bound:
        raise PayloadError(PayloadError.OVERSIZED, f"{what}: {got} bytes of arrays; the {expect.array_elements} "
                           f"values sent fit in {bound} in any dtype")


def check_routing(expect: Expectation, *, sender: str, reply_to: str, server_round: int,
                  registered: bool) -> None:
    if not registered:
        raise PayloadError(PayloadError.UNKNOWN_SENDER,
                           f"reply from '{sender}', which is not a registered client")
    if sender != expect.client_id:
        raise PayloadError(PayloadError.UNKNOWN_SENDER,
                           f"reply to an instruction for '{expect.client_id}' claims to come from '{sender}'")
    if reply_to != expect.instruction_id:
        raise PayloadError(PayloadError.STALE_ROUND,
                           f"reply answers instruction {reply_to!r}, not the pending {expect.instruction_id!r}")
    if server_round != expect.server_round:
        raise PayloadError(PayloadError.STALE_ROUND,
                           f"stale round: reply is for round {server_round}, current round is {expect.server_round}")


def check_arrays(expect: Expectation, reply: Message) -> None:
    """A train update must mirror the global model and hold finite numbers only."""
    if reply.has_error():
        return
    records = reply.content.array_records
    if expect.mirrors_arrays and not records:
        raise PayloadError(PayloadError.ARRAY_MISMATCH, "train reply carries no array record")
    for key, record in records.items():
        sent = expect.arrays.get(key) if expect.mirrors_arrays else None
        if sent is None:
            if expect.mirrors_arrays and expect.arrays:
                raise PayloadError(PayloadError.ARRAY_MISMATCH,
                                   f"array record '{key}' was not sent (sent: {', '.join(expect.arrays)})")
        else:
            got = [(name, a.dtype, tuple(a.shape)) for name, a in record.items()]
            _compare(key, sent, got)
        for name, array in record.items():
            nd = ndarray_view(array)
            if nd.dtype.kind in "fc":
                bad = non_finite_count(nd)
                if bad:
                    raise PayloadError(PayloadError.NON_FINITE,
                                       f"array '{name}' holds {bad} NaN/Inf value(s)")


def non_finite_count(values: np.ndarray) -> int:
    """How many of the values are NaN or ±Inf. One pass where there are none: the sum of finite values is
    finite unless it overflows, and any NaN or Inf makes it non-finite; only then are they counted."""
    with np.errstate(over="ignore", invalid="ignore"):
        total = np.add.reduce(values, axis=None)
    if np.isfinite(total):
        return 0
    return int(values.size - np.count_nonzero(np.isfinite(values)))


def check_metrics(expect: Expectation, reply: Message) -> None:
    """Metric values finite numbers, and the weight Flower aggregates by an honest sample count."""
    if reply.has_error():
        return
    for key, record in reply.content.metric_records.items():
        for name, value in record.items():
            values = value if isinstance(value, list) else [value]
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
                raise PayloadError(PayloadError.BAD_METRICS, f"metric '{name}' in record '{key}' is not a number")
            if not all(math.isfinite(v) for v in values):
                raise PayloadError(PayloadError.BAD_METRICS, f"metric '{name}' in record '{key}' is NaN or infinite")
        if WEIGHT_KEY in record:
            weight = record[WEIGHT_KEY]
            if not isinstance(weight, int) or not 0 < weight <= expect.max_num_examples:
                raise PayloadError(PayloadError.BAD_METRICS,
                                   f"'{WEIGHT_KEY}' is {short(repr(weight), 40)}; it must be an integer in "
                                   f"1..{expect.max_num_examples} ({expect.num_examples_source})")


def claimed_examples(reply: Message) -> int | None:
    """The sample count a reply claims (what FedAvg weighs it by), if it claims one."""
    if reply.has_error():
        return None
    claims = [record[WEIGHT_KEY] for record in reply.content.metric_records.values() if WEIGHT_KEY in record]
    return claims[0] if claims else None


def inflated_claims(claims: dict[str, int], ratio: float) -> dict[str, str]:
    """Which of a round's claims (id -> count) lie far above the others': each is compared with the
    median of the other claims (so that one liar cannot move the yardstick), id -> the reason."""
    if ratio <= 0 or len(claims) < 2:
        return {}
    found = {}
    for key, claim in claims.items():
        others = float(np.median([c for k, c in claims.items() if k != key]))
        if claim > ratio * others:
            found[key] = (f"'{WEIGHT_KEY}' is {claim}, more than {ratio:g} × the median ({others:g}) of the round's "
                          f"other replies (max_weight_ratio); the operator may state this robot's count in the "
                          f"allow-list")
    return found


def record_signature(reply: Message) -> tuple:
    """Which records and metric keys a reply holds: Flower aggregates only replies that agree."""
    content = reply.content
    return (tuple(sorted(content.array_records)),
            tuple(sorted((key, tuple(sorted(record))) for key, record in content.metric_records.items())))


def _compare(key, sent, got) -> None:
    sent_names = [s[0] for s in sent]
    got_names = [g[0] for g in got]
    if sent_names != got_names:
        if not got_names:
            raise PayloadError(PayloadError.ARRAY_MISMATCH, f"array record '{key}' is empty; the global model "
                               f"has {len(sent_names)} array(s)")
        if got_names == [str(i) for i in range(len(got_names))]:
            raise PayloadError(PayloadError.ARRAY_MISMATCH, (
                f"array record '{key}': names differ from the global model: the reply names its arrays "
                "'0'..'N-1', Flower's list form (an ArrayRecord built from a list of arrays); return them under "
                "the names they were sent with, e.g. ArrayRecord(model.state_dict())"))
        missing = sorted(set(sent_names) - set(got_names))
        extra = sorted(set(got_names) - set(sent_names))
        raise PayloadError(PayloadError.ARRAY_MISMATCH,
                           f"array record '{key}': names differ from the global model "
                           f"(missing {_some(missing)}, unexpected {_some(extra)})")
    for (name, dtype, shape), (_, got_dtype, got_shape) in zip(sent, got):
        if got_dtype != dtype:
            raise PayloadError(PayloadError.ARRAY_MISMATCH,
                               f"array '{name}': dtype {got_dtype}, global model has {dtype}")
        if got_shape != shape:
            raise PayloadError(PayloadError.ARRAY_MISMATCH,
                               f"array '{name}': shape {got_shape}, global model has {shape}")


def _some(names: list[str], shown: int = 4) -> str:
    if not names:
        return "—"
    more = f" and {len(names) - shown} more" if len(names) > shown else ""
    return f"{[short(n, 40) for n in names[:shown]]}{more}"
