"""SIGINT and SIGTERM for the executables: the first thing each ``main`` calls; standard library only.

Importing numpy, scipy and rclpy takes about half a second, and a SIGTERM meanwhile would kill the
process with code 143.  :func:`guard` installs a handler that ends the process with code 0
(``SystemExit(0)``, so nothing is left half done: nothing has started yet).  :func:`release`, called
right after ``rclpy.init``, replaces it: from then on SIGINT and SIGTERM only set a flag,
:func:`stop_requested`, which the spin loop of :func:`cbc_ros.ros.runtime.run` polls.  rclpy's own
handlers are not used: with them, about one SIGTERM in eight (measured: 1 of 8 runs of the process
test, on an idle machine) left the server blocked in ``rclpy.spin`` with its context never shut down.
"""
from __future__ import annotations

import os
import signal

# Dense fits in the nodes are a few hundred DOFs; on shared cores (a robot's computer, a 2-core CI box)
# spinning OpenBLAS threads made one 700 x 700 Cholesky take 1-2 s instead of 15 ms.  A user's own
# setting of these variables wins.
_BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

_state = {"armed": False, "stop": False}


def _on_sigterm(signum, frame):
    if _state["armed"]:
        raise SystemExit(0)


def _on_stop(signum, frame):
    _state["stop"] = True


def guard() -> None:
    """Exit 0 on SIGTERM until :func:`release`, and one BLAS thread unless the environment says otherwise
    (call before the slow imports: BLAS reads its variables when numpy is first imported)."""
    for var in _BLAS_THREADS:
        os.environ.setdefault(var, "1")
    _state["armed"] = True
    signal.signal(signal.SIGTERM, _on_sigterm)


def release() -> None:
    """After ``rclpy.init``: SIGINT and SIGTERM request a stop (:func:`stop_requested`) instead."""
    _state["armed"] = False
    signal.signal(signal.SIGINT, _on_stop)
    signal.signal(signal.SIGTERM, _on_stop)


def stop_requested() -> bool:
    """True once SIGINT or SIGTERM arrived after :func:`release`."""
    return _state["stop"]
