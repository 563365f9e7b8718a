"""The robots' updates, taken off their hosts' update topics ahead of the replies that name them.

A robot's reply names its arrays by digest; the arrays come just before it, pre-serialized, on the
update topic of the process hosting the robot (flame_msgs/Update on `<host node>/updates`, given at
registration), the way the global model goes out on the model topic. The inbox subscribes to a host's
topic when the grid first instructs one of its robots, on a node of its own (`<aggregator>/_updates`,
spun by a thread of its own: hashing an update does not hold up the instruction clients' thread, and
hashlib lets go of the GIL while it hashes). It reads each update straight from its CDR bytes and
keeps it only if it answers an instruction now pending, comes from the robot that instruction went
to, on that robot's topic, in the run and round, within the array sizes the reply may have and, in an
authenticated fleet, signed by the robot's key: all before its arrays are hashed, once. The grid then
takes a reply's updates (`claim`), waiting for them where the reply came first.

Anyone on the domain may publish on a host's topic: an update that fails a check is dropped and
logged (throttled), and the robot's own, checked the same way, is still taken. A reply whose updates do
not come within UPDATE_WAIT_S is refused, with the reason the last update refused for it was.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import rclpy
from rclpy.node import Node

from flame_msgs.msg import Update
from flame_transport import names
from flame_transport.codec import ReceivedRecord, read_record_cdr
from flame_transport.errors import PayloadError, short
from flame_transport.node_runner import BackgroundSpinner
from flame_transport.throttled_log import ThrottledLog
from flame_transport.trust import AggregatorKeys, update_refusal
from flame_transport.validation import Expectation, ReplyLimits, check_array_bytes, check_header_strings

from .registry import ClientEntry

UPDATE_WAIT_S = 30.0  # how long a reply may wait for the updates it names
WAIT_CHECK_PERIOD_S = 0.5  # how often replies waiting for their updates are looked at
UPDATES_PER_REPLY = 8  # verified updates kept for one pending instruction (a reply names one per array record)

# What a claim is handed: the reply's updates by digest, and the seconds their hashing took.
Claimed = Callable[[dict[str, ReceivedRecord], float], None]


@dataclass
class _Expected:
    """A pending instruction whose reply may name updates, and the updates taken for it so far."""

    client: ClientEntry
    expectation: Expectation
    run_id: int
    arrived: dict[str, ReceivedRecord] = field(default_factory=dict)
    verify_s: float = 0.0
    refusal: str = ""  # why the last update for it was refused
    wanted: frozenset[str] = frozenset()  # once its reply came: the digests it names
    then: Claimed | None = None
    missing: Callable[[str], None] | None = None
    waiting_since: float = 0.0


class UpdateInbox:
    def __init__(self, owner: Node, *, limits: ReplyLimits, keys: AggregatorKeys | None):
        self.node = rclpy.create_node("_updates", namespace=owner.get_fully_qualified_name(),
                                      context=owner.context, use_global_arguments=False)
        self._limits = limits
        self._keys = keys
        self._refusals = ThrottledLog(owner.get_logger())
        self._lock = threading.Lock()
        self._topics: set[str] = set()
        self._expected: dict[str, _Expected] = {}  # by instruction id
        self.node.create_timer(WAIT_CHECK_PERIOD_S, self._check_waiting)
        self._spinner = BackgroundSpinner(self.node, name="updates")

    def close(self) -> None:
        self._spinner.close()

    def expect(self, client: ClientEntry, expectation: Expectation, run_id: int) -> None:
        """An instruction is going out: take the updates of its reply (from any thread)."""
        if not client.update_topic:
            return  # the robot's replies carry their arrays inline
        with self._lock:
            self._expected[expectation.instruction_id] = _Expected(client, expectation, run_id)
            subscribe = client.update_topic not in self._topics
            self._topics.add(client.update_topic)
        if subscribe:
            self._spinner.executor.create_task(self._subscribe, client.update_topic)

    def forget(self, instruction_id: str) -> None:
        """The instruction is settled: its updates go."""
        with self._lock:
            self._expected.pop(instruction_id, None)

    def claim(self, instruction_id: str, digests: set[str], then: Claimed, missing: Callable[[str], None]) -> None:
        """Hand the updates a reply names to `then`, now or, when they come later, on the inbox's thread; or,
        when they do not come within UPDATE_WAIT_S (or none are expected for the instruction), say why to
        `missing`."""
        with self._lock:
            expected = self._expected.get(instruction_id)
            if expected is not None and not digests <= expected.arrived.keys():
                expected.wanted, expected.then, expected.missing = frozenset(digests), then, missing
                expected.waiting_since = time.monotonic()
                return
        if expected is None:
            missing("the reply names its arrays by reference, but no update is expected for its instruction (its "
                    "robot registered no update topic, or the instruction is settled)")
            return
        then({sha: expected.arrived[sha] for sha in digests}, expected.verify_s)

    # -- on the inbox's thread -----------------------------------------------------------
    def _subscribe(self, topic: str) -> None:
        try:
            self.node.create_subscription(Update, topic, lambda data, t=topic: self._on_update(t, data),
                                          names.UPDATE_READER_QOS, raw=True)
        except Exception as err:  # noqa: BLE001 - a task's failure would go unseen: the replies then wait in vain
            self._refusals.error(f"cannot read updates on {short(topic, 120)}: {type(err).__name__}: {short(err)}")

    def _on_update(self, topic: str, data: bytes) -> None:
        expected = None
        try:
            received = read_record_cdr(data, Update)
            with self._lock:
                expected = self._expected.get(received.envelope.header.reply_to)
            self._check(topic, received, expected)
            t0 = time.perf_counter()
            received.verify()
            verify_s = time.perf_counter() - t0
        except Exception as err:  # noqa: BLE001 - whatever arrives on the topic, the inbox keeps serving
            reason = err.reason if isinstance(err, PayloadError) else f"{type(err).__name__}: {short(err)}"
            self._refuse(topic, reason, expected)
            return
        with self._lock:
            if self._expected.get(received.envelope.header.reply_to) is not expected:
                return  # settled while it was hashed
            expected.arrived[received.envelope.arrays.digest] = received
            expected.verify_s += verify_s
            then = expected.then if expected.then is not None and expected.wanted <= expected.arrived.keys() else None
            if then is not None:
                expected.then = None
        if then is not None:
            then({sha: expected.arrived[sha] for sha in expected.wanted}, expected.verify_s)

    def _check(self, topic: str, received: ReceivedRecord, expected: _Expected | None) -> None:
        """Why an update is not taken (raises PayloadError), judged before its arrays are hashed."""
        header = received.envelope.header
        check_header_strings(header, self._limits, "update")
        if expected is None:
            raise PayloadError(PayloadError.STALE_ROUND, f"it answers no pending instruction "
                               f"({short(header.reply_to, 64)!r}, from '{short(header.sender, 64)}')")
        client, expectation = expected.client, expected.expectation
        if header.sender != client.client_id:
            raise PayloadError(PayloadError.UNKNOWN_SENDER, f"it claims to come from '{header.sender}', but the "
                               f"instruction it answers went to '{client.client_id}'")
        if topic != client.update_topic:
            raise PayloadError(PayloadError.UNKNOWN_SENDER, f"'{client.client_id}' publishes its updates on "
                               f"{client.update_topic}, not here")
        if header.run_id != expected.run_id or header.round != expectation.server_round:
            raise PayloadError(PayloadError.STALE_ROUND, f"it is of run {header.run_id} round {header.round}, the "
                               f"instruction of run {expected.run_id} round {expectation.server_round}")
        if received.envelope.arrays.digest in expected.arrived:
            raise PayloadError(PayloadError.STALE_ROUND, "it was taken already (a repeat)")
        if len(expected.arrived) >= UPDATES_PER_REPLY:
            raise PayloadError(PayloadError.OVERSIZED, f"{UPDATES_PER_REPLY} updates were taken for the instruction "
                               "already")
        taken = [len(t.data) for r in expected.arrived.values() for t in r.tensors]
        check_array_bytes(expectation, taken + [len(t.data) for t in received.tensors], self._limits,
                          "the updates of the reply")
        if self._keys is not None:
            key = self._keys.robots.get(client.client_id)
            refusal = (f"'{client.client_id}' is not on the allow-list" if key is None
                       else update_refusal(key, received.envelope, client.client_id))
            if refusal:
                raise PayloadError(PayloadError.UNKNOWN_SENDER, refusal)

    def _refuse(self, topic: str, reason: str, expected: _Expected | None) -> None:
        self._refusals.warning(f"dropped an update on {topic}: {short(reason)}")
        if expected is not None:
            with self._lock:
                expected.refusal = reason

    def _check_waiting(self) -> None:
        now = time.monotonic()
        with self._lock:
            overdue = [e for e in self._expected.values()
                       if e.then is not None and now - e.waiting_since > UPDATE_WAIT_S]
            for e in overdue:
                e.then = None
        for e in overdue:
            have = len(e.wanted & e.arrived.keys())
            reason = (f"{len(e.wanted) - have} of the {len(e.wanted)} updates the reply names did not come on "
                      f"{e.client.update_topic} within {UPDATE_WAIT_S:g} s")
            if e.refusal:
                reason += f" (the last one refused: {short(e.refusal)})"
            try:
                e.missing(reason)
            except Exception as err:  # noqa: BLE001 - the other overdue replies are still to be settled
                self._refusals.error(f"settling a reply whose updates did not come failed: {type(err).__name__}: "
                                     f"{short(err)}")
