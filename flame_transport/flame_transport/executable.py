"""A node executable's first lines: glibc's heap in huge pages (`memory.restart_with_huge_pages`), and
a stop that arrives before the node serves ends it quietly.

Importing a node's module takes seconds (torch, MuJoCo, rclpy). Python's default SIGINT handler
would end those seconds in a KeyboardInterrupt traceback, and SIGTERM in a kill by signal; a node
stopped that early has started nothing, so either signal ends the process at once with exit 0, as a
stop does once it serves (node_runner). `run_node` puts its own handlers in place once rclpy is up.
This module is light on purpose: it must be imported before the heavy ones.
"""

from __future__ import annotations

import importlib
import os
import signal

from .memory import restart_with_huge_pages

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _exit_quietly(_signum, _frame):
    os._exit(0)  # nothing started yet: no clean-up to run, and none of the half-imported modules' to trust


def start(module: str) -> int:
    """Import `module` with a stop meaning a quiet exit, then run its `main()`."""
    restart_with_huge_pages()  # before the imports, which would otherwise run twice
    for signum in STOP_SIGNALS:
        signal.signal(signum, _exit_quietly)
    return importlib.import_module(module).main()
