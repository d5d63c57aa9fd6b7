"""SIGINT and SIGTERM for the executables: the first thing each ``main`` calls; standard library only.

Importing numpy, scipy and rclpy takes about half a second; a signal meanwhile must not print a
``KeyboardInterrupt`` traceback or end with 130/143.  :func:`guard` installs a handler for both that ends
the process at once with code 0 (:func:`exit_now`: nothing has started yet, nothing is left half done).
:func:`release`, called right after ``rclpy.init``, replaces it: from then on SIGINT and SIGTERM only set
a flag, :func:`stop_requested`, which :func:`cbc_ros.ros.runtime.plumbing.run` polls (every 0.05 s while the node is
built on a thread, every 0.1 s while it spins).  rclpy's own handlers are not used: with them, about one
SIGTERM in eight (measured: 1 of 8 runs of the process test, on an idle machine) left the server blocked
in ``rclpy.spin`` with its context never shut down.

The installed executables (``bin/<node>``, shell scripts) start ``python3 -S`` whose first line blocks
SIGINT and SIGTERM and only then runs ``site``; :func:`guard` unblocks them, so one that came meanwhile is
delivered to its handler and ends the process with 0.  A console script ran ``site`` (the ROS wheels'
bootstrapper imports pathlib) and ``importlib.metadata`` first, about 100 ms in which a SIGINT printed a
``KeyboardInterrupt`` traceback.  Before the first line (the interpreter's own start, 20-30 ms here) the
kernel's default stands: the process ends by the signal (-2, -15) without a word.
"""
from __future__ import annotations

import os
import signal
import sys

# Dense fits in the nodes are a few hundred DOFs; on shared cores (a robot's computer, a 2-core CI box)
# spinning OpenBLAS threads made one 700 x 700 Cholesky take 1-2 s instead of 15 ms.  A user's own
# setting of these variables wins.
_BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

_STOP = {signal.SIGINT, signal.SIGTERM}
_state = {"armed": False, "stop": False}


def exit_now(code: int = 0) -> None:
    """Flush stdout/stderr (errors ignored) and end the process with ``code`` without the interpreter's
    finalisation (which would wait for, or trip over, threads still in numpy, and print "Exception ignored"
    when a stream cannot be flushed)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001  (a closed or broken stream: nothing more to say)
            pass
    os._exit(code)


def _on_early(signum, frame):
    if _state["armed"]:
        exit_now(0)


def _on_stop(signum, frame):
    _state["stop"] = True


def guard() -> None:
    """Exit 0 on SIGINT or SIGTERM until :func:`release`, and one BLAS thread unless the environment says otherwise
    (call before the slow imports: BLAS reads its variables when numpy is first imported)."""
    for var in _BLAS_THREADS:
        os.environ.setdefault(var, "1")
    _state["armed"] = True
    signal.signal(signal.SIGTERM, _on_early)
    signal.signal(signal.SIGINT, _on_early)
    if hasattr(signal, "pthread_sigmask"):   # the executables in bin/ hold both from their first line
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP)


def release() -> None:
    """After ``rclpy.init``: SIGINT and SIGTERM request a stop (:func:`stop_requested`) instead."""
    _state["armed"] = False
    signal.signal(signal.SIGINT, _on_stop)
    signal.signal(signal.SIGTERM, _on_stop)


def stop_requested() -> bool:
    """True once SIGINT or SIGTERM arrived after :func:`release`."""
    return _state["stop"]
