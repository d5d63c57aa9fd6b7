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

The report also makes the predictive uncertainty's parameter covariance (:mod:`.uncertainty`), kept in
``comp.meta['uncertainty']``: ``s^2 (J^T J + s^2 P^-1)^-1`` with ``s^2`` per degree of freedom, scaled for
model error by ``1 + (gamma^2 - 1) rho`` (``inflation`` its square root).  ``gamma`` (:func:`inflation`) is
calibrated on the LOPO folds: the held probe's mean observed response against the fold's prediction, per
weighted component, within ``sqrt(gamma^2 sigma_pred^2 + sigma_noise^2)`` for :data:`COVERAGE` of them
(``sigma_noise`` from :func:`noise_variance`, what no compliance can explain).  ``rho``: the folds' spread on
the held responses over the final estimate's spread on the same responses (squared, summed): a model error
does not shrink as the data grow, the covariance does, so the error measured against a fold's spread is
carried over at that spread.  Without LOPO (``lopo`` False, or one probe) ``gamma`` is 1.  With ``gamma > 1``
the folds' errors also give palpation answers their own terms (:func:`palpation_model`,
``meta['uncertainty']['palpation']``, :mod:`.uncertainty`).

Cost: one Jacobian, one ROI factorisation and one batched solve (3 d columns per probe), plus per probe for
LOPO one warm-started refit, one Jacobian and one ROI factorisation with a batched solve; it is not part of
:meth:`estimate` (the nodes run it after publishing the estimate).
"""
from __future__ import annotations

import time

import numpy as np

from ..linalg.gauss_newton import bounded_gauss_newton
from .compliance import CoupledCompliance
from .roi import RoiSolver
from .uncertainty import (PredictiveStd, SeriesSensitivity, covariance_of, interface_rms, physical_jacobian,
                          prior_variances)

MODEL_OFF = 0.1      # excess relative residual above which the model is said not to explain the data
WEAK_FORCE = 0.05    # relative 1-sigma spread of force answers above which they are said weakly determined
COVERAGE = 0.683     # the fraction of held components within one predicted standard deviation gamma calibrates
RESOLUTION = 0.01    # relative residual below which two models are not told apart (the covariance's floor)


def fit_quality(est, comp, lopo: bool = True) -> dict:
    """The report of the module docstring for ``comp``, the last estimate of ``est``; also the predictive
    uncertainty's parameter covariance (:mod:`.uncertainty`) in ``comp.meta['uncertainty']``."""
    t0 = time.perf_counter()
    est._with_base, est._last = comp.meta.get("selected") == "series", None
    x = est.x
    r, J = est._evaluate(x, True)
    loss = float(r @ r) + est._offset
    n_inf = sum(info[3] for info in est._row_info)
    groups = list(est._stats.groups.values())
    noise = (n_inf - x.size) / est._norm if groups and all(g.sigma is not None for g in groups) else 0.0
    out = {"rel_residual": float(np.sqrt(max(loss, 0.0))), "rel_residual_excess": float(np.sqrt(max(loss - noise, 0.0)))}
    out["model_off"] = bool(out["rel_residual_excess"] > MODEL_OFF)
    prior = prior_variances(est, x)
    s2 = max(loss, RESOLUTION ** 2) / max(n_inf, 1)
    cov = covariance_of(J, s2, prior)
    sens, T = _sensitivity(est, x), physical_jacobian(est, x)
    solver = RoiSolver(est.roi, comp)                   # one factorisation: the spread, and rho below
    spread = _force_spread(est, solver, sens, T @ cov @ T.T)
    out.update(force_spread=spread.tolist(), force_spread_max=float(spread.max(initial=0.0)),
               weak_force=bool(spread.max(initial=0.0) > WEAK_FORCE))
    gamma, folds = 1.0, []
    s2_u = max(loss, RESOLUTION ** 2) / max(n_inf - x.size, 1)
    cov_u = covariance_of(J, s2_u, prior)
    if lopo:
        folds = _leave_one_probe_out(est, x, prior, noise_variance(est))
        preds = [f["error"] for f in folds]
        out.update(lopo=preds, lopo_mean=float(np.mean(preds)) if preds else None)
        gamma = inflation(folds)
    cov_phys = T @ cov_u @ T.T
    rho = 1.0
    if gamma > 1.0:                                 # the model error, measured at the folds' spread, kept there
        sp = np.concatenate([f["calibration"][1] for f in folds])
        sf = np.concatenate([_fold_calibration(est, x, cov_phys, f["probe"], 0.0, solver, sens)[1]
                             for f in folds])
        rho = float(np.sum(sp ** 2) / max(np.sum(sf ** 2), 1e-300))
    scale = 1.0 + (gamma ** 2 - 1.0) * rho
    cov_phys = scale * cov_phys
    comp.meta["uncertainty"] = {"covariance": cov_phys.tolist(),
                                "inflation": float(np.sqrt(scale)), "lopo_inflation": gamma,
                                "residual_variance": s2_u, "lopo_folds": len(folds)}
    if gamma > 1.0:                                 # palpation answers: the folds' own variance components
        a, b = palpation_model(folds)
        comp.meta["uncertainty"]["palpation"] = [float(np.sqrt(a / scale)), float(np.sqrt(b))]
    out["inflation"] = comp.meta["uncertainty"]["inflation"]
    est._last = None
    out["quality_s"] = time.perf_counter() - t0
    return out


def noise_components(est) -> float:
    """How many weighted components of the displacement rows lie outside the range of the ROI's responses to
    interface loads (what :func:`noise_variance` measures the noise on); 0 when the observed points are too
    few to leave any (a sparse partial layout: the noise is then not measurable)."""
    return float(sum(info[3] - row[4].size for row, info in zip(est._rows, est._row_info) if row[0] == "u"))


def noise_variance(est) -> float:
    """The observations' noise per weighted component (units of the normalised loss) from what no compliance
    can explain: the displacement rows' constant part (the observed field outside the range of the ROI's
    responses to interface loads) over its components (:func:`noise_components`).  A full-field observation
    of a linear body leaves only noise there; a noise-free one leaves nothing, so that a misfit counts as
    model error."""
    const = sum(info[1] for row, info in zip(est._rows, est._row_info) if row[0] == "u")
    dims = noise_components(est)
    return max(const, 0.0) / dims if dims > 0 else 0.0


def inflation(folds: list) -> float:
    """``gamma`` of :mod:`.uncertainty`: 1 when the held palpations' errors are no larger in mean square than
    the predicted spread and the noise together, to within two standard errors of a Gaussian mean square
    (``2 sqrt(2 / n)`` of it; the noise need not be Gaussian: uniform noise puts only 58 %
    of the components within one sigma, and a quantile rule would read that as model error); else the
    smallest factor >= 1 on the folds' predicted spread for which :data:`COVERAGE` of the weighted
    components lie within one predicted standard deviation, ``|e| <= sqrt(gamma^2 sigma_pred^2 +
    sigma_noise^2)``."""
    parts = [f["calibration"] for f in folds if f.get("calibration") is not None]
    if not parts:
        return 1.0
    e, sp, sn = (np.concatenate([p[i] for p in parts]) for i in range(3))
    if e.size == 0 or np.mean(e * e) <= np.mean(sp * sp + sn * sn) * (1.0 + 2.0 * np.sqrt(2.0 / e.size)):
        return 1.0          # the noise and the predicted spread explain the errors' mean square: no model error

    def covered(g):
        return np.mean(e <= np.sqrt((g * sp) ** 2 + sn ** 2))
    if covered(1.0) >= COVERAGE:
        return 1.0
    lo, hi = 0.0, 1.0
    while covered(10.0 ** hi) < COVERAGE and hi < 8:
        lo, hi = hi, hi + 1
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if covered(10.0 ** mid) >= COVERAGE else (mid, hi)
    return float(10.0 ** hi)


def palpation_model(folds: list) -> tuple:
    """``(a, b)``: the variance components of the held palpations' errors, ``e^2 ~ a sigma_pred^2 + b m^2 +
    sigma_noise^2`` (m the weighted interface motion of the held answer, :func:`_fold_calibration`), by
    maximum likelihood over the folds' weighted components (a Gaussian model of e), ``a > 1`` (never less
    than the folds' predicted spread), ``b > 0``.  ``(1, 0)`` without folds."""
    from scipy.optimize import minimize
    parts = [f["calibration"] for f in folds if f.get("calibration") is not None]
    if not parts:
        return 1.0, 0.0
    e, sp, sn, m = (np.concatenate([p[i] for p in parts]) ** 2 for i in range(4))
    tiny = 1e-300 + 1e-30 * float(np.mean(e))

    def nll(t):
        v = (1.0 + np.exp(t[0])) * sp + np.exp(t[1]) * m + sn + tiny
        return 0.5 * float(np.sum(np.log(v) + e / v))
    la = np.log(max(np.mean(e) / max(np.mean(sp), 1e-300), 2.0) - 1.0)     # all of it parameter spread ...
    lb = np.log(max(np.mean(e) / max(np.mean(m), 1e-300), 1e-300))           # ... or all of it interface error
    best = min((minimize(nll, x0, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-8, "maxiter": 2000})
                for x0 in ([la, lb - 4.0], [la - 4.0, lb], [la - 2.0, lb - 2.0])), key=lambda r: r.fun)
    return 1.0 + float(np.exp(best.x[0])), float(np.exp(best.x[1]))


def _fold_calibration(est, xp, cov_phys, probe, s0: float, solver=None, sens=None):
    """The held probe's palpations under the model ``xp`` (a fold's; ``solver`` its RoiSolver and ``sens`` its
    :func:`_sensitivity`, or None: made here): per weighted observed component, the prediction error of the
    mean observed response ``|w^1/2 (O U G^1/2 - H G^-1/2)|``, its predicted spread under the physical
    covariance ``cov_phys``, its noise ``sqrt(s0 norm)`` and the weighted interface motion of its answer
    (:func:`~.uncertainty.interface_rms`; the palpation model-error term's shape) (module docstring)."""
    roi, d = est.roi, est.roi.dim
    if solver is None:
        basis = est.basis
        solver = RoiSolver(roi, CoupledCompliance(basis.nodes, est._model(xp)[0], d, {}, basis.restriction))
    held = np.asarray(probe, np.int64)
    unit = np.eye(held.size * d).reshape(-1, held.size, d)
    U = solver.solve(nodes=held, values=unit)                           # (p d, n, d) per unit probe component
    sens = _sensitivity(est, xp) if sens is None else sens
    dU = PredictiveStd(solver, sens, cov_phys, est._P).sensitivities(U, held)     # (r, p d, n, d)
    n = roi.mesh.n_nodes
    out = ([], [], [], [])
    for g in est._stats.by_probe()[tuple(probe)]:
        lam, V = np.linalg.eigh(g.G)
        keep = lam > 1e-12 * max(lam.max(), 1e-300)
        Gh, Gi = V[:, keep] * np.sqrt(lam[keep]), V[:, keep] / np.sqrt(lam[keep])
        O = g.operator(d)
        wh = np.sqrt(g.w)
        pred = np.asarray(O @ U.reshape(len(U), n * d).T) @ Gh          # (r d, g)
        e = wh[:, None] * (pred - g.H @ Gi)
        S = np.stack([np.asarray(O @ D.reshape(len(D), n * d).T) @ Gh for D in dU]) if len(dU) else \
            np.zeros((0,) + e.shape)
        out[0].append(np.abs(e).ravel())
        out[1].append((wh[:, None] * np.sqrt(np.sum(S * S, axis=0))).ravel())
        out[2].append(np.full(e.size, np.sqrt(s0 * est._norm)))
        Uc = np.einsum("pnd,pg->gnd", U, Gh)                             # the fold's answer per column
        out[3].append((wh[:, None] * interface_rms(Uc, roi)[None, :]).ravel())
    return tuple(np.concatenate(o) for o in out)


def _sensitivity(est, x) -> SeriesSensitivity:
    """dC along the estimate's physical parameters (:class:`~.uncertainty.SeriesSensitivity`)."""
    k = len(est._mats)
    Kb = est._base.stiffness(x[k:])[1] if x.size > k else None
    return SeriesSensitivity(est._mats, est._E * x[:k], est._base.R if Kb is not None else None, Kb)


def _force_spread(est, solver, sens, cov_phys) -> np.ndarray:
    """Per unit force at an observed probe node: the 1-sigma spread of the predicted field (module docstring)
    answered by ``solver`` (a RoiSolver on the estimate) under the physical covariance ``cov_phys``."""
    roi, d = est.roi, est.roi.dim
    nodes = sorted({int(n) for key in est._stats.by_probe() for n in key})
    n = roi.mesh.n_nodes
    F = np.zeros((len(nodes) * d, n, d))
    for i, node in enumerate(nodes):
        F[i * d:(i + 1) * d, node] = est._frame.T
    U = solver.solve(forces=F)                                         # (q, n, d)
    sd = PredictiveStd(solver, sens, cov_phys, est._P).std(U)
    return np.sqrt((sd ** 2).sum(axis=2).mean(axis=1)) / np.linalg.norm(U, axis=2).max(axis=1)


def _leave_one_probe_out(est, x, prior, s0: float, calibrate: bool = True) -> list:
    """Per probe: refit without its rows, predict them (module docstring): ``{"error": relative prediction
    error, "calibration": :func:`_fold_calibration` (with ``calibrate``)}``."""
    rows, infos, offset = est._rows, est._row_info, est._offset
    k = len(est._mats)
    lower, upper = est._bounds(k, est.ceiling())
    fold_residual = est._anchored(x, k) if x.size > k else est._evaluate     # the fit's own prior on the base
    folds = []
    try:
        for probe in sorted({info[0] for info in infos}):
            keep = [i for i, info in enumerate(infos) if info[0] != probe]
            held = [i for i, info in enumerate(infos) if info[0] == probe and rows[i][0] == "u"]
            if not keep or not held:
                continue
            est._rows, est._offset, est._last = [rows[i] for i in keep], sum(infos[i][1] for i in keep), None
            xp, _, _ = bounded_gauss_newton(fold_residual, x.copy(), lower, upper, 1e-5, est.max_iter, est._offset)
            fold = {"n_keep": sum(infos[i][3] for i in keep)}
            if calibrate:
                rk, Jk = est._evaluate(xp, True)
                s2p = max(float(rk @ rk) + est._offset, RESOLUTION ** 2) / max(fold["n_keep"] - xp.size, 1)
                Sp = covariance_of(Jk, s2p, prior)
                Tp = physical_jacobian(est, xp)
                fold["calibration"] = _fold_calibration(est, xp, Tp @ Sp @ Tp.T, probe, s0)
                fold["probe"] = probe
            est._rows, est._last = [rows[i] for i in held], None
            rp, _ = est._evaluate(xp, False)
            held_loss = float(rp @ rp) + sum(infos[i][1] for i in held)
            fold["error"] = float(np.sqrt(max(held_loss, 0.0) / max(sum(infos[i][2] for i in held), 1e-300)))
            folds.append(fold)
    finally:
        est._rows, est._offset, est._last = rows, offset, None
    return folds
