"""How well a fitted padding model explains the observations, predicts unseen ones, and pins its force answers.

:func:`fit_quality` reports, for an estimate of :class:`~.series_fit.SeriesPaddingEstimator`:

- ``rel_residual``: sqrt of the normalised loss, ``|model - observed| / |observed|`` (weighted);
  ``rel_residual_excess`` the part that noise does not explain: with sigma on every observation the loss less
  the chi^2 that noise alone leaves, ``(informative components - parameters) / yy``; without sigma all of it.
  ``model_off``: the excess above :data:`MODEL_OFF` (the model class cannot explain the data).
- ``lopo``: per probe, the fit refitted without that probe's observations (warm start at the optimum, the same
  model) predicts them: ``sqrt(their loss / their yy)``; ``lopo_mean``.  It ranks models as their errors on
  unseen palpations do.
- ``force_spread``: unit forces along the frame axes at each observed probe node; the 1-sigma spread of the
  predicted field (RMS nodal standard deviation / largest nodal displacement) under the parameter
  covariance ``s^2 (J^T J + s^2 P^-1)^-1`` (J the fit's Jacobian at the optimum, ``s^2 = max(loss,
  RESOLUTION^2) / n`` the residual variance per informative component, floored so that models explaining
  the data to within :data:`RESOLUTION` (1 %) count as indistinguishable: a perfect noise-free fit whose
  force answers the palpations do not determine is flagged too; P a weak prior: moduli +-100 %, base
  log-parameters +-1).
  ``weak_force``: the largest spread above :data:`WEAK_FORCE` (the data do not determine force answers).

Cost: one Jacobian, one ROI factorisation and one batched solve (3 d columns per probe), plus one warm-started
refit per probe for LOPO; it is not part of :meth:`estimate` (the nodes run it after publishing the estimate).
"""
from __future__ import annotations

import time

import numpy as np

from ..linalg.gauss_newton import bounded_gauss_newton
from .roi import RoiSolver

MODEL_OFF = 0.1      # excess relative residual above which the model is said not to explain the data
WEAK_FORCE = 0.05    # relative 1-sigma spread of force answers above which they are said weakly determined
RESOLUTION = 0.01    # relative residual below which two models are not told apart (the covariance's floor)


def fit_quality(est, comp, lopo: bool = True) -> dict:
    """The report of the module docstring for ``comp``, the last estimate of ``est``."""
    t0 = time.perf_counter()
    est._with_base, est._last = comp.meta.get("selected") == "series", None
    x = est.x
    r, J = est._evaluate(x, True)
    loss = float(r @ r) + est._offset
    groups = list(est._stats.groups.values())
    n_inf = sum(g.count * g.rows.size * est.roi.dim for g in groups)
    noise = (n_inf - x.size) / est._norm if groups and all(g.sigma is not None for g in groups) else 0.0
    out = {"rel_residual": float(np.sqrt(max(loss, 0.0))), "rel_residual_excess": float(np.sqrt(max(loss - noise, 0.0)))}
    out["model_off"] = bool(out["rel_residual_excess"] > MODEL_OFF)
    spread = _force_spread(est, comp, x, J, max(loss, RESOLUTION ** 2) / max(n_inf, 1))
    out.update(force_spread=spread.tolist(), force_spread_max=float(spread.max(initial=0.0)),
               weak_force=bool(spread.max(initial=0.0) > WEAK_FORCE))
    if lopo:
        preds = _leave_one_probe_out(est, x)
        out.update(lopo=preds, lopo_mean=float(np.mean(preds)) if preds else None)
    est._last = None
    out["quality_s"] = time.perf_counter() - t0
    return out


def _force_spread(est, comp, x, J, s2: float) -> np.ndarray:
    """Per unit force at an observed probe node: the 1-sigma spread of the predicted field (module docstring)."""
    k = len(est._mats)
    theta = x[:k]
    prior = np.concatenate([(theta + 0.01 * theta.mean()) ** 2, np.ones(x.size - k)])
    H = J.T @ J + np.diag(s2 / prior)
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    Lc = V * np.sqrt(s2 / np.maximum(w, 1e-300))                     # covariance = Lc Lc^T
    roi, d = est.roi, est.roi.dim
    nodes = sorted({int(n) for key in est._stats.by_probe() for n in key})
    n = roi.mesh.n_nodes
    F = np.zeros((len(nodes) * d, n, d))
    frame = est._frame
    for i, node in enumerate(nodes):
        F[i * d:(i + 1) * d, node] = frame.T
    solver = RoiSolver(roi, comp)
    U = solver.solve(forces=F)                                         # (q, n, d)
    P = est._P
    _, N, L = est._model(x)
    dCY = est._dC_times(np.asarray(P @ U.reshape(len(F), -1).T), N, L)  # (p, c, q)
    G = np.einsum("pcq,pj->jcq", dCY, Lc)                              # dC along each covariance column
    loads = -(P.T @ G.transpose(1, 0, 2).reshape(G.shape[1], -1))     # (n d, p q)
    dU = solver.solve(forces=np.asarray(loads).T.reshape(-1, n, d)).reshape(x.size, len(F), n, d)
    var = np.sum(dU ** 2, axis=0)
    return np.sqrt(var.sum(axis=2).mean(axis=1)) / np.linalg.norm(U, axis=2).max(axis=1)


def _leave_one_probe_out(est, x) -> list:
    """Per probe: refit without its rows, predict them (module docstring)."""
    rows, infos, offset = est._rows, est._row_info, est._offset
    k = len(est._mats)
    lower, upper = est._bounds(k, est.ceiling())
    preds = []
    try:
        for probe in sorted({info[0] for info in infos}):
            keep = [i for i, info in enumerate(infos) if info[0] != probe]
            held = [i for i, info in enumerate(infos) if info[0] == probe and rows[i][0] == "u"]
            if not keep or not held:
                continue
            est._rows, est._offset, est._last = [rows[i] for i in keep], sum(infos[i][1] for i in keep), None
            xp, _, _ = bounded_gauss_newton(est._evaluate, x.copy(), lower, upper, 1e-5, est.max_iter, est._offset)
            est._rows, est._last = [rows[i] for i in held], None
            rp, _ = est._evaluate(xp, False)
            held_loss = float(rp @ rp) + sum(infos[i][1] for i in held)
            preds.append(float(np.sqrt(max(held_loss, 0.0) / max(sum(infos[i][2] for i in held), 1e-300))))
    finally:
        est._rows, est._offset, est._last = rows, offset, None
    return preds
