"""How FLAME's nodes start, serve and stop: one place for `main()`'s plumbing.

- Fast DDS shared-memory files left in /dev/shm by dead processes are removed before the node's
  participant starts, the ports of dead ones that live writers still push into are kept from it,
  and its own segment is the size FLAME_DDS_SEGMENT_MB asks for where set
  (flame_transport.dds_shared_memory).
- `-h`/`--help` (outside `--ros-args`) prints the node's parameters, from the same declarations the
  node makes, and exits 0 before anything of ROS starts (flame_transport.node_help).
- Bad parameters and unparsable or unknown `--ros-args` end the process at start-up with exit code 2
  and one message naming the problem.
- An exception that escapes a callback is logged with its traceback and the node goes on
  serving: one bad message or peer must not stop a node while its process lives.
- SIGINT and SIGTERM stop the node in any state, a main thread that is waiting included, and the
  process exits 0, as a ROS node does on Ctrl-C. One whose main thread had not finished its job
  (the aggregator's run, a recording) says so in its log; what it leaves is safe to start again on
  (the aggregator resumes its run folder, a recording's half-written bag is never trained on).
  An exception in the main thread ends the process with exit 1, and so does a process not ended
  25 s after it began to shut down (its threads' stacks printed first). SIGUSR1 prints every thread's stack.
  An event-driven node (EventsExecutor) stops between two callbacks, within the 0.2 s its executor
  waits at most.
"""

from __future__ import annotations

import errno
import faulthandler
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping, Sequence

import rclpy
from rclpy._rclpy_pybind11 import RCLError, UnknownROSArgsError
from rclpy.exceptions import InvalidHandle, InvalidParameterTypeException
from rclpy.executors import Executor, ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.node import Node

from .dds_shared_memory import (
    SEGMENT_ENV,
    PortRecordError,
    SegmentSizeError,
    apply_segment_size,
    clean_before_start,
    forget_own_ports,
    record_own_ports,
)
from .memory import keep_large_buffers
from .node_help import help_text, wants_help

EXIT_FAILED = 1
EXIT_BAD_PARAMETER = 2
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
SPINNER_STOP_S = 5.0  # how long a stopping node waits for its spinning thread
CLEANUP_LIMIT_S = 25.0  # a node not ended this long after it began to shut down is stuck: it exits 1
ERROR_LOG_PERIOD_S = 1.0  # the same failing callback is logged at most this often


class StartupError(ValueError):
    """A bad node parameter, reported at start-up: raised while the node is built, or by its main
    thread before it does any work (a hosted ServerApp checking its run config)."""


class _Stopped(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived; raised in the main thread wherever it waits."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


_signalled: list[int] = []  # the stop signals received, kept even where their exception was swallowed
# Set while the main thread spins rclpy's EventsExecutor: its C++ callback wrapper logs any exception
# (our stop included) as a FATAL "Exception in callback" before passing it on, so there the handler
# only records the signal and spin_serving stops after the callback under way has finished.
_stop_between_callbacks = threading.Event()


def _raise_stopped(signum, _frame):
    # Remembered first: a signal landing while pybind11 converts a call argument (rclpy taking a
    # message) has its exception turned into a RuntimeError, and the stop would be lost.
    _signalled.append(signum)
    if not _stop_between_callbacks.is_set():
        raise _Stopped(signum)


def spin_serving(executor: Executor, node: Node, stopping: threading.Event) -> None:
    """Spin until shutdown; an exception escaping a callback is logged and serving goes on."""
    last_logged: dict[str, float] = {}
    on_main_thread = threading.current_thread() is threading.main_thread()
    while executor.context.ok() and not stopping.is_set():
        if _signalled and on_main_thread:  # signal handlers run on the main thread only
            raise _Stopped(_signalled[0])
        try:
            executor.spin_once(timeout_sec=0.2)
        except (KeyboardInterrupt, ExternalShutdownException):
            raise
        except Exception as err:  # noqa: BLE001 - nothing a peer sends may stop the node
            if _signalled and on_main_thread:
                continue  # the stop signal's own exception, disguised: stop, do not report a failure
            key = f"{type(err).__name__}: {err}"[:200]
            now = time.monotonic()
            if now - last_logged.get(key, -ERROR_LOG_PERIOD_S) >= ERROR_LOG_PERIOD_S:
                last_logged[key] = now
                node.get_logger().error("a callback failed; the node goes on serving:\n"
                                        + traceback.format_exc(limit=8)[-4000:])


class BackgroundSpinner:
    """`node` spun on a thread of its own, for code whose main thread waits on what the node receives
    (a driver check, a policy driving a robot over ROS). `close()` ends the thread's loop and joins it
    before the executor and the node go: destroyed under a waiting executor, they can abort the process
    at exit ("terminate called without an active exception"). `event_driven` spins rclpy's EventsExecutor,
    whose cost per message does not grow with the node's entities (it takes no guard conditions)."""

    def __init__(self, node: Node, name: str | None = None, event_driven: bool = False):
        self.node = node
        self.executor = (EventsExecutor(context=node.context) if event_driven
                         else SingleThreadedExecutor(context=node.context))
        self.executor.add_node(node)
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=spin_serving, args=(self.executor, node, self._stopping), daemon=True,
                                        name=name)
        self._thread.start()

    def stop(self) -> None:
        """End the spinning: no callback of the node runs after this (its entities may then go)."""
        self._stopping.set()
        self._thread.join(timeout=SPINNER_STOP_S)
        self.executor.shutdown()

    def close(self) -> None:
        self.stop()
        self.node.destroy_node()


class ServingExecutor(MultiThreadedExecutor):
    """rclpy's multi-threaded executor, with a shutdown that lets the callbacks already handed to its
    threads finish first and takes their outcomes. rclpy's (Jazzy) does neither: a callback still
    running when the executor's guard condition or the node is destroyed fails with InvalidHandle
    ("destruction was requested") and, its task never looked at, is printed at exit as "The following
    exception was never retrieved"."""

    def __init__(self, node: Node, num_threads: int):
        super().__init__(num_threads=num_threads)
        self._node = node

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        handed_out = list(self._futures)  # rclpy's list of the tasks its threads were given
        deadline = time.monotonic() + SPINNER_STOP_S
        while not all(task.done() for task in handed_out) and time.monotonic() < deadline:
            time.sleep(0.01)
        for task in handed_out:
            error = task.exception() if task.done() else None  # taken: never "never retrieved"
            if error is not None and not isinstance(error, InvalidHandle):  # InvalidHandle: the stop itself
                self._node.get_logger().error(f"a callback failed while the node stopped: {error!r}")
        return super().shutdown(timeout_sec)


def _log_stopping(node: Node, why, had_a_job: bool) -> None:
    node.get_logger().info(f"{why}: stopping" + (" before its job finished" if had_a_job else ""))


def run_node(name: str, factory: Callable[[], Node], main_thread: Callable[[Node], None] | None = None,
             threads: int | Callable[[Node], int] = 4, *,
             parameters: Sequence | Mapping[str, Sequence], summary: str = "", event_driven: bool = False) -> int:
    """Build the node and spin it on a multi-threaded executor until shutdown.

    With `main_thread`, the executor spins in the background while `main_thread(node)` runs
    (the aggregator's ServerApp); the process ends when it returns. `threads=1` runs every
    callback on the thread that built the node (needed where a GL context is bound to it);
    `threads` may be a function of the built node (a fleet host wants one per robot).
    `parameters` are the ParameterSpecs the node declares (or titled sections of them), and `summary`
    says what it does: both are what `-h`/`--help` prints. `event_driven` (with `threads=1`) spins
    rclpy's EventsExecutor instead, for nodes whose work is many small messages.
    """
    if wants_help(sys.argv):
        print(help_text(name, summary, parameters))
        return 0
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 <pid>`: where is every thread?
    keep_large_buffers()  # before rclpy's and the executor's threads: models are tens of MB a message
    # What killed nodes left in /dev/shm, and the ports of theirs that live writers still push into.
    cleaned, avoided = clean_before_start()
    try:
        sized = apply_segment_size()
    except SegmentSizeError as err:
        print(f"{name}: {err}", file=sys.stderr)
        return EXIT_BAD_PARAMETER
    try:
        rclpy.init(args=sys.argv)
    except RCLError as err:
        print(f"{name}: bad --ros-args: {err}", file=sys.stderr)
        return EXIT_BAD_PARAMETER
    except UnknownROSArgsError as err:  # its text is the list of them
        print(f"{name}: unknown --ros-args {err} (ROS arguments only there; for this node's parameters: "
              f"{name} --help)", file=sys.stderr)
        return EXIT_BAD_PARAMETER
    if cleaned.removed:
        rclpy.logging.get_logger(name).info(f"removed {cleaned.removed} Fast DDS shared-memory file(s) of dead "
                                            f"processes ({cleaned.freed_bytes / 1e6:.0f} MB)")
    if avoided:
        # Fast DDS tries them in turn and logs an error for each it cannot lock: say here that this is meant.
        rclpy.logging.get_logger(name).info(f"keeping off {len(avoided)} Fast DDS port(s) of dead processes that "
                                            f"live peers may still write to: {', '.join(avoided)} (Fast DDS "
                                            "reports 'Failed init_port … open_and_lock_file failed' for those it "
                                            "tries; it takes the next free one)")
    if sized is None and os.environ.get(SEGMENT_ENV, "").strip():
        own = os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"]
        rclpy.logging.get_logger(name).warning(f"{SEGMENT_ENV} not applied: FASTRTPS_DEFAULT_PROFILES_FILE is "
                                               f"a profile of your own ({own})")
    # rclpy's own handlers shut the context down but leave a waiting main thread waiting.
    for signum in STOP_SIGNALS:
        signal.signal(signum, _raise_stopped)
    try:
        node = factory()
    except (StartupError, InvalidParameterTypeException) as err:
        rclpy.logging.get_logger(name).fatal(f"bad parameter: {err}")
        rclpy.try_shutdown()
        return EXIT_BAD_PARAMETER
    except _Stopped:
        rclpy.try_shutdown()
        return 0
    except Exception:
        if not _signalled:
            raise
        # The stop's exception, disguised: raised inside a ctypes call (the sim node's EGL set-up), it comes out
        # as ctypes.ArgumentError.
        rclpy.try_shutdown()
        return 0
    try:
        record_own_ports()  # should we be killed, the next nodes to start keep off these ports a while
    except PortRecordError as err:
        node.get_logger().warning(str(err))
    if callable(threads):
        threads = threads(node)
    # rclpy's Python executors rebuild the wait set of every entity of the node (its parameter services
    # too) at each wake-up, and a lockstep step (sim node, demo recorder) wakes them several times: the
    # EventsExecutor (C++, rclpy.experimental since Jazzy) recorded the same demonstrations with 17 %
    # less CPU. Exceptions escaping a callback still come out of spin_once, to spin_serving.
    if event_driven and threads != 1:
        raise ValueError("an event-driven node runs its callbacks on one thread (threads=1)")
    executor = (EventsExecutor() if event_driven else SingleThreadedExecutor() if threads == 1
                else ServingExecutor(node, num_threads=threads))
    executor.add_node(node)
    stopping = threading.Event()
    spinner = None
    try:
        if main_thread is None:
            if event_driven:  # its callbacks run on this thread, where the signal handler does
                _stop_between_callbacks.set()
            spin_serving(executor, node, stopping)
        else:
            spinner = threading.Thread(target=spin_serving, args=(executor, node, stopping), daemon=True)
            spinner.start()
            main_thread(node)
    except (_Stopped, KeyboardInterrupt, ExternalShutdownException) as stopped:
        _log_stopping(node, stopped if isinstance(stopped, _Stopped) else "shutdown", main_thread is not None)
        return 0
    except StartupError as err:
        node.get_logger().fatal(f"bad parameter: {err}")
        return EXIT_BAD_PARAMETER
    except Exception as err:  # noqa: BLE001 - the main thread's job failed: say so, exit non-zero
        if _signalled:  # a stop signal whose exception came out disguised
            _log_stopping(node, signal.Signals(_signalled[0]).name, main_thread is not None)
            return 0
        if isinstance(err, OSError) and err.errno == errno.ENOSPC:  # one line: where, not how
            where = f": {err.filename}" if err.filename else ""
            node.get_logger().fatal(f"{name} failed: {err.strerror}{where}")
            return EXIT_FAILED
        node.get_logger().fatal(f"{name} failed: {type(err).__name__}: {err}\n{traceback.format_exc(limit=12)}")
        return EXIT_FAILED
    finally:
        for signum in STOP_SIGNALS:  # already stopping: a signal now must not cut the clean-up short
            signal.signal(signum, signal.SIG_IGN)
        watchdog = threading.Timer(CLEANUP_LIMIT_S, _cleanup_hung, args=(name,))
        watchdog.daemon = True
        watchdog.start()
        _stop_between_callbacks.clear()
        stopping.set()
        if spinner is not None:  # out of its wait first: a node destroyed under a waiting executor can abort
            spinner.join(timeout=SPINNER_STOP_S)
        # rclpy's executor shutdown does not wait for callbacks still running on its threads: a node
        # with such work (a robot executing an instruction) ends it before its entities are destroyed.
        prepare = getattr(node, "prepare_shutdown", None)
        if prepare is not None:
            prepare()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        forget_own_ports()  # our participant said goodbye: peers send no more to our ports
        # Not cancelled: the interpreter's exit joins rclpy's executor threads (concurrent.futures), and
        # a callback still stuck in one would hold the process for ever.
    return 0


def _cleanup_hung(name: str) -> None:
    """A stopping node whose clean-up or exit hangs would never end: say where every thread is, and end it."""
    print(f"[{name}] still not ended {CLEANUP_LIMIT_S:g} s after it began to shut down; exiting {EXIT_FAILED}. "
          "Its threads:", file=sys.stderr, flush=True)
    faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
    os._exit(EXIT_FAILED)
