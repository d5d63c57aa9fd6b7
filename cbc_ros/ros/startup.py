"""SIGTERM during start-up: the first thing each executable's ``main`` calls; standard library only.

Importing numpy, scipy and rclpy takes about half a second, and until ``rclpy.init`` installs its
own handlers a SIGTERM would kill the process with code 143.  :func:`guard` installs a handler that
ends the process with code 0 (``SystemExit(0)``, so nothing is left half done: nothing has started
yet).  :func:`release`, called right after ``rclpy.init``, makes it a no-op: from then on rclpy's
handler shuts the context down and calls this one afterwards, which must not raise then.
"""
from __future__ import annotations

import os
import signal

# Dense fits in the nodes are a few hundred DOFs; on shared cores (a robot's computer, a 2-core CI box)
# spinning OpenBLAS threads made one 700 x 700 Cholesky take 1-2 s instead of 15 ms.  A user's own
# setting of these variables wins.
_BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

_state = {"armed": False}


def _on_sigterm(signum, frame):
    if _state["armed"]:
        raise SystemExit(0)


def guard() -> None:
    """Exit 0 on SIGTERM until :func:`release`, and one BLAS thread unless the environment says otherwise
    (call before the slow imports: BLAS reads its variables when numpy is first imported)."""
    for var in _BLAS_THREADS:
        os.environ.setdefault(var, "1")
    _state["armed"] = True
    signal.signal(signal.SIGTERM, _on_sigterm)


def release() -> None:
    """rclpy handles SIGTERM now; the guard stays installed (rclpy chains to it) but does nothing."""
    _state["armed"] = False
