"""The robot-client node: one robot joins the aggregator and serves its instructions with a Flower ClientApp.

    ./flame run flame_client robot_client --ros-args -r __ns:=/robot_1 \
        -p client_id:=robot_1 -p client_app:=flame_client.apps.toy:app

Many robots in one process: the fleet host (flame_client.fleet). Both host `HostedRobot`s
(flame_client.hosted_robot), so the aggregator cannot tell them apart.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable

from flwr.app import Context, Message
from flwr.clientapp import ClientApp
from rclpy.node import Node

from flame_msgs.msg import FlowerMessage
from flame_transport.flower_compat import parse_config
from flame_transport.loading import load_object
from flame_transport.node_runner import StartupError, run_node
from flame_transport.parameters import AUTO_DECLARE, ParameterSpec, declare_parameters
from flame_transport.trust import RobotKeys, TrustError

from .hosted_robot import RobotSpec
from .robot_host import ROBOT_PARAMETERS, RobotHost, host_parameters

ClientAppCall = Callable[[Message, Context], Message]
MESSAGE_TYPES = ("train", "evaluate", "query")  # Flower's, each also as "<type>.<action>"


def load_client_app(spec: str, mods: str = "") -> ClientAppCall:
    """The ClientApp at `spec`, behind the client mods listed in `mods`, the first outermost, with the app's own
    mods inside them: 'module:mod' wraps every message, as Flower's `ClientApp(mods=[...])` does, and
    '<type>=module:mod' (e.g. 'train=flwr.clientapp.mod:fixedclipping_mod') only messages of that type, as
    `@app.train(mods=[...])` does."""
    scoped = [_parse_mod(entry.strip()) for entry in mods.split(",") if entry.strip()]
    try:
        app = load_object(spec, "client_app")
        wrappers = [(kind, name, load_object(name, "client mod")) for kind, name in scoped]
    except ValueError as err:
        raise StartupError(str(err)) from None
    if not isinstance(app, ClientApp):
        raise StartupError(f"client_app '{spec}' is a {type(app).__name__}, not a flwr ClientApp")
    call: ClientAppCall = app
    for kind, name, mod in reversed(wrappers):
        if not callable(mod):
            raise StartupError(f"client mod '{name}' is a {type(mod).__name__}, not a Flower Mod (a function of "
                               "message, context and call_next)")
        call = functools.partial(_through_mod, mod, kind, call)
    return call


def _parse_mod(entry: str) -> tuple[str, str]:
    kind, _, name = entry.rpartition("=")
    if kind not in ("", *MESSAGE_TYPES):
        raise StartupError(f"client mod '{entry}': '{kind}=' names no message type (one of {', '.join(MESSAGE_TYPES)})")
    return kind, name


def _through_mod(mod, kind: str, call_next: ClientAppCall, message: Message, context: Context) -> Message:
    message_type = message.metadata.message_type
    if kind and message_type != kind and not message_type.startswith(f"{kind}."):
        return call_next(message, context)
    return mod(message, context, call_next)


class RobotClientNode(Node):
    EXTRA_PARAMETERS: list[ParameterSpec] = []  # a subclass's own (fault-injection tests)

    def __init__(self):
        super().__init__("robot_client", **AUTO_DECLARE)
        p = declare_parameters(self, self.parameter_specs())
        for name in ("client_id", "client_app"):
            if not p[name]:
                raise StartupError(f"parameter '{name}' is required (e.g. -p {name}:=...)")
        client_id, app_spec, mods, aggregator = p["client_id"], p["client_app"], p["client_mods"], p["aggregator"]
        task, env_id, num_samples, node_config = p["task"], p["env_id"], p["num_samples"], p["node_config"]
        heartbeat_period, reference_timeout = p["heartbeat_period"], p["reference_timeout"]
        private_key, aggregator_key = p["private_key"], p["aggregator_key"]

        app = load_client_app(app_spec, mods)
        try:
            config = parse_config(node_config)
            keys = RobotKeys.load(private_key, aggregator_key)
        except (ValueError, TrustError) as err:
            raise StartupError(str(err)) from None

        self.host = RobotHost(self, aggregator=aggregator, aggregator_key=keys.aggregator if keys else None,
                              heartbeat_period=heartbeat_period, reference_timeout=reference_timeout)
        spec = RobotSpec(client_id=client_id, namespace=self.get_namespace(), client_app=app,
                         client_app_spec=app_spec, task=task, env_id=env_id, num_samples=num_samples,
                         node_config=config, keys=keys)
        self.get_logger().info(f"'{client_id}' hosting {app_spec}; joining {aggregator}")
        edits_replies = type(self).finalize_reply is not RobotClientNode.finalize_reply
        self.robot = self.host.add(spec, logger=self.get_logger(),
                                   finalize_reply=self.finalize_reply if edits_replies else None)

    @classmethod
    def parameter_specs(cls) -> list[ParameterSpec]:
        return host_parameters(heartbeat_period=0.5, reference_timeout=30.0) + ROBOT_PARAMETERS + cls.EXTRA_PARAMETERS

    def prepare_shutdown(self) -> None:
        """Called by run_node before the node is destroyed."""
        self.host.close()

    def finalize_reply(self, reply: FlowerMessage) -> FlowerMessage:
        """Last look at a reply before it leaves; fault-injection tests override this."""
        return reply


def main() -> int:
    return run_node("robot_client", RobotClientNode, parameters=RobotClientNode.parameter_specs(),
                    summary=__doc__)


if __name__ == "__main__":
    sys.exit(main())
