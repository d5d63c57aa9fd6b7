"""Output-error fit of a coupled compliance: non-negative moduli of condensed virtual paddings.

The model is ``C(w) = sum_k w_k C_k`` over the dictionary of :mod:`.padding` (each ``C_k`` symmetric PSD,
``w_k >= 0`` in Pa), so every estimate is symmetric PSD and couples interface nodes as tissue does.  The
weights are chosen, as in :mod:`.output_error`, so that the ROI model driven by the observed probe
displacements reproduces the observed fields (displacement space: no derivative of noisy data is taken),
from the same streamed per-probe-set statistics ``G_s = sum g g^T``, ``H_s = sum u~ g^T``.  With ``K + C``
dense on the ROI (its interface block is dense anyway) each loss evaluation is one Cholesky
factorisation per probe set; the gradient is ``dL/dw_k = <-(Lam X^T + X Lam^T), C_k>`` with the adjoint
``Lam``.  A few dozen weights against thousands of observed displacements: the fit is well determined by
the d independent fields of a single probe node, and noise averages out instead of being fitted.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.linalg as sla
import scipy.optimize as so

from .compliance import CoupledCompliance
from .output_error import OutputErrorEstimator
from .padding import THICKNESSES, cached_basis, label_key
from .scene import RoiModel
from .solve import SolveError, factorize, node_dofs

log = logging.getLogger(__name__)

_FLOOR = 1e-6        # smallest weight, in units of the ROI's mean modulus: K + C stays positive definite


class PaddingEstimator:
    """Streaming estimate of a coupled compliance (padding moduli) on ``roi.interface``.

    thicknesses: padding thicknesses as fractions of the ROI's median extent; max_iter: optimiser cap.
    The basis is built on first use (a few seconds for a 3D ROI of a few hundred nodes).
    """

    model = "coupled"

    def __init__(self, roi: RoiModel, thicknesses=THICKNESSES, max_iter: int = 200):
        self.roi, self.thicknesses, self.max_iter = roi, tuple(thicknesses), max_iter
        self._stats = OutputErrorEstimator(roi, "diag")
        self._basis = None
        self._reduced_cache = {}
        mods = [m.E for m in roi.materials.values()]
        self._E = float(np.mean(mods)) if mods else 1.0

    @property
    def nodes(self) -> np.ndarray:
        """The nodes the estimate lives on: the interface nodes on interface faces, fixed ones excluded
        (builds the basis on first use)."""
        return self.basis.nodes

    @property
    def n_observations(self) -> int:
        """Observations taken so far."""
        return self._stats.n_observations

    @property
    def basis(self):
        """The padding dictionary (:class:`~cbc_ros.core.padding.PaddingBasis`), built once."""
        if self._basis is None:
            self._basis = cached_basis(self.roi, self.thicknesses)
        return self._basis

    def reset(self) -> None:
        """Forget every observation (the basis is kept)."""
        self._stats.reset()

    def update(self, u, manipulated=()) -> None:
        """Add one observation (validated first: a rejected one changes nothing)."""
        self._stats.update(u, manipulated)

    # -- the objective -------------------------------------------------------------------------------
    def _reduce(self, key):
        """Per probe set: the ROI condensed onto its free interface DOFs (C enters only there).

        With free DOFs split into interface I and the rest J, ``x_J = T x_I + W g`` and
        ``(S + C_II) x_I = -(B + C_Im) g``; S, B, T, W come from one sparse factorisation of ``K_JJ``.
        """
        d, K = self.roi.dim, self.roi.K
        m = node_dofs(np.asarray(key), d)
        free = self._stats.free_dofs(np.asarray(key))
        P = node_dofs(self.basis.nodes, d)
        pf, pm = np.flatnonzero(np.isin(P, free)), np.flatnonzero(np.isin(P, m))
        I = P[pf]
        J = np.setdiff1d(free, I)
        K_J = K[J]
        Z = factorize(K_J[:, J].tocsc())(K_J[:, np.concatenate([I, m])].toarray())
        K_I = K[I]
        coupling = K_I[:, J] @ Z
        S = K_I[:, I].toarray() - coupling[:, :I.size]
        B = K_I[:, m].toarray() - coupling[:, I.size:]
        # rows of m that the basis' manipulated DOFs correspond to
        sel = np.searchsorted(m, P[pm])
        return {"I": I, "J": J, "pf": pf, "pm": pm, "sel": sel, "S": 0.5 * (S + S.T), "B": B,
                "T": -Z[:, :I.size], "W": -Z[:, I.size:]}

    def _loss(self, theta):
        C = self._E * self.basis.matrix(theta)
        gradC = np.zeros_like(C)
        loss = 0.0
        for r, G, HI, HJ, uu in self._fit_sets:
            pf, pm = r["pf"], r["pm"]
            try:
                factor = sla.cho_factor(r["S"] + C[np.ix_(pf, pf)])
            except np.linalg.LinAlgError:
                raise SolveError("K + C is not positive definite for a padding weight vector") from None
            Xp = np.zeros((C.shape[0], G.shape[0]))
            Xp[pm, r["sel"]] = 1.0
            XI = sla.cho_solve(factor, -(r["B"] + C[np.ix_(pf, pm)] @ Xp[pm]))
            XJ = r["T"] @ XI + r["W"]
            RI, RJ = XI @ G - HI, XJ @ G - HJ
            loss += np.sum(XI * RI) + np.sum(XJ * RJ) - np.sum(XI * HI) - np.sum(XJ * HJ) + uu
            Lp = np.zeros_like(Xp)
            Lp[pf] = sla.cho_solve(factor, RI + r["T"].T @ RJ)
            Xp[pf] = XI
            Q = Lp @ Xp.T
            gradC -= Q + Q.T
        grad = self._E * self.basis.inner(gradC)
        return loss / self._norm, grad / self._norm

    # -- fitting -------------------------------------------------------------------------------------
    def estimate(self) -> CoupledCompliance:
        """Fit the padding moduli to the accumulated statistics; raises ValueError with no probe
        observation (nothing determines the moduli then)."""
        sets = self._stats.sets
        if not sets:
            raise ValueError("the padding estimator needs at least one observation with manipulated nodes")
        basis = self.basis
        self._norm = sum(s[2] for s in sets.values()) or 1.0
        self._reduced_cache = {key: self._reduced_cache.get(key) or self._reduce(key) for key in sets}
        self._fit_sets = [(r, G, H[r["I"]], H[r["J"]], uu)          # H's rows sliced once per fit
                          for r, (G, H, uu, _) in zip(self._reduced_cache.values(), sets.values())]
        k = len(basis.labels)
        res = so.minimize(self._loss, self._start(k), jac=True, method="L-BFGS-B", bounds=[(_FLOOR, None)] * k,
                          options={"maxiter": self.max_iter, "ftol": 1e-12, "gtol": 1e-10})
        weights = self._E * res.x
        meta = {"estimator": "padding", "n_observations": self.n_observations, "iterations": int(res.nit),
                "converged": bool(res.success), "loss": float(res.fun),
                "weights_Pa": {label_key(lb): float(w) for lb, w in zip(basis.labels, weights)},
                "rank_deficient_nodes": []}
        return CoupledCompliance(basis.nodes, basis.matrix(weights), self.roi.dim, meta)

    def _start(self, k: int) -> np.ndarray:
        """Equal weights at the best of a few overall scales (the loss is far from convex in the scale)."""
        scales = 10.0 ** np.arange(-3.0, 1.5, 1.0)
        losses = [self._loss(np.full(k, s / k))[0] for s in scales]
        return np.full(k, scales[int(np.argmin(losses))] / k)

    # -- persistence ---------------------------------------------------------------------------------
    def state(self) -> dict:
        """JSON-ready sufficient statistics; :meth:`load_state` restores them exactly."""
        return {"estimator": "padding", "thicknesses": list(self.thicknesses), "stats": self._stats.state()}

    def load_state(self, state: dict) -> None:
        """Restore :meth:`state` output; raises ValueError naming the bad field and changes nothing then."""
        for key in ("estimator", "thicknesses", "stats"):
            if key not in state:
                raise ValueError(f"padding estimator state lacks the field '{key}'")
        if state["estimator"] != "padding" or tuple(state["thicknesses"]) != self.thicknesses:
            raise ValueError("saved estimator state is for another estimator or padding thicknesses")
        stats = OutputErrorEstimator(self.roi, "diag")
        stats.load_state(state["stats"])
        self._stats = stats
