"""The aggregator's view of the fleet: who registered, and who is still alive."""

from __future__ import annotations

import hashlib
import threading
import time
from dataclasses import dataclass, field

# A client quiet this many heartbeat timeouts is dead even if the whole fleet is quiet.
STARVATION_ALLOWANCE = 5


def node_id_for(client_id: str) -> int:
    """A stable Flower node id per client id (0 and 1 are taken by Flower itself)."""
    return int.from_bytes(hashlib.sha256(client_id.encode()).digest()[:7], "little") + 2


@dataclass
class ClientEntry:
    client_id: str
    node_id: int
    task: str
    env_id: int
    num_samples: int
    instruction_action: str
    update_topic: str = ""  # where its process publishes its updates; "": its replies carry them inline
    incarnation: str = ""  # the robot process's own id: a new one means the robot restarted
    payload_key: bytes | None = None  # agreed with that process when the aggregator seals (confidentiality)
    last_sequence: int = 0  # of the newest heartbeat taken
    last_seen: float = field(default_factory=time.monotonic)
    timeouts_in_a_row: int = 0  # instructions it let run out since its last reply


class ClientRegistry:
    """Thread-safe: the executor registers and refreshes, Flower's thread reads."""

    def __init__(self, heartbeat_timeout: float):
        self.heartbeat_timeout = heartbeat_timeout
        self._by_id: dict[str, ClientEntry] = {}
        self._lock = threading.Lock()

    def add(self, entry: ClientEntry) -> ClientEntry | None:
        """Register (or re-register) a client; returns the entry it replaces."""
        with self._lock:
            previous = self._by_id.get(entry.client_id)
            if previous is not None and previous.incarnation == entry.incarnation:
                entry.last_sequence = previous.last_sequence  # the same process: its old heartbeats stay old
            self._by_id[entry.client_id] = entry
            return previous

    def touch(self, client_id: str, sequence: int | None = None) -> bool:
        """A sign of life; with a heartbeat's sequence number, only when newer than the last one taken
        (an older one is a replay). False when not taken."""
        with self._lock:
            entry = self._by_id.get(client_id)
            if entry is None:
                return False
            if sequence is not None:
                if sequence <= entry.last_sequence:
                    return False
                entry.last_sequence = sequence
            entry.last_seen = time.monotonic()
            return True

    def get(self, client_id: str) -> ClientEntry | None:
        with self._lock:
            return self._by_id.get(client_id)

    def by_node_id(self, node_id: int) -> ClientEntry | None:
        with self._lock:
            return next((e for e in self._by_id.values() if e.node_id == node_id), None)

    def is_alive(self, entry: ClientEntry) -> bool:
        """Quiet for `heartbeat_timeout` longer than the liveliest client, or quiet for very long.

        Judged against the fleet rather than the clock alone: when the aggregator itself is
        starved of CPU (a big round on a small machine) every heartbeat is late, and no
        client should be declared dead for that."""
        with self._lock:
            freshest = max((e.last_seen for e in self._by_id.values()), default=entry.last_seen)
        return self._alive(entry, freshest, time.monotonic())

    def _alive(self, entry: ClientEntry, freshest: float, now: float) -> bool:
        return (max(freshest - entry.last_seen, 0.0) < self.heartbeat_timeout
                and now - entry.last_seen < STARVATION_ALLOWANCE * self.heartbeat_timeout)

    def quiet_for(self, entry: ClientEntry) -> float:
        return time.monotonic() - entry.last_seen

    def alive(self) -> list[ClientEntry]:
        """Live clients, ordered by client id so that Flower's seeded sampling picks the same
        clients whatever the join order. One pass over the fleet (Flower asks often)."""
        with self._lock:
            entries = sorted(self._by_id.values(), key=lambda e: e.client_id)
        if not entries:
            return []
        freshest, now = max(e.last_seen for e in entries), time.monotonic()
        return [e for e in entries if self._alive(e, freshest, now)]

    def __len__(self) -> int:
        with self._lock:
            return len(self._by_id)
