"""How sure an answer of the default model is: the predictive standard deviation of every node's displacement.

The default estimate (:class:`~.series_fit.SeriesPaddingEstimator`) is a point ``x`` of its parameters (the
padding moduli and, with a series base, the base's log-Cholesky parameters).  Linearised at the optimum:

- **parameter covariance** ``S = s^2 (J^T J + s^2 P^-1)^-1`` (J the fit's Jacobian, ``s^2 = max(loss,
  RESOLUTION^2) / (n - p)`` the residual variance per informative component, floored as in
  :mod:`.fit_quality`, P the same weak prior), mapped onto the compliance cloud's own quantities: the moduli
  ``w_k`` (Pa) and the entries of ``K_b``'s lower triangle (N/m), ``S_phys = gamma^2 T S T^T`` (T the
  Jacobian of those quantities in the fit's parameters);
- **model error** ``gamma >= 1``: the leave-one-probe-out folds (:mod:`.fit_quality`) refit without a probe
  and predict its palpations; ``gamma^2 = max(1, sum (held loss - n_held s0^2) / sum tr(J_h S_-p J_h^T))``,
  the prediction errors beyond noise against what each fold's own covariance claims (``s0^2`` the
  unfloored residual variance).  One probe: no fold, ``gamma = 1``;
- **an answer's spread**: ``u`` solved under a force or a palpation, ``du/dp = -(K + C)^-1 P^T (dC/dp) P u``
  (palpated nodes held), and per node and component ``sigma_i = sqrt(sum_j (du/dp L_j)_i^2)`` over the
  columns of ``S_phys = L L^T``;
- **a palpation's own model error** (where the folds found model error, ``gamma > 1``): the folds predict
  exactly this kind of answer, so their errors are split by maximum likelihood into a parameter part and a
  part proportional to the answer's interface motion ``m`` (:func:`interface_rms`, the RMS displacement
  over the interface nodes: what a wrong boundary acts on), :func:`~.fit_quality.palpation_model`.  Off
  the held nodes a palpation's ``sigma_i = sqrt((s_a sigma_i)^2 + (b m)^2)``, ``meta['uncertainty']
  ['palpation'] = [s_a, b]`` (``s_a`` on the stored covariance's spread).  Force answers keep the inflated
  covariance: a palpation's answer is a force answer normalised at the probe, so the folds do not see the
  compliance's scale error that a force answer carries, and a term fitted on them would be too small there.

The standard deviation is per Cartesian component of the ROI's frame (m), the same units as the answer;
``|e_i| <= sigma_i`` holds for 68 % of components when the linearisation and the Gaussian model hold
(``python -m cbc_ros.experiments uncertainty`` measures it).  Cost of :meth:`PredictiveStd.std`: one
dictionary product (``k c^2`` per answer column, the padding's k moduli) and one solve with ``p`` right-hand
sides per answer (p the number of parameters: 5-41), a few ms at the shipped 10 mm scenes.
"""
from __future__ import annotations

import numpy as np

from ..scene.surface import interface_surface
from .padding import label_key
from .series import base_of, compliance_map, n_rigid, rigid_basis, series_matrix

FLOOR = 1e-14        # relative eigenvalue of the covariance below which a direction is dropped


class SeriesSensitivity:
    """``dC/dq`` of a padding or series compliance along its physical parameters q: the moduli ``w_k`` (Pa)
    of ``mats`` (k, c, c; N/m per Pa) and, with a base ``Kb`` on rigid modes ``R`` (c x d_r), the entries of
    ``Kb``'s lower triangle (``numpy.tril_indices`` order; an off-diagonal entry moves both of its places)."""

    def __init__(self, mats: np.ndarray, weights, R: np.ndarray | None = None, Kb: np.ndarray | None = None):
        self.mats = mats
        self.k = len(mats)
        self.R, self.N = R, None
        if Kb is not None:
            _, self.N = series_matrix(np.tensordot(np.asarray(weights, float), mats, 1), R, np.asarray(Kb, float))
            self.tril = np.tril_indices(R.shape[1])
        self.size = self.k + (len(self.tril[0]) if self.N is not None else 0)

    @classmethod
    def of(cls, basis, roi, weights, Kb, frame=None) -> "SeriesSensitivity":
        """The sensitivity of the compliance :func:`~.series.series_compliance` builds on ``roi``."""
        R = None
        if Kb is not None:
            R = rigid_basis(roi.mesh.points, compliance_map(basis, roi.mesh.n_dofs, roi.dim), frame)
        return cls(basis.mats, weights, R, Kb)

    def times(self, Y: np.ndarray) -> np.ndarray:
        """``(size, c, r)``: ``dC/dq_j @ Y`` for every parameter j, Y (c, r)."""
        if self.N is None:
            return self.mats @ Y
        R, N = self.R, self.N
        D = self.mats @ (Y - R @ (N @ Y))                               # C_k Pi Y
        D = D - N.T @ (R.T @ D)                                          # Pi^T C_k Pi Y
        NY = N @ Y
        i, j = self.tril
        dK = N.T[:, i].T[:, :, None] * NY[j][:, None, :]                 # N^T E_ij N Y
        off = i != j
        dK[off] += N.T[:, j[off]].T[:, :, None] * NY[i[off]][:, None, :]
        return np.concatenate([D, dK])


class PredictiveStd:
    """Per node and component, the standard deviation of an answer of ``solver`` (a factorised
    :class:`~.roi.RoiSolver` on the estimate) under the parameter covariance ``cov`` (q x q over the
    parameters of ``sens``, a :class:`SeriesSensitivity`; P the compliance's map from the ROI's DOFs)."""

    def __init__(self, solver, sens: SeriesSensitivity, cov: np.ndarray, P, palpation=None):
        cov = np.asarray(cov, float)
        if cov.shape != (sens.size, sens.size) or not np.isfinite(cov).all():
            raise ValueError(f"covariance must be a finite {sens.size} x {sens.size} matrix, got {cov.shape}")
        w, V = np.linalg.eigh(0.5 * (cov + cov.T))
        keep = w > FLOOR * max(w.max(initial=0.0), 1e-300)
        self.L = V[:, keep] * np.sqrt(w[keep])
        self.solver, self.sens, self.P = solver, sens, P
        self.palpation = None if palpation is None else palpation_terms(palpation)

    @classmethod
    def of(cls, solver, basis, comp) -> "PredictiveStd":
        """The predictive spread of ``comp``, a default estimate on ``basis`` (its padding dictionary) that
        carries ``meta['uncertainty']['covariance']`` (:func:`~.fit_quality.fit_quality`, or a received
        compliance cloud), answered by ``solver`` (a RoiSolver on ``comp``); ValueError without it."""
        roi, meta = solver.roi, comp.meta
        cov = (meta.get("uncertainty") or {}).get("covariance")
        if cov is None:
            raise ValueError("the estimate carries no parameter covariance (meta['uncertainty']): run its fit "
                             "quality first")
        weights = [meta["weights_Pa"][label_key(lb)] for lb in basis.labels]
        Kb = base_of(meta, n_rigid(roi.dim))
        sens = SeriesSensitivity.of(basis, roi, weights, Kb, interface_surface(roi)[0].frame)
        return cls(solver, sens, cov, compliance_map(basis, roi.mesh.n_dofs, roi.dim),
                   meta["uncertainty"].get("palpation"))

    def sensitivities(self, U: np.ndarray, held=None) -> np.ndarray:
        """``(r, q, n, d)``: the answers' change along each covariance column (r of them), U (q, n, d)
        the answers; ``held`` the nodes a palpation prescribes (held at their values)."""
        U = np.asarray(U, float)
        q, n, d = U.shape
        if self.L.shape[1] == 0:
            return np.zeros((0, q, n, d))
        Y = np.asarray(self.P @ U.reshape(q, -1).T)                      # (c, q)
        G = np.einsum("pcq,pj->jqc", self.sens.times(Y), self.L)         # (r, q, c)
        loads = -np.asarray((self.P.T @ G.reshape(-1, G.shape[2]).T).T).reshape(-1, n, d)
        if held is not None and len(held):
            held = np.asarray(held, np.int64).ravel()
            dU = self.solver.solve(forces=loads, nodes=held, values=np.zeros((1, held.size, d)))
        else:
            dU = self.solver.solve(forces=loads)
        return dU.reshape(self.L.shape[1], q, n, d)

    def std(self, U: np.ndarray, held=None) -> np.ndarray:
        """``(q, n, d)`` (or (n, d) for one answer U (n, d)): sigma per node and component (module docstring);
        with ``held`` (a palpation) and the estimate's palpation terms, ``sqrt((s_a sigma)^2 + (b m)^2)``."""
        one = np.ndim(U) == 2
        U = np.asarray(U, float)[None] if one else np.asarray(U, float)
        dU = self.sensitivities(U, held)
        s = np.sqrt(np.sum(dU * dU, axis=0))
        if self.palpation is not None and held is not None and len(np.ravel(held)):
            scale, rel = self.palpation
            roi = self.solver.roi
            m = rel * interface_rms(U, roi)                                  # (q,)
            s = np.sqrt((scale * s) ** 2 + m[:, None, None] ** 2)
            s[:, np.union1d(np.asarray(held, np.int64).ravel(), roi.fixed)] = 0.0    # known exactly
        return s[0] if one else s


def interface_rms(U: np.ndarray, roi) -> np.ndarray:
    """``(q,)``: the RMS over the ROI's interface nodes of the displacement norm of every answer of U (q, n, d)."""
    iface = roi.classes["interface"]
    if iface.size == 0:
        return np.zeros(len(U))
    return np.sqrt(np.mean(np.sum(np.asarray(U)[:, iface] ** 2, axis=2), axis=1))


def palpation_terms(value) -> tuple:
    """``(s_a, b)`` of ``meta['uncertainty']['palpation']`` as floats; ValueError unless two finite values >= 0."""
    v = np.asarray(value, float).ravel()
    if v.size != 2 or not np.isfinite(v).all() or (v < 0).any():
        raise ValueError(f"the palpation terms must be two finite values >= 0 (spread scale, interface "
                         f"relative error), got {np.asarray(value).tolist()!r}")
    return float(v[0]), float(v[1])


def physical_jacobian(est, x: np.ndarray) -> np.ndarray:
    """``T``: d(moduli Pa, K_b lower triangle N/m) / d(the fit's parameters x) at x (block diagonal)."""
    k = len(est._mats)
    nb = x.size - k
    T = np.zeros((k + nb, x.size))
    T[:k, :k] = est._E * np.eye(k)
    if nb:
        base = est._base
        L, _ = base.stiffness(x[k:])
        dL = base.factor_derivatives(L)
        dK = base.kappa * (dL @ L.T + L @ dL.transpose(0, 2, 1))         # (nb, d_r, d_r)
        T[k:, k:] = dK[:, base.tril[0], base.tril[1]].T
    return T


def covariance_of(J: np.ndarray, s2: float, prior: np.ndarray) -> np.ndarray:
    """``s^2 (J^T J + s^2 diag(1 / prior))^-1`` (the prior's variances ``prior``), symmetric."""
    H = J.T @ J + np.diag(s2 / prior)
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    return (V * (s2 / np.maximum(w, 1e-300))) @ V.T


def prior_variances(est, x: np.ndarray) -> np.ndarray:
    """The weak prior of :mod:`.fit_quality`: moduli +-100 % (and 1 % of their mean), base log-parameters +-1."""
    k = len(est._mats)
    theta = x[:k]
    return np.concatenate([(theta + 0.01 * theta.mean()) ** 2, np.ones(x.size - k)])


def base_size(dim: int) -> int:
    """Entries of the base's lower triangle: 6 in 2D, 21 in 3D."""
    nr = n_rigid(dim)
    return nr * (nr + 1) // 2
