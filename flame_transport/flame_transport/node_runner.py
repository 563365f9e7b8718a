"""How FLAME's nodes start and stop: one place for `main()`'s plumbing.

Bad parameters and unparsable `--ros-args` end the process at start-up with exit code 2
and a message naming the problem, before the node talks to anyone.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.node import Node

EXIT_BAD_PARAMETER = 2
EXIT_INTERRUPTED = 130


class StartupError(ValueError):
    """A bad node parameter, reported at start-up: raised while the node is built, or by its main
    thread before it does any work (a hosted ServerApp checking its run config)."""


def run_node(name: str, factory: Callable[[], Node], main_thread: Callable[[Node], None] | None = None,
             threads: int = 4) -> int:
    """Build the node and spin it on a multi-threaded executor until shutdown.

    With `main_thread`, the executor spins in the background while `main_thread(node)` runs
    (the aggregator's federation); the process ends when it returns. `threads=1` runs every
    callback on the thread that built the node (needed where a GL context is bound to it).
    """
    try:
        rclpy.init(args=sys.argv)
    except RCLError as err:
        print(f"{name}: bad --ros-args: {err}", file=sys.stderr)
        return EXIT_BAD_PARAMETER
    try:
        node = factory()
    except (StartupError, InvalidParameterTypeException) as err:
        rclpy.logging.get_logger(name).fatal(f"bad parameter: {err}")
        rclpy.try_shutdown()
        return EXIT_BAD_PARAMETER
    executor = SingleThreadedExecutor() if threads == 1 else MultiThreadedExecutor(num_threads=threads)
    executor.add_node(node)
    try:
        if main_thread is None:
            executor.spin()
        else:
            threading.Thread(target=executor.spin, daemon=True).start()
            main_thread(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        return EXIT_INTERRUPTED if main_thread else 0
    except StartupError as err:
        node.get_logger().fatal(f"bad parameter: {err}")
        return EXIT_BAD_PARAMETER
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
