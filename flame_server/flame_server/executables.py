"""The package's executables (setup.py's console scripts): light to import, so that a stop during
a node's start-up is quiet (flame_transport.executable)."""

from flame_transport.executable import start


def aggregator() -> int:
    return start("flame_server.aggregator")
