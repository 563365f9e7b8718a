"""The aggregator node: registers robot clients and hosts a Flower ServerApp over ROS 2.

    ./flame run flame_server aggregator --ros-args -p strategy:=fedavg -p num_rounds:=3 \
        -p min_clients:=3 -p run_dir:=/tmp/run

The node hands the ServerApp (`server_app`, default: the FLAME protocol, flame_server.apps.flame)
a `RosGrid` and a Flower `Context`, as Flower's own engines hand it theirs, the way the robot
client hosts a ClientApp. The node's own parameters are NODE_PARAMETERS; every other `-p` is
the ServerApp's run config, together with the entries of `run_config` (Flower's `key=value`
syntax) and `run_dir`.
"""

from __future__ import annotations

import random
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import rclpy
import torch
from flwr.app import Context, RecordDict
from flwr.serverapp import ServerApp
from rclpy.node import Node
from rclpy.validate_full_topic_name import validate_full_topic_name
from std_msgs.msg import String

from flame_msgs.msg import GlobalModel, Heartbeat, UpdateVerdict
from flame_msgs.srv import RegisterClient
from flame_transport import names
from flame_transport.codec import encode_config
from flame_transport.confidentiality import PayloadKeyPair, SealError
from flame_transport.errors import PayloadError, short
from flame_transport.flower_compat import SUPERLINK_NODE_ID, parse_config, set_task_identity
from flame_transport.loading import load_object
from flame_transport.node_runner import BackgroundSpinner, StartupError, run_node
from flame_transport.parameters import AUTO_DECLARE, ROS_PARAMETERS, ParameterSpec, declare_parameters, refuse_changes
from flame_transport.throttled_log import ThrottledLog
from flame_transport.trust import (
    AggregatorKeys,
    Challenges,
    TrustError,
    heartbeat_refusal,
    registration_refusal,
    sign_registration_answer,
)
from flame_transport.validation import ReplyLimits

from .flame_config import FlameConfig
from .outbox import Outbox
from .registry import ClientEntry, ClientRegistry, node_id_for
from .ros_grid import RosGrid
from .run_records import ClientProgress, Progress

DEFAULT_SERVER_APP = "flame_server.apps.flame:app"
# The node's own parameters; all others go to the ServerApp's run config.
NODE_PARAMETERS = [
    ParameterSpec("server_app", DEFAULT_SERVER_APP, "'module:attribute' of the flwr ServerApp this node hosts"),
    ParameterSpec("run_config", "",
                  "more run config for the ServerApp, Flower's syntax: \"num-server-rounds=3 lr=0.1\""),
    ParameterSpec("run_dir", "", "the run folder (default runs/<timestamp>); also in the run config"),
    ParameterSpec("run_id", 0, "the run id (0: a fresh random one)", low=0),
    ParameterSpec("seed", 0, "seeds random, numpy and torch before the app starts (Flower's sampling)"),
    ParameterSpec("start_with_robots", 0, "the ServerApp starts once this many robots are registered (0: at "
                  "once), as a Flower app run after its SuperNodes connected sees them all from its start",
                  low=0),
    # The ServerApp's torch work beside the robots on the same cores: torch's default (a thread per core)
    # spins its threads against them, ten times slower (docs/ARCHITECTURE.md). The central evaluation's
    # offline pass, while the robots wait, takes evaluation.workers' cores instead.
    ParameterSpec("torch_threads", 1, "torch threads of the ServerApp in this process (0: torch's default); "
                  "the central evaluation's offline pass takes as many as evaluation.workers", low=0),
    ParameterSpec("heartbeat_timeout", 10.0, "seconds: a client that lags the fleet's heartbeats this long is "
                  "dropped", low=1e-3),
    # Authenticated fleet (flame_transport.trust; `./flame keys generate`): both, or neither for an open fleet.
    ParameterSpec("private_key", "", "the aggregator's Ed25519 private key (PEM, mode 600); with authorized_keys"),
    ParameterSpec("authorized_keys", "", "the allow-list (YAML): robot id -> public key; empty: an open fleet"),
    ParameterSpec("seal_payloads", True, "with keys: the weights go sealed to their receiver, so that no other node "
                  "on the domain reads them (flame_transport.confidentiality); false: signed, in clear"),
    # Bounds on what a robot may send (flame_transport.validation.ReplyLimits).
    ParameterSpec("max_num_examples", ReplyLimits.max_num_examples, "the cap on a reply's num-examples, and on "
                  "the num_samples a robot declares", low=1),
    ParameterSpec("max_reply_string", ReplyLimits.max_string_chars, "characters in any header string of a reply, "
                  "and in a client id", low=1),
    ParameterSpec("max_reply_entries", ReplyLimits.max_entries, "metric and config entries in a reply", low=1),
    ParameterSpec("max_weight_ratio", ReplyLimits.max_weight_ratio, "a reply claiming more num-examples than this "
                  "times the median of the round's other replies is refused, unless the allow-list states the "
                  "robot's count (0: no such check)", low=0.0),
]
PROGRESS_PERIOD_S = 2.0


class Liveness:
    """Heartbeats taken on a node and executor of their own: a fleet of hundreds beats hundreds of
    times a second, and there they neither wait behind registrations nor slow them. The executor is
    rclpy's EventsExecutor, which costs less per message than its Python ones. Its node is
    `<aggregator>/_liveness`, hidden, and takes no remapping of the aggregator's."""

    def __init__(self, owner: Node, topic: str, on_heartbeat):
        self.node = rclpy.create_node("_liveness", namespace=owner.get_fully_qualified_name(),
                                      context=owner.context, use_global_arguments=False)
        self.node.create_subscription(Heartbeat, topic, on_heartbeat, names.HEARTBEAT_QOS)
        self._spinner = BackgroundSpinner(self.node, name="liveness", event_driven=True)

    def close(self) -> None:
        self._spinner.close()


class AggregatorNode(Node):
    def __init__(self, **node_options):
        # Parameters are the hosted app's to define: take every override, not only those declared here.
        super().__init__("aggregator", **AUTO_DECLARE, **node_options)
        # Every other override is the hosted app's run config, which the app checks (FlameConfig does).
        own = declare_parameters(self, NODE_PARAMETERS, also_accept=lambda _name: True)
        self.server_app_spec = own["server_app"]
        try:
            self.server_app = load_object(self.server_app_spec, "server_app")
        except ValueError as err:
            raise StartupError(str(err)) from None
        if not isinstance(self.server_app, ServerApp):
            raise StartupError(f"server_app '{self.server_app_spec}' is a {type(self.server_app).__name__}, "
                               "not a flwr ServerApp")
        self.limits = ReplyLimits(max_string_chars=own["max_reply_string"], max_entries=own["max_reply_entries"],
                                  max_num_examples=own["max_num_examples"], max_weight_ratio=own["max_weight_ratio"])
        self.run_id = own["run_id"] or uuid.uuid4().int >> 65
        self.seed = own["seed"]
        self.start_with_robots = own["start_with_robots"]
        self.torch_threads = own["torch_threads"]
        self.run_dir = Path(own["run_dir"] or f"runs/{time.strftime('%Y%m%d-%H%M%S')}")
        self.run_config = self._run_config(own["run_config"])
        try:  # what every registered robot's ClientApps get as context.run_config
            self._wire_run_config = encode_config("run_config", self.run_config)
        except PayloadError as err:
            raise StartupError(f"the run config cannot go to the robots: {err.reason}") from None
        try:
            self.keys = AggregatorKeys.load(own["private_key"], own["authorized_keys"])
        except TrustError as err:
            raise StartupError(str(err)) from None
        self.challenges = Challenges()
        # This process's half of every robot's payload key (None: the weights travel in clear).
        self.payload_key_pair = PayloadKeyPair() if self.keys is not None and own["seal_payloads"] else None
        self._refusals = ThrottledLog(self.get_logger())  # forged traffic must not flood the log
        if self.keys is None:
            self.get_logger().warning(
                "open fleet: any node on this ROS domain can join, send updates and speak for any robot; "
                "give -p private_key:=FILE -p authorized_keys:=FILE to admit only known robots")
        else:
            self.get_logger().info(f"authenticated fleet: {len(self.keys.robots)} robot(s) on the allow-list "
                                   f"{self.keys.allow_list}; weights "
                                   + ("sealed to their receivers" if self.payload_key_pair else
                                      "in clear (seal_payloads is false): any node on the domain can read them"))

        self.registry = ClientRegistry(own["heartbeat_timeout"])
        me = self.get_fully_qualified_name()
        self.create_service(RegisterClient, names.register_service(me), self._on_register,
                            qos_profile=names.REGISTRATION_QOS)
        self._liveness = Liveness(self, names.heartbeat_topic(me), self._on_heartbeat)
        self.model_publisher = self.create_publisher(GlobalModel, names.model_topic(me), names.MODEL_QOS)
        self.verdict_publisher = self.create_publisher(UpdateVerdict, names.verdict_topic(me), names.VERDICT_QOS)
        # A new id each start: robots registered with an earlier process of ours register again.
        self.epoch = uuid.uuid4().hex
        self.epoch_publisher = self.create_publisher(String, names.epoch_topic(me), names.EPOCH_QOS)
        self.epoch_publisher.publish(String(data=self.epoch))
        self._progress = Progress(time=time.time(), round=0)
        self._progress_changed = False
        self._progress_lock = threading.Lock()  # feedback arrives on executor threads, the timer reads
        self._grid: RosGrid | None = None
        refuse_changes(self)  # the app's run config is read once too

    # -- parameters ----------------------------------------------------------------------
    def _run_config(self, text: str) -> dict:
        own = {spec.name for spec in NODE_PARAMETERS}
        config = {name: self.get_parameter(name).value for name in self.list_parameters([], 0).names
                  if name not in own and name not in ROS_PARAMETERS}
        try:
            extra = parse_config(text)
        except ValueError as err:
            raise StartupError(f"parameter 'run_config': {err}") from None
        twice = sorted(set(config) & set(extra))
        if twice:
            raise StartupError(f"{', '.join(twice)} given both as parameters and in run_config")
        return {**config, **extra, "run_dir": str(self.run_dir)}

    # -- fleet ---------------------------------------------------------------------------
    def _wait_for_robots(self) -> None:
        said = time.monotonic()
        while len(self.registry) < self.start_with_robots:
            if time.monotonic() - said >= 10.0:
                self.get_logger().info(f"waiting for robots: {len(self.registry)} of the {self.start_with_robots} "
                                       "the ServerApp starts with are registered")
                said = time.monotonic()
            time.sleep(0.05)

    def _on_register(self, request, response):
        if (self.keys is not None and not request.challenge and request.client_id in self.keys.robots
                and not self._registration_refusal(request)):
            # The first of an authenticated registration's two calls: hand out the challenge to sign.
            response.accepted, response.challenge = False, self.challenges.issue(request.client_id)
            response.reason = "authentication required: sign the challenge"
            return self._signed(request, response)
        refusal = self._registration_refusal(request) or self._authentication_refusal(request)
        payload_key = None
        if not refusal and self.payload_key_pair is not None:
            payload_key, refusal = self._payload_key(request)
        if refusal:
            response.accepted, response.reason = False, refusal
            self._refusals.warning(f"refused a registration: {short(refusal)}")
            return self._signed(request, response)
        previous = self.registry.get(request.client_id)
        node_id = node_id_for(request.client_id)
        self.registry.add(ClientEntry(
            client_id=request.client_id, node_id=node_id, task=request.task, env_id=request.env_id,
            num_samples=request.num_samples, instruction_action=request.instruction_action,
            update_topic=request.update_topic, incarnation=request.incarnation, payload_key=payload_key))
        restarted = previous is not None and previous.incarnation != request.incarnation
        if restarted and self._grid is not None:
            self._grid.client_restarted(request.client_id)
        self.get_logger().info(
            f"{'re-' if previous else ''}registered '{request.client_id}'{' (restarted)' if restarted else ''} "
            f"(node {node_id}, task '{short(request.task, 40)}', env {request.env_id}, {request.num_samples} "
            f"samples) -> {len(self.registry)} client(s)")
        response.accepted, response.node_id, response.run_id, response.epoch = True, node_id, self.run_id, self.epoch
        response.run_config = self._wire_run_config
        if self.payload_key_pair is not None:
            response.encryption_key = self.payload_key_pair.public_bytes
        return self._signed(request, response)

    def _payload_key(self, request) -> tuple[bytes | None, str]:
        """The payload key agreed with a registering robot process, or why there is none."""
        if not len(request.encryption_key):
            return None, (f"'{request.client_id}' sent no encryption key, and this aggregator seals the weights it "
                          "sends and takes (a robot of an earlier FLAME-ROS, or start the aggregator with "
                          "-p seal_payloads:=false)")
        try:
            return self.payload_key_pair.agree(request.encryption_key, run_id=self.run_id,
                                               client_id=request.client_id, incarnation=request.incarnation,
                                               epoch=self.epoch), ""
        except SealError as err:
            return None, f"'{request.client_id}' sent {err}"

    def _signed(self, request, response):
        if self.keys is not None:
            sign_registration_answer(self.keys.signer, request, response)
        return response

    def _authentication_refusal(self, request) -> str:
        """Why an authenticated fleet refuses this registration's proof of identity, or ""."""
        if self.keys is None:
            return ""
        key = self.keys.robots.get(request.client_id)
        if key is None:
            return f"'{request.client_id}' is not on the allow-list {self.keys.allow_list}"
        return registration_refusal(key, request) or self.challenges.redeem(request.client_id, request.challenge)

    def _registration_refusal(self, request) -> str:
        """Why a registration is refused, or "" when it is fine."""
        limit = self.limits.max_string_chars
        if not request.client_id:
            return "client_id is empty"
        for name in ("client_id", "task", "instruction_action", "update_topic"):
            if len(getattr(request, name)) > limit:
                return f"{name} holds {len(getattr(request, name))} characters (at most {limit})"
        for name, what in (("instruction_action", "action"), ("update_topic", "topic")):
            value = getattr(request, name)
            if not value and name == "update_topic":
                continue  # a robot whose replies carry their arrays inline
            try:
                validate_full_topic_name(value)
            except Exception as err:  # noqa: BLE001 - rclpy raises its own types for a bad name
                return short(f"{name.replace('_', ' ')} '{value}' is not a valid ROS {what} name: "
                             f"{type(err).__name__}: {err}")
        if not 0 <= request.num_samples <= self.limits.max_num_examples:
            return (f"'{request.client_id}' declares {request.num_samples} samples; at most "
                    f"{self.limits.max_num_examples} (max_num_examples) are believed")
        if len(request.incarnation) > limit or len(request.challenge) > limit:
            return f"incarnation or challenge longer than {limit} characters"
        previous = self.registry.get(request.client_id)
        # In an open fleet a robot's place is its action name; a robot that proves its key may move.
        if self.keys is None and previous is not None and previous.instruction_action != request.instruction_action:
            return (f"'{request.client_id}' is registered with instruction action {previous.instruction_action}, "
                    f"not {short(request.instruction_action, 80)}; restart it in its namespace, or restart the "
                    "aggregator")
        return ""

    def _on_heartbeat(self, msg: Heartbeat) -> None:
        if self.keys is None:
            self.registry.touch(msg.client_id)
            return
        entry, key = self.registry.get(msg.client_id), self.keys.robots.get(msg.client_id)
        if entry is None or key is None:
            return  # not (yet) registered: nothing to keep alive
        refusal = heartbeat_refusal(key, msg)
        if not refusal and msg.session != entry.incarnation:
            refusal = f"heartbeat of '{entry.client_id}' comes from another process than the one registered"
        if not refusal and not self.registry.touch(msg.client_id, msg.sequence):
            refusal = f"heartbeat {msg.sequence} of '{entry.client_id}' is not newer than the last (a replay)"
        if refusal:
            self._refusals.warning(f"dropped a heartbeat: {short(refusal)}")

    def destroy_node(self):
        self._liveness.close()
        if self._grid is not None:
            self._grid.close()
        return super().destroy_node()

    # -- progress, for dashboards such as `flame demo` -------------------------------------
    def _on_progress(self, client_id: str, server_round: int, feedback) -> None:
        with self._progress_lock:
            if server_round != self._progress.round:
                self._progress.round, self._progress.clients = server_round, {}
            self._progress.clients[client_id] = ClientProgress(
                stage=short(feedback.stage, 40), epoch=feedback.epoch, total_epochs=feedback.total_epochs,
                loss=feedback.loss, fraction=feedback.progress)
            self._progress_changed = True
        detail = f" epoch {feedback.epoch}/{feedback.total_epochs}" if feedback.total_epochs else ""
        if feedback.loss == feedback.loss:  # not NaN
            detail += f" loss {feedback.loss:.4g}"
        self.get_logger().debug(f"{client_id}: {short(feedback.stage, 40)}{detail} ({feedback.progress:.0%})")

    def _write_progress(self) -> None:
        with self._progress_lock:
            if not self._progress_changed:
                return
            self._progress_changed = False
            self._progress.time = time.time()
            snapshot = Progress(self._progress.time, self._progress.round, dict(self._progress.clients))
        try:
            snapshot.save(self.run_dir)
        except OSError as err:  # a dashboard file: worth a warning, never the node
            self.get_logger().warning(f"cannot write {Progress.path(self.run_dir)}: {err}")

    # -- hosting the ServerApp -----------------------------------------------------------
    def make_grid(self) -> RosGrid:
        if self._grid is not None:
            self._grid.close()
        outbox = Outbox(self.model_publisher, self.verdict_publisher,
                        signer=None if self.keys is None else self.keys.signer,
                        sealing=self.payload_key_pair is not None)
        grid = RosGrid(self, self.registry, self.run_id, outbox, limits=self.limits,
                       keys=self.keys, flame_protocol=self.server_app_spec == DEFAULT_SERVER_APP)
        grid.on_progress = self._on_progress
        self._grid = grid
        return grid

    def run_server_app(self) -> None:
        random.seed(self.seed)  # Flower samples clients with `random`
        np.random.seed(self.seed)
        torch.manual_seed(self.seed)
        if self.torch_threads:
            torch.set_num_threads(self.torch_threads)
        set_task_identity(self.run_id, SUPERLINK_NODE_ID)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.create_timer(PROGRESS_PERIOD_S, self._write_progress)
        context = Context(run_id=self.run_id, node_id=SUPERLINK_NODE_ID, node_config={}, state=RecordDict(),
                          run_config=dict(self.run_config))
        self.get_logger().info(f"run {self.run_id}: hosting {self.server_app_spec}; run folder {self.run_dir}")
        grid = self.make_grid()
        self._wait_for_robots()
        self.server_app(grid, context)
        if grid.trains_sent and not grid.trains_accepted:
            raise RuntimeError(f"the ServerApp finished, but none of the {grid.trains_sent} train instruction(s) it "
                               "sent got an accepted reply: no robot trained, and the global model is the one it "
                               "started from (each robot's log says why it failed)")
        self.get_logger().info(f"the ServerApp finished; results in {self.run_dir}")


def main() -> int:
    parameters = {"the node's parameters": NODE_PARAMETERS,
                  f"the run config of the default ServerApp, {DEFAULT_SERVER_APP} (every other -p goes to the app)":
                  FlameConfig.parameter_specs()}
    return run_node("aggregator", AggregatorNode, main_thread=AggregatorNode.run_server_app, parameters=parameters,
                    summary=__doc__)


if __name__ == "__main__":
    sys.exit(main())
