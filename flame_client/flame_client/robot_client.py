"""The robot-client node: joins the aggregator and serves its instructions with a Flower ClientApp.

    ./flame run flame_client robot_client --ros-args -r __ns:=/robot_1 \
        -p client_id:=robot_1 -p client_app:=flame_client.apps.toy:app
"""

from __future__ import annotations

import concurrent.futures
import contextvars
import sys
import threading
import time
import traceback
import uuid
from collections import OrderedDict, deque

from flwr.app import ArrayRecord, Context, Message, RecordDict
from flwr.clientapp import ClientApp
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from std_msgs.msg import String

from flame_msgs.action import Instruction
from flame_msgs.msg import FlowerMessage, GlobalModel, Heartbeat, Timing, UpdateVerdict
from flame_msgs.srv import RegisterClient
from flame_transport import names
from flame_transport.codec import Route, decode_message, encode_message, error_reply, read_global_model_cdr
from flame_transport.errors import PayloadError, short
from flame_transport.flower_compat import SUPERLINK_NODE_ID, parse_config, set_task_identity
from flame_transport.loading import load_object
from flame_transport.node_runner import StartupError, run_node
from flame_transport.throttled_log import ThrottledLog
from flame_transport.trust import (RobotKeys, SeenIds, TrustError, instruction_refusal, model_refusal,
                                   registration_answer_refusal, sign_heartbeat, sign_registration, sign_reply,
                                   verdict_refusal)

from .progress import Progress, reporting_to

CLIENT_APP_FAILED = 200
MODELS_KEPT = 4
REPLIES_REMEMBERED = 64  # sent replies whose verdict may still come
REGISTRATION_TIMEOUT_S = 5.0  # unanswered this long, a registration is sent again
INSTRUCTIONS_REMEMBERED = 1024  # instruction ids served, to refuse a replayed instruction
REGISTRATION_WAIT_S = 5.0  # an instruction may overtake the answer to our registration; wait this long for it
CANCEL_POLL_S = 0.1  # how often a running ClientApp's instruction is checked for cancellation
RESULT_KEPT_S = 60  # a served goal (its request and reply, weights included) is dropped this long after; rclpy: 900


class InstructionCancelled(Exception):
    """The aggregator cancelled the instruction (its round gave up on it) while the ClientApp ran."""


class RobotClientNode(Node):
    def __init__(self):
        super().__init__("robot_client")
        self.client_id = self._required("client_id")
        app_spec = self._required("client_app")
        self.aggregator = self.declare_parameter("aggregator", names.AGGREGATOR_NODE).value
        self.task = self.declare_parameter("task", "").value
        self.env_id = self.declare_parameter("env_id", -1).value
        self.num_samples = self.declare_parameter("num_samples", 0).value
        node_config = self.declare_parameter("node_config", "").value
        heartbeat_period = self.declare_parameter("heartbeat_period", 0.5).value
        self.reference_timeout = self.declare_parameter("reference_timeout", 30.0).value
        # Authenticated fleet (flame_transport.trust): this robot's key and the aggregator's public key.
        private_key = self.declare_parameter("private_key", "").value
        aggregator_key = self.declare_parameter("aggregator_key", "").value

        try:
            self.app = load_object(app_spec, "client_app")
            self.node_config = parse_config(node_config)
            self.keys = RobotKeys.load(private_key, aggregator_key)
        except (ValueError, TrustError) as err:
            raise StartupError(str(err)) from None
        if not isinstance(self.app, ClientApp):
            raise StartupError(f"client_app '{app_spec}' is a {type(self.app).__name__}, not a flwr ClientApp")

        self.node_id = 0
        self.run_id = 0
        self.epoch = ""  # the aggregator process this robot is registered with
        self.registered = False
        self._registration_changed = threading.Condition()
        self.incarnation = uuid.uuid4().hex  # tells the aggregator a restart from a repeated registration
        self._heartbeats_sent = 0
        self._instructions_taken = SeenIds(INSTRUCTIONS_REMEMBERED)
        self._refusals = ThrottledLog(self.get_logger())  # forged traffic must not flood the log
        self._newest_round = 0  # of the global models received in this run
        self._contexts: dict[int, Context] = {}
        self._models: OrderedDict[str, ArrayRecord] = OrderedDict()
        self._other_runs_models: OrderedDict[str, ArrayRecord] = OrderedDict()
        self._models_changed = threading.Condition()
        self._replies_sent: deque[str] = deque(maxlen=REPLIES_REMEMBERED)

        instruction_group = MutuallyExclusiveCallbackGroup()  # one instruction at a time
        self._action_server = ActionServer(
            self, Instruction, "instruction", execute_callback=self._execute,
            goal_callback=self._on_goal,
            cancel_callback=lambda _handle: CancelResponse.ACCEPT,
            callback_group=instruction_group, result_timeout=RESULT_KEPT_S)
        self.instruction_action = self.resolve_topic_name("instruction")
        self._register_client = self.create_client(RegisterClient, names.register_service(self.aggregator),
                                                   qos_profile=names.REGISTRATION_QOS)
        self._heartbeat = self.create_publisher(Heartbeat, names.heartbeat_topic(self.aggregator), names.HEARTBEAT_QOS)
        self.create_subscription(GlobalModel, names.model_topic(self.aggregator), self._on_model,
                                 names.MODEL_READER_QOS, callback_group=MutuallyExclusiveCallbackGroup(), raw=True)
        self.create_subscription(UpdateVerdict, names.verdict_topic(self.aggregator), self._on_verdict,
                                 names.VERDICT_QOS)
        self.create_subscription(String, names.epoch_topic(self.aggregator), self._on_epoch, names.EPOCH_QOS)
        self._registration = None
        self._registration_sent = 0.0
        self._register_timer = self.create_timer(1.0, self._try_register)
        self.create_timer(heartbeat_period, self._beat)
        self.get_logger().info(f"'{self.client_id}' hosting {app_spec}; joining {self.aggregator}")
        self._try_register()

    def _required(self, name: str) -> str:
        value = self.declare_parameter(name, "").value
        if not value:
            raise StartupError(f"parameter '{name}' is required (e.g. -p {name}:=...)")
        return value

    # -- joining -------------------------------------------------------------------------
    def _try_register(self, challenge: str = "") -> None:
        if self.registered or not self._register_client.service_is_ready():
            return
        if self._registration is not None and not challenge:
            if time.monotonic() - self._registration_sent < REGISTRATION_TIMEOUT_S:
                return
            self._register_client.remove_pending_request(self._registration)
            self.get_logger().warning(f"no answer to our registration within {REGISTRATION_TIMEOUT_S:g} s; "
                                      "asking again")
        request = RegisterClient.Request(client_id=self.client_id, task=self.task, env_id=self.env_id,
                                         num_samples=self.num_samples, instruction_action=self.instruction_action,
                                         incarnation=self.incarnation, challenge=challenge)
        if self.keys is not None and challenge:
            sign_registration(self.keys.signer, request)
        self._registration, self._registration_sent = self._register_client.call_async(request), time.monotonic()
        self._registration.add_done_callback(lambda f, r=request: self._on_registered(f, r))

    def _on_registered(self, future, request) -> None:
        if future is not self._registration:
            return  # an answer to a request already given up on
        self._registration = None
        try:
            response = future.result()
        except Exception as err:  # noqa: BLE001 - the timer asks again
            self.get_logger().error(f"registration failed: {type(err).__name__}: {err}")
            return
        if not response.accepted and response.challenge and not request.challenge:
            if self.keys is None:
                self.get_logger().error(f"{self.aggregator} admits only authenticated robots: start this one with "
                                        "-p private_key:=FILE -p aggregator_key:=FILE", throttle_duration_sec=30.0)
                return
            self._try_register(challenge=response.challenge)  # the second call: prove who we are
            return
        refusal = "" if self.keys is None else registration_answer_refusal(self.keys.aggregator, request, response)
        if refusal:
            self.get_logger().error(f"ignored a registration answer: {refusal} (another node may be answering for "
                                    f"{self.aggregator}); asking again")
            return
        if not response.accepted:
            self.get_logger().error(f"aggregator refused registration: {short(response.reason)}")
            return
        if response.epoch != self.epoch:  # another aggregator process: its rounds count afresh
            self._newest_round = 0
        self.node_id, self.run_id, self.epoch = response.node_id, response.run_id, response.epoch
        with self._registration_changed:
            self.registered = True
            self._registration_changed.notify_all()
        set_task_identity(self.run_id, self.node_id)
        self._register_timer.cancel()
        self.get_logger().info(f"'{self.client_id}' registered with {self.aggregator} as node {self.node_id} "
                               f"(run {self.run_id}); serving {self.instruction_action}")

    def _on_epoch(self, msg: String) -> None:
        """A new aggregator process (or anyone publishing on its epoch topic: registering again with the
        aggregator that answers costs one call, and changes nothing when the epoch was a lie)."""
        if self.registered and msg.data != self.epoch:
            self.get_logger().warning(f"{self.aggregator} restarted (epoch {short(msg.data, 40)}); registering again")
            self.registered = False
            self._register_timer.reset()
            self._try_register()

    def _beat(self) -> None:
        self._heartbeats_sent += 1
        beat = Heartbeat(client_id=self.client_id, sequence=self._heartbeats_sent, session=self.incarnation)
        if self.keys is not None:
            sign_heartbeat(self.keys.signer, beat)
        self._heartbeat.publish(beat)

    # -- weights sent once for all clients --------------------------------------------------
    def _on_model(self, data: bytes) -> None:
        """Keep the latest global models of our run, and apart from them the latest of other runs
        (or of any run, before we registered: a latched model may come first); junk is refused, the
        robot goes on, and nothing but our run's models can push our run's models out. The model comes
        as CDR bytes, read straight into its arrays (flame_transport.codec.read_global_model_cdr)."""
        try:
            received = read_global_model_cdr(data)
        except PayloadError as err:
            self.get_logger().error(f"refused a global model from the model topic: {err.reason}")
            return
        msg = received.envelope
        header = msg.header
        refusal = "" if self.keys is None else model_refusal(self.keys.aggregator, msg)
        if refusal:
            self._refusals.warning(f"refused a global model from the model topic: {refusal}")
            return
        ours = bool(self.run_id) and header.run_id == self.run_id
        if ours and header.round < self._newest_round:
            self.get_logger().warning(f"refused a global model of round {header.round}, older than round "
                                      f"{self._newest_round}")
            return
        try:
            record = received.decode()
        except Exception as err:  # noqa: BLE001 - whatever arrives on the topic, the robot keeps serving
            reason = err.reason if isinstance(err, PayloadError) else f"{type(err).__name__}: {short(err)}"
            self.get_logger().error(f"refused a global model from the model topic: {reason}")
            return
        with self._models_changed:
            if ours:
                self._newest_round = max(self._newest_round, header.round)
                cache, kept = self._models, MODELS_KEPT
            else:
                cache, kept = self._other_runs_models, MODELS_KEPT
            cache[msg.arrays.sha256] = record
            while len(cache) > kept:
                cache.popitem(last=False)
            self._models_changed.notify_all()

    def _resolve_reference(self, sha256: str) -> ArrayRecord:
        def lookup():
            return self._models.get(sha256) or self._other_runs_models.get(sha256)

        with self._models_changed:
            if not self._models_changed.wait_for(lambda: lookup() is not None, timeout=self.reference_timeout):
                raise PayloadError(PayloadError.UNKNOWN_REFERENCE,
                                   f"referenced model {short(sha256, 12)}… did not arrive on "
                                   f"{names.model_topic(self.aggregator)} within {self.reference_timeout:g} s")
            return lookup()

    def _on_verdict(self, msg: UpdateVerdict) -> None:
        if msg.client_id != self.client_id or msg.reply_message_id not in self._replies_sent:
            return  # about another robot's reply, or one this process never sent (before a restart)
        refusal = "" if self.keys is None else verdict_refusal(self.keys.aggregator, msg)
        if refusal:
            self._refusals.warning(f"ignored a verdict: {refusal}")
            return
        if msg.accepted:
            self.get_logger().info(f"round {msg.header.round}: update accepted by the aggregator "
                                   f"(instruction {msg.instruction_id})")
        else:
            self.get_logger().error(f"round {msg.header.round}: the aggregator rejected our update to instruction "
                                    f"{short(msg.instruction_id, 64)}: {short(msg.reason)}")

    # -- serving instructions -------------------------------------------------------------
    def _on_goal(self, goal) -> GoalResponse:
        """In an authenticated fleet only the aggregator's signed instructions to this robot, of its run,
        each once; whoever else sends a goal gets a refusal and nothing else."""
        if self.keys is None:
            return GoalResponse.ACCEPT
        header = goal.message.header
        refusal = instruction_refusal(self.keys.aggregator, goal.message, receiver=self.client_id)
        if not refusal and header.run_id != self.run_id:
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
        instruction: FlowerMessage = goal_handle.request.message
        reply, timing = self._serve(instruction, goal_handle)
        if goal_handle.is_cancel_requested:
            goal_handle.canceled()
            self.get_logger().warning(f"instruction {instruction.header.message_id} was cancelled by the aggregator")
            return Instruction.Result()
        goal_handle.succeed()
        reply = self.finalize_reply(reply)
        if self.keys is not None:
            sign_reply(self.keys.signer, reply)
        self._replies_sent.append(reply.header.message_id)
        return Instruction.Result(reply=reply, timing=timing)

    def _serve(self, instruction: FlowerMessage, goal_handle) -> tuple[FlowerMessage, Timing]:
        timing = Timing()
        header = instruction.header
        feedback = lambda p: goal_handle.publish_feedback(Instruction.Feedback(  # noqa: E731
            stage=p.stage, epoch=p.epoch, total_epochs=p.total_epochs, loss=p.loss, progress=p.fraction))
        feedback(Progress(stage="received"))
        t0 = time.perf_counter()
        try:
            message = decode_message(instruction, Route(src_node_id=SUPERLINK_NODE_ID, dst_node_id=self.node_id),
                                     resolve_reference=self._resolve_reference)
        except Exception as err:  # noqa: BLE001 - a bad instruction is answered, never fatal
            if not isinstance(err, PayloadError):
                err = PayloadError(PayloadError.MALFORMED, f"undecodable instruction: {type(err).__name__}: {err}")
            self.get_logger().error(f"refusing instruction {short(header.message_id, 64)}: {err.reason}")
            return error_reply(header, sender=self.client_id, code=err.code, reason=err.reason), timing
        timing.decode_s = time.perf_counter() - t0

        t0 = time.perf_counter()
        try:
            feedback(Progress(stage="running"))
            reply = self._run_app(message, header, goal_handle, feedback)
            if not isinstance(reply, Message):
                raise TypeError(f"the ClientApp returned {type(reply).__name__}, not a flwr Message")
        except InstructionCancelled as cancelled:
            self.get_logger().warning(str(cancelled))
            return error_reply(header, sender=self.client_id, code=CLIENT_APP_FAILED, reason=str(cancelled)), timing
        except Exception as err:  # noqa: BLE001 - a failing ClientApp is reported, not fatal
            reason = short(f"ClientApp failed on '{header.message_type}': {type(err).__name__}: {err}")
            self.get_logger().error(reason + "\n" + traceback.format_exc(limit=8)[-4000:])
            return error_reply(header, sender=self.client_id, code=CLIENT_APP_FAILED, reason=reason), timing
        timing.compute_s = time.perf_counter() - t0

        feedback(Progress(stage="replying", fraction=1.0))
        t0 = time.perf_counter()
        try:
            encoded = encode_message(reply, sender=self.client_id, server_round=header.round,
                                     copy=type(self).finalize_reply is not RobotClientNode.finalize_reply)
        except PayloadError as err:
            self.get_logger().error(f"cannot send the ClientApp's reply: {err.reason}")
            return error_reply(header, sender=self.client_id, code=err.code, reason=err.reason), timing
        timing.encode_s = time.perf_counter() - t0
        self.get_logger().info(f"round {header.round}: served '{header.message_type}' in "
                               f"{timing.decode_s + timing.compute_s + timing.encode_s:.2f} s")
        return encoded, timing

    def _run_app(self, message: Message, header, goal_handle, feedback) -> Message:
        """The ClientApp, in a worker thread of its own: when the aggregator cancels the instruction
        the robot answers at once and is free for the next one. A ClientApp that hangs is left behind
        (Python cannot stop a thread) and whatever it returns later is dropped."""
        outcome: concurrent.futures.Future = concurrent.futures.Future()
        with reporting_to(feedback):
            in_context = contextvars.copy_context().run  # the worker reports progress like the caller

        def work():
            try:
                outcome.set_result(in_context(self.app, message, self._flower_context(header.run_id)))
            except BaseException as err:  # noqa: BLE001 - handed to the waiting instruction
                outcome.set_exception(err)

        threading.Thread(target=work, daemon=True, name=f"clientapp-{header.message_type}").start()
        while True:
            try:
                return outcome.result(timeout=CANCEL_POLL_S)
            except concurrent.futures.TimeoutError:
                if goal_handle.is_cancel_requested:
                    raise InstructionCancelled(
                        f"instruction {short(header.message_id, 64)} was cancelled while the ClientApp ran "
                        f"'{short(header.message_type, 40)}'; it is left behind and its result will be dropped")
                if not goal_handle.is_active:
                    raise InstructionCancelled(f"instruction {short(header.message_id, 64)} ended while the "
                                               "ClientApp ran; it is left behind") from None

    def finalize_reply(self, reply: FlowerMessage) -> FlowerMessage:
        """Last look at a reply before it leaves; fault-injection tests override this."""
        return reply

    def _flower_context(self, run_id: int) -> Context:
        """One Context per run, kept across rounds as Flower's SuperNode does."""
        if run_id not in self._contexts:
            self._contexts[run_id] = Context(run_id=run_id, node_id=self.node_id, node_config=dict(self.node_config),
                                             state=RecordDict(), run_config={})
        return self._contexts[run_id]


def main() -> int:
    return run_node("robot_client", RobotClientNode)


if __name__ == "__main__":
    sys.exit(main())
