"""Bounded Gauss-Newton for small nonlinear least-squares problems: ``min |r(x)|^2, lower <= x <= upper``.

Each step solves the linearised problem with Levenberg-Marquardt damping, ``min |J s + r|^2 + mu |D s|^2``
(D: the Jacobian's column norms), subject to the bounds exactly (bounded-variable least squares), so
the active bounds are found in one step rather than by projection; a step is taken when it lowers the
loss, else mu grows.  Used by the padding fit (:mod:`cbc_ros.core.cbc.padding_fit`) on a few dozen moduli.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.optimize as so

log = logging.getLogger(__name__)


def bounded_gauss_newton(evaluate, x, lower, upper, rtol: float, max_iter: int, offset: float = 0.0):
    """Minimise ``|r|^2`` from ``x``; ``evaluate(x, jacobian)`` returns ``(r, J or None)``.

    Stops when a step lowers ``|r|^2 + offset`` by less than ``rtol`` of it, moves x by less than 1e-9 of
    its size, or no damping gives descent (a minimum); returns ``(x, iterations, converged)``, converged
    false only when ``max_iter`` steps were taken.
    """
    r, J = evaluate(x, True)
    f, mu = float(r @ r), 1e-3
    for it in range(1, max_iter + 1):
        D = np.sqrt(np.maximum(np.einsum("ij,ij->j", J, J), 1e-300))
        while True:
            A = np.vstack([J, np.sqrt(mu) * np.diag(D)])
            b = np.concatenate([-r, np.zeros(len(x))])
            step = so.lsq_linear(A, b, bounds=(lower - x, upper - x), method="bvls").x
            trial = np.clip(x + step, lower, upper)
            r_new, _ = evaluate(trial, False)
            f_new = float(r_new @ r_new)
            if f_new <= f or mu > 1e12:
                break
            mu *= 8.0
        if f_new > f:
            return x, it, True                       # no descent left at any damping: a minimum
        small = f - f_new <= rtol * max(f + offset, 1e-300) or \
            np.linalg.norm(trial - x) <= 1e-9 * np.linalg.norm(trial)
        x, mu = trial, max(mu / 4.0, 1e-12)
        log.debug("gauss-newton %d: loss %.12g", it, f_new + offset)
        if small:
            return x, it, True
        r, J = evaluate(x, True)
        f = float(r @ r)
    return x, max_iter, False
