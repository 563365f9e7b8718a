"""Checks an aggregator makes before a reply may reach the strategy."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from flwr.app import Message

from .flower_compat import ndarray_view
from .errors import PayloadError

ArraySpecs = dict[str, list[tuple[str, str, tuple[int, ...]]]]


@dataclass(frozen=True)
class Expectation:
    """What the reply to one instruction must look like."""

    instruction_id: str
    client_id: str
    server_round: int
    # Name, dtype, shape of the arrays sent; a train reply must return exactly these.
    arrays: ArraySpecs
    expects_arrays: bool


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
    if expect.expects_arrays and not records:
        raise PayloadError(PayloadError.ARRAY_MISMATCH, "train reply carries no array record")
    for key, record in records.items():
        sent = expect.arrays.get(key)
        if sent is None:
            if expect.arrays:
                raise PayloadError(PayloadError.ARRAY_MISMATCH,
                                   f"array record '{key}' was not sent (sent: {', '.join(expect.arrays)})")
        else:
            got = [(name, a.dtype, tuple(a.shape)) for name, a in record.items()]
            _compare(key, sent, got)
        for name, array in record.items():
            nd = ndarray_view(array)
            if nd.dtype.kind in "fc":
                bad = int(nd.size - np.count_nonzero(np.isfinite(nd)))
                if bad:
                    raise PayloadError(PayloadError.NON_FINITE,
                                       f"array '{name}' holds {bad} NaN/Inf value(s)")


def _compare(key, sent, got) -> None:
    sent_names = [s[0] for s in sent]
    got_names = [g[0] for g in got]
    if sent_names != got_names:
        missing = sorted(set(sent_names) - set(got_names))
        extra = sorted(set(got_names) - set(sent_names))
        reason = (f"array record '{key}': names differ from the global model "
                  f"(missing {missing or '—'}, unexpected {extra or '—'})")
        if got_names == [str(i) for i in range(len(got_names))] and sent_names != got_names:
            reason += ("; the reply's arrays are named '0'..'N-1', Flower's list form (an ArrayRecord built from a "
                       "list of arrays): return them under the names they were sent with, e.g. "
                       "ArrayRecord(model.state_dict()) or ArrayRecord(dict(zip(msg.content['arrays'].keys(), arrays)))")
        raise PayloadError(PayloadError.ARRAY_MISMATCH, reason)
    for (name, dtype, shape), (_, got_dtype, got_shape) in zip(sent, got):
        if got_dtype != dtype:
            raise PayloadError(PayloadError.ARRAY_MISMATCH,
                               f"array '{name}': dtype {got_dtype}, global model has {dtype}")
        if got_shape != shape:
            raise PayloadError(PayloadError.ARRAY_MISMATCH,
                               f"array '{name}': shape {got_shape}, global model has {shape}")
