"""One robot of the federation: its identity, registration, heartbeats and instruction server.

A `HostedRobot` lives in a `RobotHost` (flame_client.robot_host), which owns what the robots of
one process share: the node, the global-model cache, the registration client, the heartbeat
publisher and the slots for running ClientApps. The robot-client node hosts one robot, the fleet
host many; to the aggregator each is the same: its own id, registration, signed heartbeats and
its own Instruction action server under its namespace.
"""

from __future__ import annotations

import concurrent.futures
import contextvars
import threading
import time
import traceback
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from flwr.app import Context, Message, RecordDict
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup

from flame_msgs.action import Instruction
from flame_msgs.msg import FlowerMessage, Header, Heartbeat, Timing, Update, UpdateVerdict
from flame_msgs.srv import RegisterClient
from flame_transport.codec import (
    Route,
    decode_config,
    decode_message,
    encode_message,
    error_reply,
    record_cdr,
    record_envelope,
    reference,
    seal_record,
    sealed_array_records,
    sealed_reference,
    wire_record,
    wire_tensors,
)
from flame_transport.confidentiality import CIPHER, PayloadKeyPair, SealError
from flame_transport.errors import PayloadError, short
from flame_transport.flower_compat import SUPERLINK_NODE_ID, set_task_identity
from flame_transport.throttled_log import ThrottledLog
from flame_transport.trust import (
    RobotKeys,
    SeenIds,
    instruction_refusal,
    registration_answer_refusal,
    sign_heartbeat,
    sign_registration,
    sign_reply,
    sign_update,
    verdict_refusal,
)

from .progress import Progress, reporting_to

CLIENT_APP_FAILED = 200
REPLIES_REMEMBERED = 64  # sent replies whose verdict may still come
REGISTRATION_TIMEOUT_S = 5.0  # unanswered this long, a registration is sent again
INSTRUCTIONS_REMEMBERED = 1024  # instruction ids served, to refuse a replayed instruction
REGISTRATION_WAIT_S = 5.0  # an instruction may overtake the answer to our registration; wait this long for it
RESULT_KEPT_S = 60  # a served goal (its request and reply, weights included) is dropped this long after; rclpy: 900
CANCEL_POLL_S = 0.1  # how often a running ClientApp's instruction is checked for cancellation

ReplyHook = Callable[[FlowerMessage], FlowerMessage]


class InstructionCancelled(Exception):
    """The aggregator cancelled the instruction (its round gave up on it) while the ClientApp ran."""


@dataclass(frozen=True)
class RobotSpec:
    """Who a robot is and what it serves: one robot-client node's parameters, one entry of a fleet."""

    client_id: str
    namespace: str            # the robot's ROS namespace: its action is <namespace>/instruction
    client_app: Callable[[Message, Context], Message]  # a ClientApp, or one behind client mods
    client_app_spec: str      # 'module:attribute', for the log
    task: str = ""
    env_id: int = -1
    num_samples: int = 0
    node_config: dict = field(default_factory=dict)
    keys: RobotKeys | None = None  # authenticated fleet: this robot's key and the aggregator's public key

    @property
    def instruction_action(self) -> str:
        return f"{self.namespace.rstrip('/')}/instruction"


class HostedRobot:
    def __init__(self, host, spec: RobotSpec, logger, finalize_reply: ReplyHook | None = None):
        """`host`: the RobotHost it lives in (node, models, register_client, app_slots, aggregator);
        `finalize_reply`: a last look at each reply before it leaves (fault-injection tests edit it)."""
        self.host = host
        self.spec = spec
        self.client_id = spec.client_id
        self.keys = spec.keys
        self.log = logger
        self._finalize_reply = finalize_reply
        self.node_id = 0
        self.run_id = 0
        self.epoch = ""  # the aggregator process this robot is registered with
        self.registered = False
        self._registration_changed = threading.Condition()
        self.incarnation = uuid.uuid4().hex  # tells the aggregator a restart from a repeated registration
        # Authenticated fleets: this process's half of the payload key, agreed anew at each registration.
        self._payload_key_pair = PayloadKeyPair() if spec.keys is not None else None
        self.payload_key: bytes | None = None  # None: weights travel in clear (the aggregator does not seal)
        self._heartbeats_sent = 0
        self._instructions_taken = SeenIds(INSTRUCTIONS_REMEMBERED)
        self._refusals = ThrottledLog(logger)  # forged traffic must not flood the log
        self._contexts: dict[int, Context] = {}
        self._run_configs: dict[int, dict] = {}  # by run id, from the registration answers
        self._replies_sent: deque[str] = deque(maxlen=REPLIES_REMEMBERED)
        self._registration = None
        self._registration_sent = 0.0
        self.serving = 0  # instructions being executed now (the host waits for them when it closes)
        self._serving_lock = threading.Lock()
        # One instruction at a time per robot; the robots of a host serve theirs side by side.
        self._action_server = ActionServer(
            host.node, Instruction, spec.instruction_action, execute_callback=self._execute,
            goal_callback=self._on_goal, cancel_callback=lambda _handle: CancelResponse.ACCEPT,
            callback_group=MutuallyExclusiveCallbackGroup(), result_timeout=RESULT_KEPT_S)

    # -- joining -------------------------------------------------------------------------
    @property
    def registering(self) -> bool:
        return self._registration is not None

    def try_register(self, challenge: str = "") -> None:
        client = self.host.register_client
        if self.registered or not client.service_is_ready():
            return
        if self._registration is not None and not challenge:
            if time.monotonic() - self._registration_sent < REGISTRATION_TIMEOUT_S:
                return
            client.remove_pending_request(self._registration)
            self.log.warning(f"no answer to our registration within {REGISTRATION_TIMEOUT_S:g} s; asking again")
        spec = self.spec
        request = RegisterClient.Request(client_id=spec.client_id, task=spec.task, env_id=spec.env_id,
                                         num_samples=spec.num_samples, instruction_action=spec.instruction_action,
                                         update_topic=self.host.updates.topic, incarnation=self.incarnation,
                                         challenge=challenge)
        if self._payload_key_pair is not None:
            request.encryption_key = self._payload_key_pair.public_bytes
        if self.keys is not None and challenge:
            sign_registration(self.keys.signer, request)
        self._registration, self._registration_sent = client.call_async(request), time.monotonic()
        self._registration.add_done_callback(lambda f, r=request: self._on_registered(f, r))

    def _on_registered(self, future, request) -> None:
        if future is not self._registration:
            return  # an answer to a request already given up on
        self._registration = None
        try:
            self._take_registration_answer(future, request)
        finally:
            self.host.register_some()  # the next robots' turn

    def _take_registration_answer(self, future, request) -> None:
        try:
            response = future.result()
        except Exception as err:  # noqa: BLE001 - the host's timer asks again
            self.log.error(f"registration failed: {type(err).__name__}: {err}")
            return
        aggregator = self.host.aggregator
        if not response.accepted and response.challenge and not request.challenge:
            if self.keys is None:
                self.log.error(f"{aggregator} admits only authenticated robots: start this one with "
                               "-p private_key:=FILE -p aggregator_key:=FILE", throttle_duration_sec=30.0)
                return
            self.try_register(challenge=response.challenge)  # the second call: prove who we are
            return
        refusal = "" if self.keys is None else registration_answer_refusal(self.keys.aggregator, request, response)
        if refusal:
            self.log.error(f"ignored a registration answer: {refusal} (another node may be answering for "
                           f"{aggregator}); asking again")
            return
        if not response.accepted:
            self.log.error(f"aggregator refused registration: {short(response.reason)}")
            return
        try:
            run_config = decode_config(response.run_config)
        except PayloadError as err:
            # Whoever answers may lie (an open fleet's aggregator is anyone): throttled, its text escaped by `short`.
            self._refusals.error(f"ignored a registration answer: its run config is malformed ({err.reason}); "
                                 "asking again")
            return
        payload_key = None
        if len(response.encryption_key) and self._payload_key_pair is not None:
            try:
                payload_key = self._payload_key_pair.agree(
                    response.encryption_key, run_id=response.run_id, client_id=self.client_id,
                    incarnation=self.incarnation, epoch=response.epoch)
            except SealError as err:
                self._refusals.error(f"ignored a registration answer: {err}; asking again")
                return
        self._run_configs[response.run_id] = run_config  # a run's config never changes (the aggregator's rule)
        self.payload_key = payload_key
        if response.epoch != self.epoch:  # another aggregator process: its rounds count afresh
            self.host.models.forget_rounds(response.run_id)
        self.node_id, self.run_id, self.epoch = response.node_id, response.run_id, response.epoch
        with self._registration_changed:
            self.registered = True
            self._registration_changed.notify_all()
        self.log.info(f"'{self.client_id}' registered with {aggregator} as node {self.node_id} "
                      f"(run {self.run_id}); serving {self.spec.instruction_action}")

    def on_epoch(self, epoch: str) -> None:
        """A new aggregator process (or anyone publishing on its epoch topic: registering again with the
        aggregator that answers costs one call, and changes nothing when the epoch was a lie)."""
        if self.registered and epoch != self.epoch:
            self.log.warning(f"{self.host.aggregator} restarted (epoch {short(epoch, 40)}); registering again")
            self.registered = False  # the host registers it again, with the others

    def heartbeat(self) -> Heartbeat:
        self._heartbeats_sent += 1
        beat = Heartbeat(client_id=self.client_id, sequence=self._heartbeats_sent, session=self.incarnation)
        if self.keys is not None:
            sign_heartbeat(self.keys.signer, beat)
        return beat

    def on_verdict(self, msg: UpdateVerdict) -> None:
        if msg.reply_message_id not in self._replies_sent:
            return  # one this process never sent (before a restart)
        refusal = "" if self.keys is None else verdict_refusal(self.keys.aggregator, msg)
        if refusal:
            self._refusals.warning(f"ignored a verdict: {refusal}")
            return
        if msg.accepted:
            self.log.info(f"round {msg.header.round}: update accepted by the aggregator "
                          f"(instruction {msg.instruction_id})")
        else:
            self.log.error(f"round {msg.header.round}: the aggregator rejected our update to instruction "
                           f"{short(msg.instruction_id, 64)}: {short(msg.reason)}")

    # -- serving instructions -------------------------------------------------------------
    def _on_goal(self, goal) -> GoalResponse:
        """In an authenticated fleet only the aggregator's signed instructions to this robot, of its run,
        each once; whoever else sends a goal gets a refusal and nothing else."""
        if self.keys is None:
            return GoalResponse.ACCEPT
        header = goal.message.header
        refusal = instruction_refusal(self.keys.aggregator, goal.message, receiver=self.client_id)
        if not refusal and (header.run_id != self.run_id or not self.registered):
            with self._registration_changed:  # the aggregator may instruct us before its answer reached us
                self._registration_changed.wait_for(lambda: self.registered, timeout=REGISTRATION_WAIT_S)
            if header.run_id != self.run_id:
                refusal = f"instruction of run {header.run_id}; this robot is registered in run {self.run_id}"
        if not refusal and not self._instructions_taken.add(header.message_id):
            refusal = f"instruction {short(header.message_id, 64)} was served before (a replay)"
        if refusal:
            self._refusals.error(f"refused an instruction: {refusal}")
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def _execute(self, goal_handle) -> Instruction.Result:
        with self._serving_lock:
            self.serving += 1
        try:
            return self._execute_goal(goal_handle)
        finally:
            with self._serving_lock:
                self.serving -= 1

    def _execute_goal(self, goal_handle) -> Instruction.Result:
        instruction: FlowerMessage = goal_handle.request.message
        reply, timing = self._serve(instruction, goal_handle)
        if self.host.closing.is_set():  # the process is stopping: the goal ends with it (rclpy aborts it)
            return Instruction.Result()
        if goal_handle.is_cancel_requested:
            goal_handle.canceled()
            self.log.warning(f"instruction {instruction.header.message_id} was cancelled by the aggregator")
            return Instruction.Result()
        goal_handle.succeed()
        if self._finalize_reply is not None:
            reply = self._finalize_reply(reply)
        if self.keys is not None:
            sign_reply(self.keys.signer, reply)
        self._replies_sent.append(reply.header.message_id)
        return Instruction.Result(reply=reply, timing=timing)

    def _serve(self, instruction: FlowerMessage, goal_handle) -> tuple[FlowerMessage, Timing]:
        timing = Timing()
        header = instruction.header
        payload_key = self.payload_key  # the reply goes sealed under the key the instruction came under
        def feedback(p: Progress) -> None:
            if not self.host.closing.is_set():  # a left-behind ClientApp may report after the node is gone
                goal_handle.publish_feedback(Instruction.Feedback(
                    stage=p.stage, epoch=p.epoch, total_epochs=p.total_epochs, loss=p.loss, progress=p.fraction))

        feedback(Progress(stage="received"))
        t0 = time.perf_counter()
        try:
            message = decode_message(instruction, Route(src_node_id=SUPERLINK_NODE_ID, dst_node_id=self.node_id),
                                     resolve_reference=self.host.models.resolve, payload_key=payload_key)
        except Exception as err:  # noqa: BLE001 - a bad instruction is answered, never fatal
            if not isinstance(err, PayloadError):
                err = PayloadError(PayloadError.MALFORMED, f"undecodable instruction: {type(err).__name__}: {err}")
            self.log.error(f"refusing instruction {short(header.message_id, 64)}: {err.reason}")
            return error_reply(header, sender=self.client_id, code=err.code, reason=err.reason), timing
        timing.decode_s = time.perf_counter() - t0

        t0 = time.perf_counter()
        try:
            reply = self._run_app(message, header, goal_handle, feedback)
            if not isinstance(reply, Message):
                raise TypeError(f"the ClientApp returned {type(reply).__name__}, not a flwr Message")
        except InstructionCancelled as cancelled:
            self.log.warning(str(cancelled))
            return error_reply(header, sender=self.client_id, code=CLIENT_APP_FAILED, reason=str(cancelled)), timing
        except Exception as err:  # noqa: BLE001 - a failing ClientApp is reported, not fatal
            reason = short(f"ClientApp failed on '{header.message_type}': {type(err).__name__}: {err}")
            self.log.error(reason + "\n" + traceback.format_exc(limit=8)[-4000:])
            return error_reply(header, sender=self.client_id, code=CLIENT_APP_FAILED, reason=reason), timing
        timing.compute_s = time.perf_counter() - t0

        feedback(Progress(stage="replying", fraction=1.0))
        t0 = time.perf_counter()
        try:
            encoded = self._encode_reply(reply, header, payload_key)
        except PayloadError as err:
            self.log.error(f"cannot send the ClientApp's reply: {err.reason}")
            return error_reply(header, sender=self.client_id, code=err.code, reason=err.reason), timing
        timing.encode_s = time.perf_counter() - t0
        self.log.info(f"round {header.round}: served '{header.message_type}' in "
                      f"{timing.decode_s + timing.compute_s + timing.encode_s:.2f} s")
        return encoded, timing

    def _encode_reply(self, reply: Message, instruction: Header, payload_key: bytes | None) -> FlowerMessage:
        """The reply in its wire form. Its arrays go ahead of it on the host's update topic, pre-serialized from
        the ClientApp's own bytes (or their sealed ones), and the reply names them by digest. A last look that
        may edit the reply (`finalize_reply`) gets them inline, as copies."""
        if self._finalize_reply is not None or not reply.has_content() or not reply.content.array_records:
            copy = self._finalize_reply is not None
            sealed = (sealed_array_records(reply.content, payload_key, copy)
                      if payload_key is not None and reply.has_content() else None)
            return encode_message(reply, sender=self.client_id, server_round=instruction.round, array_records=sealed,
                                  copy=copy)
        updates, references = [], []
        for key, record in reply.content.array_records.items():
            if payload_key is None:
                wire, cipher = wire_record(record), ""
                references.append(reference(key, wire.digest))
            else:
                sealed = seal_record(wire_tensors(record))
                wire, cipher = sealed.wire, CIPHER
                references.append(sealed_reference(key, sealed, payload_key))
            updates.append((key, wire, cipher))
        encoded = encode_message(reply, sender=self.client_id, server_round=instruction.round,
                                 array_records=references)
        for key, wire, cipher in updates:
            update = record_envelope(Update, key, wire, run_id=encoded.header.run_id, server_round=instruction.round,
                                     sender=self.client_id, cipher=cipher, message_id=encoded.header.message_id,
                                     reply_to=encoded.header.reply_to)
            if self.keys is not None:
                sign_update(self.keys.signer, update)
            self.host.updates.publish(record_cdr(update.header, key, wire, cipher), self.host.closing)
        return encoded

    def _run_app(self, message: Message, header, goal_handle, feedback) -> Message:
        """The ClientApp, in a worker thread of its own once the host has a free slot: when the
        aggregator cancels the instruction the robot answers at once and is free for the next one. A
        ClientApp that hangs is left behind (Python cannot stop a thread), its slot freed, and whatever
        it returns later is dropped."""
        outcome: concurrent.futures.Future = concurrent.futures.Future()
        slot = self.host.app_slots.slot()
        with reporting_to(feedback):
            in_context = contextvars.copy_context().run  # the worker reports progress like the caller

        def work():
            try:
                if not slot.take():
                    return  # abandoned while waiting for a slot
                feedback(Progress(stage="running"))
                set_task_identity(header.run_id, self.node_id)
                outcome.set_result(in_context(self.spec.client_app, message, self._flower_context(header.run_id)))
            except BaseException as err:  # noqa: BLE001 - handed to the waiting instruction
                outcome.set_exception(err)
            finally:
                slot.release()

        feedback(Progress(stage="queued"))
        threading.Thread(target=work, daemon=True, name=f"clientapp-{self.client_id}").start()
        try:
            while True:
                try:
                    return outcome.result(timeout=CANCEL_POLL_S)
                except concurrent.futures.TimeoutError:
                    if self.host.closing.is_set():
                        raise InstructionCancelled(f"instruction {short(header.message_id, 64)}: the robot is "
                                                   "stopping; its ClientApp is left behind") from None
                    if goal_handle.is_cancel_requested:
                        raise InstructionCancelled(
                            f"instruction {short(header.message_id, 64)} was cancelled while the ClientApp ran "
                            f"'{short(header.message_type, 40)}'; it is left behind and its result "
                            "will be dropped") from None
                    if not goal_handle.is_active:
                        raise InstructionCancelled(f"instruction {short(header.message_id, 64)} ended while the "
                                                   "ClientApp ran; it is left behind") from None
        finally:
            slot.release()  # a left-behind ClientApp no longer holds up the robots waiting for a slot

    def _flower_context(self, run_id: int) -> Context:
        """One Context per run, kept across rounds as Flower's SuperNode does."""
        if run_id not in self._contexts:
            self._contexts[run_id] = Context(run_id=run_id, node_id=self.node_id,
                                             node_config=dict(self.spec.node_config), state=RecordDict(),
                                             run_config=dict(self._run_configs.get(run_id, {})))
        return self._contexts[run_id]
