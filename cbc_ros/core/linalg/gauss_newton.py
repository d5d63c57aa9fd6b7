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
        while True:
            _, trial = damped_step(J, r, x, lower, upper, mu)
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


def damped_step(J, r, x, lower, upper, mu: float):
    """``(A, x + s)``: the bounded Levenberg-Marquardt step ``min |J s + r|^2 + mu |D s|^2`` within the bounds
    (D the Jacobian's column norms), by bounded-variable least squares on the stacked system A."""
    D = np.sqrt(np.maximum(np.einsum("ij,ij->j", J, J), 1e-300))
    A = np.vstack([J, np.sqrt(mu) * np.diag(D)])
    b = np.concatenate([-r, np.zeros(len(x))])
    return A, np.clip(x + so.lsq_linear(A, b, bounds=(lower - x, upper - x), method="bvls").x, lower, upper)


def geodesic_gauss_newton(evaluate, x, lower, upper, rtol: float, max_iter: int, offset: float = 0.0,
                          atol: float = 0.0, give_up=None, geodesic_below: float = np.inf):
    """:func:`bounded_gauss_newton` for curved valleys: once ``|r|^2 + offset <= geodesic_below`` each step
    ``v`` gets the geodesic acceleration of Transtrum and Sethna, ``a = -(J^T J + mu D^2)^-1 J^T r_vv`` with the
    second directional derivative ``r_vv`` from one extra residual at ``x + h v`` (h = 0.1), kept when
    ``2 |a| <= 0.75 |v|`` and the loss at ``x + v + a / 2`` is lower than at ``x + v``.

    Stops when a step lowers the loss by less than ``max(rtol (loss + offset), atol)`` or no damping gives
    descent; ``give_up(iteration, loss, previous loss)`` true ends the run early (a run that cannot reach
    what it is for).  Returns ``(x, iterations, converged)``; iterations count Jacobians.
    """
    r, J = evaluate(x, True)
    f, mu = float(r @ r), 1e-3
    for it in range(1, max_iter + 1):
        while True:
            A, trial = damped_step(J, r, x, lower, upper, mu)
            f_new = float(np.sum(evaluate(trial, False)[0] ** 2))
            if f + offset <= geodesic_below:
                trial, f_new = _accelerated(evaluate, x, r, J, A, trial, f_new, lower, upper)
            if f_new <= f or mu > 1e12:
                break
            mu *= 4.0
        if f_new > f:
            return x, it, True                       # no descent left at any damping: a minimum
        f_prev, moved = f, np.linalg.norm(trial - x) <= 1e-9 * np.linalg.norm(trial)
        x, f, mu = trial, f_new, max(mu / 4.0, 1e-12)
        log.debug("geodesic gauss-newton %d: loss %.12g", it, f + offset)
        if give_up is not None and give_up(it, f + offset, f_prev + offset):
            return x, it, True
        if f_prev - f <= max(rtol * max(f + offset, 1e-300), atol) or moved:
            return x, it, True
        r, J = evaluate(x, True)
        f = float(r @ r)
    return x, max_iter, False


def _accelerated(evaluate, x, r, J, A, trial, f_trial, lower, upper, h: float = 0.1):
    """The step ``v = trial - x`` with its geodesic acceleration, if that is small and lowers the loss."""
    v = trial - x
    rh, _ = evaluate(np.clip(x + h * v, lower, upper), False)
    rvv = (2.0 / h) * ((rh - r) / h - J @ v)
    acc = np.linalg.lstsq(A, np.concatenate([-rvv, np.zeros(len(x))]), rcond=None)[0]
    if 2.0 * np.linalg.norm(acc) > 0.75 * np.linalg.norm(v):
        return trial, f_trial
    accelerated = np.clip(x + v + 0.5 * acc, lower, upper)
    f_acc = float(np.sum(evaluate(accelerated, False)[0] ** 2))
    return (accelerated, f_acc) if f_acc < f_trial else (trial, f_trial)
