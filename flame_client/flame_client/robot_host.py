"""What the robots of one process share: a node, the global models, the aggregator's services.

A `RobotHost` hosts `HostedRobot`s (flame_client.hosted_robot) on one rclpy node and one
executor: one registration client, one heartbeat publisher beating for every robot on one
timer, one publisher of the robots' updates (`<node>/updates`, pre-serialized, named by the
replies), one subscription each to the aggregator's global models (each model checked and decoded
once for all robots), verdicts and epoch, and a bound on how many ClientApps run at once. Each
robot keeps its own id, keys, registration, signed heartbeats and Instruction action server.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from flwr.app import ArrayRecord
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from std_msgs.msg import String

from flame_msgs.msg import GlobalModel, Heartbeat, Update, UpdateVerdict
from flame_msgs.srv import RegisterClient
from flame_transport import names
from flame_transport.codec import ReceivedRecord, read_record_cdr
from flame_transport.errors import PayloadError, short
from flame_transport.parameters import ParameterSpec
from flame_transport.throttled_log import ThrottledLog
from flame_transport.trust import model_refusal

from .hosted_robot import HostedRobot, ReplyHook, RobotSpec


def host_parameters(heartbeat_period: float, reference_timeout: float) -> list[ParameterSpec]:
    """The parameters of any process hosting robots (a robot client, a fleet host), with its defaults."""
    return [
        ParameterSpec("aggregator", names.AGGREGATOR_NODE, "the aggregator node to join (its fully qualified name)"),
        ParameterSpec("aggregator_key", "", "the aggregator's public key (PEM): instructions, models and verdicts "
                      "not signed by it are refused; empty: an open fleet"),
        ParameterSpec("heartbeat_period", heartbeat_period, "seconds between a robot's heartbeats", low=1e-3),
        ParameterSpec("reference_timeout", reference_timeout, "seconds an instruction may wait for the global "
                      "model it names before it is answered with an error", low=1e-3),
    ]


# A robot's own fields: a robot client's parameters, a fleet host's defaults for the robots it hosts.
ROBOT_PARAMETERS = [
    ParameterSpec("client_id", "", "the robot's id at the aggregator (required)"),
    ParameterSpec("client_app", "", "'module:attribute' of the flwr ClientApp serving instructions (required), "
                  "e.g. flame_client.apps.bc:app"),
    ParameterSpec("client_mods", "", "Flower client mods around the ClientApp, 'module:mod,module:mod2' (the first "
                  "outermost; the app's own mods run inside them); 'train=module:mod' for train messages only, "
                  "e.g. train=flwr.clientapp.mod:fixedclipping_mod"),
    ParameterSpec("task", "", "the FLAME task this robot's data is of, told to the aggregator"),
    ParameterSpec("env_id", -1, "the robot's training environment, told to the aggregator (-1: none)"),
    ParameterSpec("num_samples", 0, "training samples the robot declares at registration", low=0),
    ParameterSpec("node_config", "", "the ClientApp's node config, Flower's syntax: \"bag-dir='bags/x' seed=1\""),
    ParameterSpec("private_key", "", "the robot's Ed25519 private key (PEM, mode 600); with aggregator_key"),
]

MODELS_KEPT = 4
CLOSE_WAIT_S = 3.0  # for the instructions in flight when the process stops
REGISTRATION_PERIOD_S = 1.0  # how often robots not yet registered try again
HEARTBEAT_SLICES = 10  # a host's robots beat a slice at a time, spread over the period, not in one burst
REGISTERING_AT_ONCE = 16  # registrations in flight per host: a fleet's burst must not swamp the aggregator
READER_POLL_S = 0.01  # how often an update waiting for the aggregator's reader looks again


class Slot:
    """One ClientApp run's claim on the host's bound: taken when a place is free, given back once,
    by whichever comes first of the run ending and the instruction being abandoned."""

    def __init__(self, semaphore: threading.Semaphore | None):
        self._semaphore = semaphore
        self._lock = threading.Lock()
        self._held = False
        self._released = threading.Event()

    def take(self) -> bool:
        """Wait for a place; False when the instruction was abandoned first."""
        if self._semaphore is None:
            return not self._released.is_set()
        while not self._released.is_set():
            if self._semaphore.acquire(timeout=0.1):
                with self._lock:
                    if self._released.is_set():
                        self._semaphore.release()
                        return False
                    self._held = True
                return True
        return False

    def release(self) -> None:
        with self._lock:
            self._released.set()
            if self._held:
                self._held = False
                self._semaphore.release()


class AppSlots:
    """At most `limit` ClientApps of the host run at once (0: no bound)."""

    def __init__(self, limit: int):
        self.limit = limit
        self._semaphore = threading.Semaphore(limit) if limit > 0 else None

    def slot(self) -> Slot:
        return Slot(self._semaphore)


@dataclass(frozen=True)
class OpenedModel:
    """A sealed model, opened with the key the first instruction naming it brought."""

    record: ArrayRecord


class ModelCache:
    """The latest global models of the robots' runs, and apart from them the latest of other runs (or
    of any run, before a robot registered: a latched model may come first). Junk is refused and nothing
    but our runs' models can push our runs' models out. A model in clear is decoded once, on arrival; a
    sealed one is kept as it came until the first instruction naming it brings its key, then opened once
    for all the host's robots."""

    def __init__(self, log, aggregator_key, source: str, reference_timeout: float,
                 our_runs: Callable[[], set[int]]):
        self._refusals = ThrottledLog(log)
        self._aggregator_key = aggregator_key  # None in an open fleet
        self._source = source
        self._reference_timeout = reference_timeout
        self._our_runs = our_runs
        self._newest_round: dict[int, int] = {}  # of the models received, per run of ours
        self._ours: OrderedDict[str, ArrayRecord | ReceivedRecord | OpenedModel] = OrderedDict()
        self._others: OrderedDict[str, ArrayRecord | ReceivedRecord | OpenedModel] = OrderedDict()
        self._changed = threading.Condition()

    def forget_rounds(self, run_id: int) -> None:
        """Another aggregator process serves the run: its rounds count afresh."""
        with self._changed:
            self._newest_round.pop(run_id, None)

    def on_model(self, data: bytes) -> None:
        """A model as CDR bytes, read straight into its arrays (flame_transport.codec.read_record_cdr)."""
        try:
            received = read_record_cdr(data)
        except PayloadError as err:
            self._refusals.error(f"refused a global model from the model topic: {err.reason}")
            return
        msg = received.envelope
        header = msg.header
        refusal = "" if self._aggregator_key is None else model_refusal(self._aggregator_key, msg)
        if refusal:
            self._refusals.warning(f"refused a global model from the model topic: {refusal}")
            return
        ours = header.run_id in self._our_runs()
        newest = self._newest_round.get(header.run_id, 0)
        if ours and header.round < newest:
            self._refusals.warning(f"refused a global model of round {header.round}, older than round {newest}")
            return
        try:
            if received.sealed:
                received.verify()
                record = received
            else:
                record = received.decode()
        except Exception as err:  # noqa: BLE001 - whatever arrives on the topic, the robots keep serving
            reason = err.reason if isinstance(err, PayloadError) else f"{type(err).__name__}: {short(err)}"
            self._refusals.error(f"refused a global model from the model topic: {reason}")
            return
        with self._changed:
            if ours:
                self._newest_round[header.run_id] = max(newest, header.round)
            cache = self._ours if ours else self._others
            cache[msg.arrays.digest] = record
            while len(cache) > MODELS_KEPT:
                cache.popitem(last=False)
            self._changed.notify_all()

    def resolve(self, digest: str, content_key: bytes | None = None) -> ArrayRecord:
        """The model an instruction names, waiting for it to arrive (PayloadError if it does not), opened with
        the content key the instruction carried when sealed."""
        def cache():
            return next((c for c in (self._ours, self._others) if digest in c), None)

        with self._changed:
            if not self._changed.wait_for(lambda: cache() is not None, timeout=self._reference_timeout):
                raise PayloadError(PayloadError.UNKNOWN_REFERENCE,
                                   f"referenced model {short(digest, 12)}… did not arrive on {self._source} "
                                   f"within {self._reference_timeout:g} s")
            found = cache()
            entry = found[digest]
            if isinstance(entry, ArrayRecord):
                if content_key is not None:
                    raise PayloadError(PayloadError.UNSEALED, f"model {short(digest, 12)}… came in clear, but "
                                       "the instruction naming it says it is sealed")
                return entry
            if content_key is None:
                raise PayloadError(PayloadError.UNSEALED, f"model {short(digest, 12)}… is sealed and the "
                                   "instruction naming it carries no key")
            if isinstance(entry, ReceivedRecord):  # opened once, for every robot of the host
                entry = found[digest] = OpenedModel(entry.decode(content_key))
            return entry.record


class UpdatePublisher:
    """The host's updates topic: each update goes out pre-serialized once a reader is there to take it (the
    topic is volatile, so that an update leaves the writer's history once read)."""

    def __init__(self, node, robots: int, reader_timeout: float):
        self.topic = names.update_topic(node.get_fully_qualified_name())
        self._publisher = node.create_publisher(Update, self.topic, names.update_qos(robots))
        self._reader_timeout = reader_timeout

    def publish(self, cdr: bytes, closing: threading.Event) -> None:
        """Send one update (raises PayloadError when no reader matched within the timeout)."""
        deadline = time.monotonic() + self._reader_timeout
        while self._publisher.get_subscription_count() == 0:
            if time.monotonic() > deadline or closing.is_set():
                raise PayloadError(PayloadError.UNKNOWN_REFERENCE, f"no reader of {self.topic} (the aggregator's) "
                                   f"matched within {self._reader_timeout:g} s; the update was not sent")
            time.sleep(READER_POLL_S)
        self._publisher.publish(cdr)


class RobotHost:
    def __init__(self, node, *, aggregator: str, aggregator_key, heartbeat_period: float,
                 reference_timeout: float, max_running: int = 0, robots: int = 1):
        """`robots`: how many robots the host will have (sizes the update topic's history)."""
        self.node = node
        self.aggregator = aggregator
        self.closing = threading.Event()
        self.robots: dict[str, HostedRobot] = {}
        self.app_slots = AppSlots(max_running)
        self.models = ModelCache(node.get_logger(), aggregator_key, names.model_topic(aggregator),
                                 reference_timeout, self._registered_runs)
        # Registration, heartbeats and epochs on one callback group: a robot's registration state is
        # touched by one thread at a time.
        joining = MutuallyExclusiveCallbackGroup()
        self.register_client = node.create_client(RegisterClient, names.register_service(aggregator),
                                                  qos_profile=names.REGISTRATION_QOS, callback_group=joining)
        self._heartbeat = node.create_publisher(Heartbeat, names.heartbeat_topic(aggregator), names.HEARTBEAT_QOS)
        self.updates = UpdatePublisher(node, robots, reference_timeout)
        # Models are decoded off the executor's other callbacks: a big one takes a while.
        node.create_subscription(GlobalModel, names.model_topic(aggregator), self.models.on_model,
                                 names.MODEL_READER_QOS, callback_group=MutuallyExclusiveCallbackGroup(), raw=True)
        node.create_subscription(UpdateVerdict, names.verdict_topic(aggregator), self._on_verdict,
                                 names.VERDICT_QOS)
        node.create_subscription(String, names.epoch_topic(aggregator), self._on_epoch, names.EPOCH_QOS,
                                 callback_group=joining)
        node.create_timer(REGISTRATION_PERIOD_S, self.register_some, callback_group=joining)
        self._joining = joining
        self._heartbeat_period = heartbeat_period
        self._beat_timer = None
        self._beats = 0

    def close(self, timeout: float = CLOSE_WAIT_S) -> None:
        """Before the node goes: robots stop serving, and the instructions being executed end (they
        poll every CANCEL_POLL_S), so nothing touches an action server that is being destroyed."""
        self.closing.set()
        deadline = time.monotonic() + timeout
        while any(robot.serving for robot in self.robots.values()) and time.monotonic() < deadline:
            time.sleep(0.02)

    def add(self, spec: RobotSpec, logger=None, finalize_reply: ReplyHook | None = None) -> HostedRobot:
        if spec.client_id in self.robots:
            raise ValueError(f"robot '{spec.client_id}' is hosted twice")
        robot = HostedRobot(self, spec, logger or self.node.get_logger().get_child(spec.client_id), finalize_reply)
        self.robots[spec.client_id] = robot
        self._plan_heartbeats()
        self.register_some()
        return robot

    def _plan_heartbeats(self) -> None:
        slices = min(HEARTBEAT_SLICES, len(self.robots))
        if self._beat_timer is not None:
            self.node.destroy_timer(self._beat_timer)
        self._beat_timer = self.node.create_timer(self._heartbeat_period / slices, lambda: self._beat(slices),
                                                  callback_group=self._joining)

    def _registered_runs(self) -> set[int]:
        return {r.run_id for r in self.robots.values() if r.registered}

    def register_some(self) -> None:
        """Ask again for registrations gone unanswered, and start new ones up to REGISTERING_AT_ONCE
        (called by the timer, and whenever a registration settles)."""
        waiting = [r for r in self.robots.values() if not r.registered]
        in_flight = [r for r in waiting if r.registering]
        for robot in in_flight:
            robot.try_register()
        for robot in [r for r in waiting if not r.registering][:max(0, REGISTERING_AT_ONCE - len(in_flight))]:
            robot.try_register()

    def _beat(self, slices: int) -> None:
        """One slice of the robots beats; only registered robots (the aggregator keeps no one else alive)."""
        self._beats += 1
        for robot in list(self.robots.values())[self._beats % slices::slices]:
            if robot.registered:
                self._heartbeat.publish(robot.heartbeat())

    def _on_verdict(self, msg: UpdateVerdict) -> None:
        robot = self.robots.get(msg.client_id)
        if robot is not None:  # verdicts on other robots' replies are not ours to read
            robot.on_verdict(msg)

    def _on_epoch(self, msg: String) -> None:
        for robot in self.robots.values():
            robot.on_epoch(msg.data)
        self.register_some()
