"""Driving a lockstep robot over ROS 2 (the sim node, or a driver with the same contract):
after each command it publishes one message on each state topic, so step k's state is the
k-th message of each since the reset."""

from __future__ import annotations

import threading
import time


class StepInbox:
    """Collects what the robot publishes on several topics, by step."""

    def __init__(self, node, topics: dict[str, tuple[type, str]], qos, raw: bool = False):
        """`topics`: key -> (message type, topic name); with `raw`, messages stay CDR bytes."""
        self._received: dict[str, list] = {key: [] for key in topics}
        self._arrived = threading.Condition()
        for key, (msg_type, topic) in topics.items():
            node.create_subscription(msg_type, topic, lambda msg, k=key: self._on_message(k, msg), qos, raw=raw)

    def _on_message(self, key: str, msg) -> None:
        with self._arrived:
            self._received[key].append(msg)
            self._arrived.notify_all()

    def clear(self) -> None:
        """Call before a reset: what follows is the new episode's."""
        with self._arrived:
            for queue in self._received.values():
                queue.clear()

    def wait(self, step: int, timeout: float) -> dict:
        """The step-th message of every topic; TimeoutError naming the topics that stayed silent."""
        with self._arrived:
            if not self._arrived.wait_for(lambda: all(len(q) > step for q in self._received.values()), timeout):
                missing = [k for k, q in self._received.items() if len(q) <= step]
                raise TimeoutError(f"the robot published no {', '.join(missing)} for step {step} "
                                   f"within {timeout:g} s")
            return {key: queue[step] for key, queue in self._received.items()}


def call(client, request, timeout: float):
    """Call a service from outside the executor's threads and wait for its answer."""
    future = client.call_async(request)
    deadline = time.monotonic() + timeout
    while not future.done():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{client.srv_name} did not answer within {timeout:g} s")
        time.sleep(0.001)
    return future.result()
