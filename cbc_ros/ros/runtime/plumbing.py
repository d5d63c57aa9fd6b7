"""Node plumbing shared by the executables: a background batch worker, QoS profiles, wall-clock timers and
``main``."""
from __future__ import annotations

import logging
import queue
import threading

import rclpy
import rclpy.logging
from rclpy.exceptions import ParameterException
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from . import startup

#: The latest compliance estimate, kept for late joiners.
LATCHED = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: Observations, queries and answers: reliable, deep enough for a burst of queries from a planner.
RELIABLE = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)

#: The executors a node may spin in (parameter ``executor`` of the server): rclpy's SingleThreadedExecutor, or
#: ``rclpy.experimental.EventsExecutor`` (C++ event queue; measured in docs/speed_accuracy.md).
EXECUTORS = ("single", "events")

_STOP = object()
_POLL = 0.1           # s: longest wait of the spin loop before it looks at the stop flag again
_BUILD_POLL = 0.05    # s: the same while the node is built
STOP_WAIT = 0.3       # s: how long a stop waits for a worker's current batch


def wall_timer(node, period: float, callback):
    """``node.create_timer`` on the steady (wall) clock: it fires every ``period`` s also under
    ``use_sim_time:=true`` with no ``/clock`` publisher, where a timer on the node's own clock never fires.  For
    health and display (``/diagnostics``, the marker), never for simulated time."""
    return node.create_timer(period, callback, clock=Clock(clock_type=ClockType.STEADY_TIME))


class BatchWorker:
    """A thread that hands every item put since its last run to ``handle(items)``, in order.

    Callbacks put items and return at once; long work (fits, factorisations) never blocks the
    executor.  ``handle`` exceptions go to ``on_error(exc)`` and the worker keeps running.
    """

    def __init__(self, handle, on_error, name: str = "cbc_ros-worker"):
        self._handle, self._on_error = handle, on_error
        self._queue = queue.Queue()
        self._idle = threading.Condition()
        self._busy = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, item) -> None:
        """Queue ``item`` for the next batch."""
        with self._idle:
            self._busy += 1
        self._queue.put(item)

    def _run(self):
        while True:
            items = [self._queue.get()]
            while True:
                try:
                    items.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            stop = any(i is _STOP for i in items)
            items = [i for i in items if i is not _STOP]
            try:
                if items:
                    self._handle(items)
            except Exception as exc:  # noqa: BLE001  (reported, worker stays alive)
                self._on_error(exc)
            with self._idle:
                self._busy -= len(items)
                self._idle.notify_all()
            if stop:
                return

    def waiting(self) -> bool:
        """Whether items wait for the next batch (a batch running now does not count)."""
        return not self._queue.empty()

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until every queued item is handled (for tests and scripts, never from a callback)."""
        with self._idle:
            return self._idle.wait_for(lambda: self._busy == 0, timeout)

    def stop(self, timeout: float = STOP_WAIT) -> None:
        """End the thread after its current batch, waiting at most ``timeout`` s (a daemon: a longer batch
        is abandoned with the process)."""
        self._queue.put(_STOP)
        self._thread.join(timeout)


class _ToRclpy(logging.Handler):
    """The core's warnings and errors (``logging.getLogger(__name__)`` under ``cbc_ros``) in the node's log, as
    ``[WARN] [<node>]: ...`` lines instead of Python's bare last-resort stderr line."""

    def __init__(self, name: str):
        super().__init__(logging.WARNING)
        self._log = rclpy.logging.get_logger(name)

    def emit(self, record) -> None:
        text = f"{record.name}: {record.getMessage()}"
        (self._log.error if record.levelno >= logging.ERROR else self._log.warning)(text)


def make_executor(name: str = "single", context=None):
    """A new executor of kind ``name`` (one of :data:`EXECUTORS`)."""
    if name == "events":
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if name != "single":
        raise ValueError(f"executor must be one of {EXECUTORS}, got {name!r}")
    return SingleThreadedExecutor(context=context)


def _build(node_class):
    """``node_class()`` on a thread, the main thread polling for a stop (a model build takes seconds and sits in
    numpy/scipy calls that a signal handler cannot interrupt).  Returns the node, or None after a stop request
    (the half-built node is abandoned)."""
    result = {}

    def target():
        try:
            result["node"] = node_class()
        except BaseException as exc:  # noqa: BLE001  (re-raised on the main thread)
            result["error"] = exc
    thread = threading.Thread(target=target, name=f"{node_class.NAME}-start-up", daemon=True)
    thread.start()
    while thread.is_alive():
        if startup.stop_requested():
            return None
        thread.join(_BUILD_POLL)
    if "error" in result:
        raise result["error"]
    return result["node"]


def run(node_class, args=None) -> int:
    """Init rclpy, build and spin ``node_class()`` until SIGINT/SIGTERM or shutdown, then clean up.

    Returns the exit code: 0 after a signal or shutdown, 2 when the node cannot start (bad parameters:
    a wrong type, out of range, an unknown choice; a missing mesh: one fatal log line with the reason,
    no traceback).  SIGINT and SIGTERM set :func:`.startup.stop_requested` (rclpy's own handlers are
    off, see :mod:`.startup`), which is polled every ``_BUILD_POLL`` s while the node is built (on a thread:
    a stop then abandons the build and the process ends at once) and every ``_POLL`` s while it spins; before
    ``rclpy.init`` a signal is handled by :mod:`.startup` (exit 0).  A worker still busy ``STOP_WAIT`` s after
    the stop (a fit, a model build) is abandoned: the process then ends without the interpreter's
    finalisation.  The state file is written atomically, so abandoning a save loses that save only.
    The core's warnings (e.g. unused mesh nodes dropped) are logged as the node's own (:class:`_ToRclpy`).
    """
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    startup.release()
    logging.getLogger("cbc_ros").addHandler(_ToRclpy(node_class.NAME))
    node, code, executor = None, 0, None
    try:
        node = _build(node_class)
        if node is None:
            rclpy.try_shutdown()
            startup.exit_now(0)
        executor = make_executor(getattr(node, "executor_name", "single"))   # the node's parameter, if it has one
        executor.add_node(node)
        while rclpy.ok() and not startup.stop_requested():
            executor.spin_once(timeout_sec=_POLL)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, OSError, RuntimeError, ParameterException) as exc:
        rclpy.logging.get_logger(node_class.NAME).fatal(f"cannot start: {type(exc).__name__}: {exc}")
        code = 2
    finally:
        if node is not None:
            node.destroy_node()
        if executor is not None:
            executor.shutdown()
        rclpy.try_shutdown()
    if any(t.is_alive() for t in threading.enumerate() if t is not threading.main_thread()):
        startup.exit_now(code)                   # an abandoned worker: do not finalise under it
    return code
