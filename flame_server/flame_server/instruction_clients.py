"""The aggregator's instruction action clients, on a node and an executor of their own.

The grid keeps one action client per robot it has instructed (`VerifyingActionClient`), and a
fleet of hundreds means hundreds of them. rclpy's Python executors rebuild their wait set from
every entity of their nodes at each wake-up and look each ready waitable up in a list, so every
message pays for every client: measured on 2 cores, one wake-up took 1.0 ms with no action
client, 2.5 ms with 100 and 17.6 ms with 400, and a round is hundreds of messages. rclpy's
EventsExecutor (C++) reacts to each entity's own events: 0.5 ms at 400 (`./flame bench fleet` prints
both). So the clients live on the hidden node `<aggregator>/_instructions`,
spun by an EventsExecutor on a thread of its own, and take no remapping of the aggregator's
(robots' action names are absolute, from their registrations).

Everything that touches a client (sends, result requests, cancels, retries) runs on that one
thread, one call at a time: rclpy's ActionClient sends a request, then files its future, and a
response taken in between is dropped ("Ignoring unexpected goal response") and the goal hangs.
"""

from __future__ import annotations

from collections.abc import Callable

import rclpy
from rclpy.node import Node

from flame_msgs.action import Instruction
from flame_transport.errors import short
from flame_transport.node_runner import BackgroundSpinner

from .verifying_action_client import GoalJudge, ResultJudge, VerifyingActionClient

RETRY_PERIOD_S = 0.05  # how often calls waiting for a robot's instruction server are tried again


class InstructionClients:
    def __init__(self, owner: Node, *, judge_goal: GoalJudge, judge_result: ResultJudge):
        self.node = rclpy.create_node("_instructions", namespace=owner.get_fully_qualified_name(),
                                      context=owner.context, use_global_arguments=False)
        self._log = owner.get_logger()
        self._judge_goal, self._judge_result = judge_goal, judge_result
        # Made when a robot is first instructed, not at its registration: idle clients cost nothing per
        # message here, but DDS keeps matching and heartbeating their endpoints, and 400 made at registration
        # (2,000 endpoints) slowed registration from 25 to 47 s and rounds from 3 to 8 s (`./flame bench
        # fleet --robots 20 400`). Never destroyed while the run lives (pulling one from under a pending
        # goal crashes rclpy).
        self._clients: dict[str, VerifyingActionClient] = {}
        self._retrying: list[Callable[[], None]] = []  # calls waiting for a new client's discovery
        self.node.create_timer(RETRY_PERIOD_S, self._retry)
        self._spinner = BackgroundSpinner(self.node, name="instructions", event_driven=True)

    def call_soon(self, call: Callable[[], None]) -> None:
        """Run `call` on the clients' thread (from any thread)."""
        self._spinner.executor.create_task(self._guarded, call)

    def retry_later(self, call: Callable[[], None]) -> None:
        """Run `call` again after RETRY_PERIOD_S (from the clients' thread only)."""
        self._retrying.append(call)

    def client(self, action: str) -> VerifyingActionClient:
        """The action client of `action` (from the clients' thread only)."""
        if action not in self._clients:
            self._clients[action] = VerifyingActionClient(self.node, Instruction, action,
                                                          judge_goal=self._judge_goal, judge_result=self._judge_result)
        return self._clients[action]

    def __len__(self) -> int:
        return len(self._clients)

    def close(self) -> None:
        self._spinner.stop()
        # rclpy's destroy_node leaves a node's action clients, and with them the node itself, alive.
        for client in self._clients.values():
            client.destroy()
        self.node.destroy_node()

    def _guarded(self, call: Callable[[], None]) -> None:
        try:
            call()
        except Exception as err:  # noqa: BLE001 - one failed call must not strand the others queued
            self._log.error(f"instruction call failed: {type(err).__name__}: {short(err)}")

    def _retry(self) -> None:
        waiting, self._retrying = self._retrying, []
        for call in waiting:
            self._guarded(call)
