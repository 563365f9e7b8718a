"""Flower's `Grid` over ROS 2: instructions are Instruction action goals to robot clients.

A stock `flwr.serverapp.strategy.Strategy.start(grid=RosGrid(...))` then does sampling,
timeouts, failure handling and aggregation exactly as under Flower's own engines. Replies
that fail a check (sizes, checksum, sender, round, shapes, NaN/Inf, metrics and the sample
count, records that disagree with the rest of the round's) reach the strategy as Flower error
replies: Flower logs the reason and leaves them out of the aggregate. Each robot hears the
verdict on its reply once the exchange is over.

What goes out (instructions, the global model they share, verdicts) is encoded, signed and
published by the grid's `Outbox` (flame_server.outbox). In an authenticated fleet (`keys`) a reply
counts only when signed by its robot's key, for the instruction it answers, in this run, once;
anything else on the robot's action name is dropped before rclpy takes it for the answer
(`VerifyingActionClient`), so the robot's own answer still gets through. The action clients live on
a node and executor of their own (flame_server.instruction_clients), whose cost per message does not
grow with the fleet. A reply's arrays come by reference, on its robot host's update topic
(flame_server.update_inbox), checked and hashed there before the reply is decoded.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from flwr.app import Error, Message, RecordDict
from flwr.serverapp import Grid
from rclpy.node import Node
from rclpy.serialization import serialize_message
from unique_identifier_msgs.msg import UUID

from flame_msgs.action import Instruction
from flame_transport.codec import ReceivedRecord, Route, array_specs, decode_message
from flame_transport.errors import NodeUnavailable, PayloadError, short
from flame_transport.flower_compat import SUPERLINK_NODE_ID, Run, empty_run
from flame_transport.trust import AggregatorKeys, SeenIds, reply_refusal
from flame_transport.validation import (
    Expectation,
    ReplyLimits,
    check_arrays,
    check_metrics,
    check_routing,
    check_sizes,
    claimed_examples,
    inflated_claims,
    record_signature,
)

from .instruction_clients import InstructionClients
from .outbox import Outbox
from .registry import ClientEntry, ClientRegistry
from .run_records import PushStats, ReplyRecord
from .update_inbox import UpdateInbox

SERVER_WAIT_S = 30.0   # how long a robot's instruction server may take to be discovered
REPLIES_REMEMBERED = 4096  # reply ids taken, to refuse a replayed reply
GOAL_SUCCEEDED = 4     # action_msgs/GoalStatus.STATUS_SUCCEEDED
FLAME_ARRAYS_KEY = "arrays"  # where Flower's message-API strategies put the global model


@dataclass
class _Pending:
    instruction: Message
    client: ClientEntry
    expectation: Expectation
    sent_at: float
    goal_handle: object = None
    goal_uuid: bytes = b""
    record: ReplyRecord | None = None   # the ledger line of its reply, once one came
    reply_id: str = ""                  # the reply's own message id, for its verdict


@dataclass
class GridLedger:
    """Everything the grid observed, for the run store and the benchmark."""

    replies: list[ReplyRecord] = field(default_factory=list)
    pushes: list[PushStats] = field(default_factory=list)

    def drain(self) -> tuple[list[ReplyRecord], list[PushStats]]:
        replies, pushes = self.replies, self.pushes
        self.replies, self.pushes = [], []
        return replies, pushes


class RosGrid(Grid):
    def __init__(self, node: Node, registry: ClientRegistry, run_id: int, outbox: Outbox,
                 poll_interval: float = 0.05, limits: ReplyLimits = ReplyLimits(), keys: AggregatorKeys | None = None,
                 flame_protocol: bool = True):
        """`flame_protocol`: the FLAME ServerApp's rule, a train reply carries the sent arrays back. Other
        ServerApps' replies are checked by what they hold (SecAgg+'s stages are train messages answered
        by config records). `close()` stops the grid's instruction clients."""
        self._node = node
        self._flame_protocol = flame_protocol
        # Train instructions sent through send_and_receive, and the replies to them the ServerApp got as
        # replies (not errors): a run that sent some and got none never trained.
        self.trains_sent = self.trains_accepted = 0
        self._outbox = outbox
        self._limits = limits
        self._keys = keys
        self._by_goal: dict[bytes, _Pending] = {}  # goal uuid -> its pending instruction, while pending
        self._replies_taken = SeenIds(REPLIES_REMEMBERED)
        self._clients = InstructionClients(node, judge_goal=self._judge_goal, judge_result=self._judge_result)
        self._inbox = UpdateInbox(node, limits=limits, keys=keys)
        self._registry = registry
        self._run = empty_run(run_id)
        self._poll_interval = poll_interval
        self._pending: dict[str, _Pending] = {}
        self._replies: dict[str, Message] = {}
        self._answered: dict[str, _Pending] = {}  # replies delivered whose verdict is still to come
        self._cond = threading.Condition()
        self.ledger = GridLedger()
        # (client id, server round, feedback): the robots' progress as they report it.
        self.on_progress: Callable[[str, int, Instruction.Feedback], None] | None = None

    def close(self) -> None:
        self._clients.close()
        self._inbox.close()

    # -- Grid interface --------------------------------------------------------------
    def set_run(self, run: Run) -> None:
        self._run = run

    @property
    def run(self) -> Run:
        return self._run

    def create_message(self, content: RecordDict, message_type: str, dst_node_id: int,
                       group_id: str, ttl: float | None = None) -> Message:
        return Message(content, dst_node_id, message_type, ttl=ttl, group_id=group_id)

    def get_node_ids(self) -> Iterable[int]:
        """Live robots whose instruction server is on the graph (one graph look-up for the whole fleet;
        no entity is created for a robot until it is instructed). Sorted: Flower samples from this
        list, and registration order is a race."""
        topics = {name for name, _types in self._node.get_topic_names_and_types()}
        return sorted(e.node_id for e in self._registry.alive()
                      if f"{e.instruction_action}/_action/status" in topics)

    def push_messages(self, messages: Iterable[Message]) -> Iterable[str]:
        messages = list(messages)
        clients = [self._client_of(message) for message in messages]
        instructions, stats = self._outbox.instructions(messages, [c.client_id for c in clients],
                                                        run_id=self._run.run_id,
                                                        payload_keys=[c.payload_key for c in clients])
        self.ledger.pushes.append(stats)
        for message, client, instruction in zip(messages, clients, instructions):
            pending = _Pending(
                instruction=message, client=client, sent_at=time.monotonic(),
                expectation=Expectation(
                    instruction_id=message.metadata.message_id, client_id=client.client_id,
                    server_round=instruction.header.round, arrays=array_specs(message.content),
                    mirrors_arrays=self._mirrored(message),
                    **self._examples_bound(client)),
            )
            with self._cond:
                self._pending[message.metadata.message_id] = pending
            self._inbox.expect(client, pending.expectation, self._run.run_id)
            self._send_goal(pending, Instruction.Goal(message=instruction))
        return [message.metadata.message_id for message in messages]

    def _mirrored(self, message: Message) -> bool:
        """Whether the reply must carry the sent arrays back: a FLAME protocol train message, which holds the
        global model under the message API's key (the FLAME ServerApp's SecAgg+ rounds send legacy messages,
        answered by config records)."""
        return (self._flame_protocol and message.metadata.message_type.startswith("train")
                and FLAME_ARRAYS_KEY in message.content.array_records)

    def _examples_bound(self, client: ClientEntry) -> dict:
        """The most num-examples a robot's reply may claim: what the operator states, else what the robot
        declared at registration, else the fleet's cap."""
        stated = self._keys.num_examples.get(client.client_id) if self._keys is not None else None
        if stated is not None:
            return {"max_num_examples": stated, "num_examples_source": "the operator's count in the allow-list"}
        if client.num_samples:
            return {"max_num_examples": client.num_samples, "num_examples_source": "the robot's declared samples"}
        return {"max_num_examples": self._limits.max_num_examples, "num_examples_source": "max_num_examples"}

    def pull_messages(self, message_ids: Iterable[str]) -> Iterable[Message]:
        with self._cond:
            ready = [self._replies.pop(i) for i in list(message_ids) if i in self._replies]
        return ready

    def send_and_receive(self, messages: Iterable[Message], *, timeout: float | None = None) -> Iterable[Message]:
        messages = list(messages)
        sent = list(self.push_messages(messages))  # which gives each message its id
        trains = {i for i, m in zip(sent, messages) if m.metadata.message_type.startswith("train")}
        waiting = set(sent)
        deadline = None if timeout is None else time.monotonic() + timeout
        replies: list[Message] = []
        while waiting:
            with self._cond:
                self._cond.wait(self._poll_interval)
            got = list(self.pull_messages(waiting))
            replies.extend(got)
            waiting -= {m.metadata.reply_to_message_id for m in got}
            self._fail_silent_clients(waiting)
            if deadline is not None and time.monotonic() >= deadline and waiting:
                self._give_up(waiting, f"no reply within the round timeout of {timeout:g} s")
                replies.extend(self.pull_messages(waiting))
                break
        # In the order the instructions were sent, not the order the replies arrived: float sums
        # depend on the order, and the same seeds should give the same global model.
        order = {message_id: i for i, message_id in enumerate(sent)}
        replies = self._settle(sorted(replies, key=lambda m: order[m.metadata.reply_to_message_id]))
        self.trains_sent += len(trains)
        self.trains_accepted += sum(1 for m in replies
                                    if m.metadata.reply_to_message_id in trains and not m.has_error())
        return replies

    def client_restarted(self, client_id: str) -> None:
        """A robot registered again: whatever it was serving died with its old process."""
        with self._cond:
            lost = [p for p in self._pending.values() if p.client.client_id == client_id]
        for p in lost:
            self._fail(p, NodeUnavailable.CODE, f"'{client_id}' restarted (registered again) while serving the "
                                                "instruction")

    def _settle(self, replies: list[Message]) -> list[Message]:
        """Verdicts for the exchange: replies whose records disagree with the round's majority (one
        extra metric key would make Flower refuse the whole aggregation), and replies claiming far more
        examples than the others without the operator's word for it, become error replies."""
        with self._cond:
            answered = {m.metadata.reply_to_message_id: self._answered.pop(m.metadata.reply_to_message_id, None)
                        for m in replies}
        signatures = [record_signature(m) for m in replies if not m.has_error()]
        majority = max(dict.fromkeys(signatures), key=signatures.count) if signatures else None
        inflated = self._inflated(replies, answered)
        settled = []
        for reply in replies:
            message_id = reply.metadata.reply_to_message_id
            pending = answered[message_id]
            reason = None
            if pending is not None and not reply.has_error() and record_signature(reply) != majority:
                reason = (f"its records {short(record_signature(reply), 120)} differ from the round's "
                          f"{short(majority, 120)}")
            elif pending is not None and message_id in inflated:
                reason = inflated[message_id]
            if reason is not None:
                self._reject(pending, PayloadError(PayloadError.BAD_METRICS, reason))
                reply = Message(Error(code=PayloadError.BAD_METRICS, reason=pending.record.reason),
                                reply_to=pending.instruction)
            elif pending is not None:
                self._publish_verdict(pending, pending.reply_id, accepted=pending.record.accepted,
                                      reason=pending.record.reason)
            settled.append(reply)
        return settled

    def _inflated(self, replies: list[Message], answered: dict) -> dict[str, str]:
        """Reply (by instruction id) -> why its claimed sample count is not believed."""
        claims = {m.metadata.reply_to_message_id: claimed_examples(m) for m in replies}
        claims = {k: c for k, c in claims.items() if isinstance(c, int) and answered.get(k) is not None}
        suspects = inflated_claims(claims, self._limits.max_weight_ratio)
        stated = self._keys.num_examples if self._keys is not None else {}
        return {k: why for k, why in suspects.items() if answered[k].client.client_id not in stated}

    # -- internals -------------------------------------------------------------------
    def _client_of(self, message: Message) -> ClientEntry:
        client = self._registry.by_node_id(message.metadata.dst_node_id)
        if client is None:
            raise ValueError(f"no registered client has node id {message.metadata.dst_node_id}")
        return client

    def _judge_goal(self, response) -> str:
        if self._keys is not None and not response.accepted:
            return "a refusal cannot be authenticated (another action server may be answering for the robot)"
        return ""

    def _judge_result(self, goal_uuid: bytes, response) -> str:
        if self._keys is None:
            return ""
        with self._cond:
            pending = self._by_goal.get(goal_uuid)
        if pending is None:
            return ""  # given up on already: _on_result sets whatever comes aside
        reply, client_id = response.result.reply, pending.client.client_id
        header = reply.header
        key = self._keys.robots.get(client_id)
        if response.status != GOAL_SUCCEEDED:
            return f"a result with action status {response.status} cannot be authenticated"
        if key is None:
            return f"'{client_id}' is not on the allow-list"
        refusal = reply_refusal(key, reply, client_id)
        if refusal:
            return refusal
        if header.run_id != self._run.run_id:
            return f"the reply belongs to run {header.run_id}, not to the current run {self._run.run_id} (a replay)"
        if header.reply_to != pending.expectation.instruction_id:
            return (f"the reply answers instruction {short(header.reply_to, 64)}, not "
                    f"{pending.expectation.instruction_id} (a replay)")
        if not self._replies_taken.add(header.message_id):
            return f"reply {short(header.message_id, 64)} was taken before (a replay)"
        return ""

    def _send_goal(self, pending: _Pending, goal) -> None:
        def send():
            with self._cond:
                if pending.expectation.instruction_id not in self._pending:
                    return  # given up on while its robot's instruction server was being discovered
            try:
                client = self._clients.client(pending.client.instruction_action)
                if not client.server_is_ready():
                    if time.monotonic() - pending.sent_at > SERVER_WAIT_S:
                        self._fail(pending, NodeUnavailable.CODE, f"no instruction server answers "
                                   f"{pending.client.instruction_action} within {SERVER_WAIT_S:g} s")
                    else:
                        self._clients.retry_later(send)
                    return
                goal_uuid = UUID(uuid=list(uuid.uuid4().bytes))
                with self._cond:
                    pending.goal_uuid = bytes(goal_uuid.uuid)
                    self._by_goal[pending.goal_uuid] = pending
                future = client.send_goal_async(
                    goal, feedback_callback=lambda fb, p=pending: self._feedback(p, fb), goal_uuid=goal_uuid)
            except Exception as err:  # noqa: BLE001
                self._fail(pending, NodeUnavailable.CODE, f"cannot send the instruction: {type(err).__name__}: {err}")
                return
            future.add_done_callback(lambda f, p=pending: self._on_goal_response(p, f))

        self._clients.call_soon(send)

    def _feedback(self, pending: _Pending, feedback_msg) -> None:
        if self._keys is None:  # feedback is a sign of life too, where it cannot be forged for free
            self._registry.touch(pending.client.client_id)
        if self.on_progress is not None:
            self.on_progress(pending.client.client_id, pending.expectation.server_round, feedback_msg.feedback)

    def _on_goal_response(self, pending: _Pending, future) -> None:
        try:
            goal_handle = future.result()
        except Exception as err:  # noqa: BLE001 - a goal that went wrong is a failed instruction
            self._fail(pending, NodeUnavailable.CODE, f"sending the instruction failed: {type(err).__name__}: {err}")
            return
        if not goal_handle.accepted:
            self._fail(pending, NodeUnavailable.CODE,
                       f"'{pending.client.client_id}' refused the instruction (busy or shutting down)")
            return
        pending.goal_handle = goal_handle
        self._clients.call_soon(lambda: goal_handle.get_result_async().add_done_callback(
            lambda f, p=pending: self._on_result(p, f)))

    def _on_result(self, pending: _Pending, future) -> None:
        round_trip = time.monotonic() - pending.sent_at
        try:
            response = future.result()
        except Exception as err:  # noqa: BLE001
            self._fail(pending, NodeUnavailable.CODE, f"no result: {type(err).__name__}: {err}")
            return
        result = response.result
        with self._cond:
            given_up = pending.expectation.instruction_id not in self._pending
        if given_up:
            reason = f"arrived {round_trip:.1f} s after the instruction, when the round had given up on it"
            self._node.get_logger().warning(f"ignored a late reply from '{pending.client.client_id}': {reason}")
            self._publish_verdict(pending, result.reply.header.message_id, accepted=False, reason=reason)
            return
        pending.record = ReplyRecord(client_id=pending.client.client_id,
                                     message_type=pending.instruction.metadata.message_type,
                                     accepted=False, round_trip_s=round_trip,
                                     client_decode_s=result.timing.decode_s,
                                     client_compute_s=result.timing.compute_s,
                                     client_encode_s=result.timing.encode_s)
        pending.reply_id = short(result.reply.header.message_id, 64)
        pending.client.timeouts_in_a_row = 0
        self.ledger.replies.append(pending.record)
        t0 = time.perf_counter()
        header = result.reply.header
        try:
            if response.status != GOAL_SUCCEEDED:
                raise PayloadError(PayloadError.MALFORMED,
                                   f"instruction ended with action status {response.status}")
            check_sizes(pending.expectation, result.reply, self._limits)
            # Once its sizes passed: a liar's oversized reply costs nothing beyond its arrival.
            pending.record.bytes_received = len(serialize_message(result.reply))  # + the updates it names, on decode
            check_routing(pending.expectation, sender=header.sender, reply_to=header.reply_to,
                          server_round=header.round,
                          registered=self._registry.get(header.sender) is not None)
            named = {r.digest for r in result.reply.content.array_records if r.by_reference}
        except Exception as err:  # noqa: BLE001 - any reply that cannot be checked is a refused reply
            if not isinstance(err, PayloadError):
                err = PayloadError(PayloadError.MALFORMED, f"unreadable reply: {type(err).__name__}: {err}")
            self._refuse_reply(pending, err, time.perf_counter() - t0)
            return
        if not named:
            self._decode_reply(pending, result.reply, {}, time.perf_counter() - t0)
            return
        checks_s = time.perf_counter() - t0
        pending.record.by_reference = True
        self._inbox.claim(
            pending.expectation.instruction_id, named,
            then=lambda updates, verify_s: self._decode_reply(pending, result.reply, updates, checks_s + verify_s),
            missing=lambda reason: self._refuse_reply(pending, PayloadError(PayloadError.UNKNOWN_REFERENCE, reason),
                                                      checks_s))

    def _decode_reply(self, pending: _Pending, reply_msg, updates: dict[str, ReceivedRecord], spent_s: float) -> None:
        """Decode a checked reply, its arrays from the updates it names, and hand it on (or refuse it)."""
        t0 = time.perf_counter()

        def resolve(digest: str, content_key: bytes | None):
            update = updates[digest]
            if content_key is not None and not update.sealed:
                raise PayloadError(PayloadError.UNSEALED, f"update {short(digest, 12)}… came in clear, but the reply "
                                   "naming it says it is sealed")
            return update.decode(content_key, verified=True)

        try:
            reply = decode_message(reply_msg, Route(src_node_id=pending.client.node_id, dst_node_id=SUPERLINK_NODE_ID),
                                   resolve_reference=resolve, payload_key=pending.client.payload_key)
            check_arrays(pending.expectation, reply)
            check_metrics(pending.expectation, reply)
        except Exception as err:  # noqa: BLE001 - any undecodable reply is a refused reply
            if not isinstance(err, PayloadError):
                err = PayloadError(PayloadError.MALFORMED, f"undecodable reply: {type(err).__name__}: {err}")
            self._refuse_reply(pending, err, spent_s + time.perf_counter() - t0)
            return
        pending.record.server_decode_s = spent_s + time.perf_counter() - t0
        pending.record.bytes_received += sum(update.nbytes for update in updates.values())
        pending.record.accepted = not reply.has_error()
        if reply.has_error():
            pending.record.reason = short(reply.error.reason)
            self._node.get_logger().warning(
                f"'{pending.client.client_id}' replied with an error: {pending.record.reason}")
            reply = Message(Error(code=reply.error.code, reason=pending.record.reason), reply_to=pending.instruction)
        with self._cond:
            self._answered[pending.expectation.instruction_id] = pending
        self._deliver(pending, reply)

    def _refuse_reply(self, pending: _Pending, err: PayloadError, spent_s: float) -> None:
        pending.record.server_decode_s = spent_s
        self._reject(pending, err)
        self._deliver(pending, Message(Error(code=err.code, reason=err.reason), reply_to=pending.instruction))

    def _reject(self, pending: _Pending, err: PayloadError) -> None:
        pending.record.accepted, pending.record.reason = False, err.reason
        self._node.get_logger().error(
            f"rejected update from '{pending.client.client_id}' (round {pending.expectation.server_round}): "
            f"{err.reason}")
        self._publish_verdict(pending, pending.reply_id, accepted=False, reason=err.reason)

    def _publish_verdict(self, pending: _Pending, reply_id: str, *, accepted: bool, reason: str) -> None:
        self._outbox.publish_verdict(run_id=self._run.run_id, server_round=pending.expectation.server_round,
                                     client_id=pending.client.client_id, reply_id=reply_id,
                                     instruction_id=pending.expectation.instruction_id, accepted=accepted,
                                     reason=reason)

    def _deliver(self, pending: _Pending, reply: Message) -> None:
        self._inbox.forget(pending.expectation.instruction_id)
        with self._cond:
            self._by_goal.pop(pending.goal_uuid, None)
            if self._pending.pop(pending.expectation.instruction_id, None) is None:
                return  # already given up on (timeout / silent client)
            self._replies[pending.expectation.instruction_id] = reply
            self._cond.notify_all()

    def _fail(self, pending: _Pending, code: int, reason: str, timed_out: bool = False) -> None:
        reason = short(reason)
        if timed_out:
            pending.client.timeouts_in_a_row += 1
            if pending.client.timeouts_in_a_row > 1:
                reason += f" ({pending.client.timeouts_in_a_row} instructions in a row)"
        self._node.get_logger().error(f"instruction to '{pending.client.client_id}' failed: {reason}")
        self.ledger.replies.append(ReplyRecord(client_id=pending.client.client_id,
                                               message_type=pending.instruction.metadata.message_type,
                                               accepted=False, reason=reason,
                                               round_trip_s=time.monotonic() - pending.sent_at,
                                               timeouts_in_a_row=pending.client.timeouts_in_a_row))
        self._deliver(pending, Message(Error(code=code, reason=reason), reply_to=pending.instruction))

    def _fail_silent_clients(self, waiting: set[str]) -> None:
        with self._cond:
            silent = [p for i, p in self._pending.items() if i in waiting and not self._registry.is_alive(p.client)]
        for p in silent:
            self._fail(p, NodeUnavailable.CODE,
                       f"'{p.client.client_id}' went silent "
                       f"(no heartbeat for {self._registry.quiet_for(p.client):.1f} s)")
            self._cancel(p)

    def _give_up(self, waiting: set[str], reason: str) -> None:
        with self._cond:
            late = [p for i, p in self._pending.items() if i in waiting]
        for p in late:
            self._fail(p, NodeUnavailable.CODE, f"'{p.client.client_id}': {reason}", timed_out=True)
            self._cancel(p)

    def _cancel(self, pending: _Pending) -> None:
        if pending.goal_handle is None:
            return

        def cancel():
            try:
                pending.goal_handle.cancel_goal_async()
            except Exception as err:  # noqa: BLE001 - the robot may be gone, with its goal
                self._node.get_logger().warning(f"could not cancel the instruction to '{pending.client.client_id}': "
                                                f"{type(err).__name__}: {err}")

        self._clients.call_soon(cancel)
