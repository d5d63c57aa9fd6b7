"""Output-error (displacement-space) estimation of node-wise compliance: the noise-robust estimator.

The equation-error fit applies K, a discrete second derivative, to measured displacements and so
amplifies their noise.  This estimator instead chooses PSD blocks C so that the ROI model, driven by the
known probe displacements g at the manipulated nodes, reproduces the observed fields:

    min_C  sum_k || u_k(C) - u~_k ||^2  over unmanipulated, unfixed DOFs,   u_k(C) = X(C) g_k,

where ``A_ff X = -A_fm`` with ``A = K + C``.  Observations sharing a manipulated node set s enter only through
``G_s = sum g g^T`` and ``H_s = sum u~_f g^T``: the estimator streams these statistics, so an update costs one
outer product and the fit never revisits the history.  The gradient comes from one adjoint solve per
set: with ``Lam = A_ff^-1 (X G - H)``, ``dL/dC_i = -2 sym(Lam_i X_i^T)`` at node i (X, Lam expanded to all DOFs,
X with the identity at the manipulated DOFs).  ``diag`` uses bounds theta >= 0 (L-BFGS-B); ``block``
parametrises ``C_i = L_i L_i^T`` so every iterate is PSD.  A small ridge ``alpha`` pulls theta towards
``prior`` (default: the equation-error estimate) in directions the data do not determine.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.optimize as so

from .compliance import Compliance
from .estimators import EquationErrorEstimator, basis, check_observation
from .scene import RoiModel
from .solve import factorize, node_dofs

log = logging.getLogger(__name__)

# Springs never drop below this fraction of the ROI's typical diagonal stiffness: K + C stays positive
# definite in every iterate even when one probe node is all that holds the ROI.
_FLOOR = 1e-6


class OutputErrorEstimator:
    """Streaming displacement-space fit of node-wise compliance on ``roi.interface``.

    model: 'diag' or 'block'; alpha: relative ridge weight towards the prior; max_iter: optimiser cap.
    """

    def __init__(self, roi: RoiModel, model: str = "diag", alpha: float = 0.0, max_iter: int = 60):
        self.roi, self.model, self.alpha, self.max_iter = roi, model, alpha, max_iter
        self.E = basis(model, roi.dim)
        self.nodes = roi.interface
        self._prior = EquationErrorEstimator(roi, model)
        d = roi.dim
        self._scale = float(np.median(roi.K.diagonal()[node_dofs(self.nodes, d)])) if self.nodes.size else 1.0
        self.reset()

    def reset(self) -> None:
        """Forget every observation."""
        self.sets = {}
        self._prior.reset()
        self.n_observations = 0

    def update(self, u, manipulated=()) -> None:
        """Add one observation (validated first: a rejected one changes nothing)."""
        obs = check_observation(self.roi, u, manipulated)
        self._prior.update(obs.u, obs.manipulated)
        self.n_observations += 1
        if obs.manipulated.size == 0:
            return                               # no probe: the model predicts zero; nothing to fit
        key = tuple(obs.manipulated.tolist())
        g = obs.u[obs.manipulated].ravel()
        free = self.free_dofs(obs.manipulated)
        uu = float(obs.u.ravel()[free] @ obs.u.ravel()[free])
        G, H, total, count = self.sets.get(key, (0.0, 0.0, 0.0, 0))
        self.sets[key] = (G + np.outer(g, g), H + np.outer(obs.u.ravel(), g), total + uu, count + 1)

    def free_dofs(self, manipulated) -> np.ndarray:
        """DOFs neither manipulated nor fixed: where an observation is fitted."""
        d = self.roi.dim
        held = np.concatenate([node_dofs(manipulated, d), node_dofs(self.roi.fixed, d)])
        return np.setdiff1d(np.arange(self.roi.mesh.n_dofs), held)

    # -- the objective -------------------------------------------------------------------------------
    def _blocks(self, x):
        n, d, p = self.nodes.size, self.roi.dim, self.E.shape[0]
        if self.model == "diag":
            return np.einsum("nq,qab->nab", x.reshape(n, p), self.E) * self._scale
        Lt = np.zeros((n, d, d))
        Lt[:, self._tril[0], self._tril[1]] = x.reshape(n, -1)
        return (Lt @ np.swapaxes(Lt, 1, 2) + _FLOOR * np.eye(d)) * self._scale

    def _loss(self, x):
        C = self._blocks(x)
        n, d = self.roi.mesh.n_nodes, self.roi.dim
        A = self.roi.K + Compliance(self.nodes, C).matrix(n)
        gradC = np.zeros_like(C)
        loss = 0.0
        idofs = node_dofs(self.nodes, d)
        for key, (G, H, uu, _) in self.sets.items():
            m, free = self._set_dofs[key]
            A_f = A[free]
            solve = factorize(A_f[:, free])
            Xf = solve(-A_f[:, m].toarray())
            Hf = H[free]
            R = Xf @ G - Hf
            loss += np.sum(Xf * R) - np.sum(Xf * Hf) + uu
            Lam = np.zeros((n * d, m.size))
            Lam[free] = solve(R)
            X = np.zeros((n * d, m.size))
            X[free] = Xf
            X[m] = np.eye(m.size)
            Li, Xi = Lam[idofs].reshape(-1, d, m.size), X[idofs].reshape(-1, d, m.size)
            gradC += -(Li @ np.swapaxes(Xi, 1, 2) + Xi @ np.swapaxes(Li, 1, 2))
        loss, gradC = loss / self._norm, gradC / self._norm
        reg = x - self._x0
        loss += 0.5 * self.alpha * reg @ reg
        return loss, self._grad_x(x, gradC) + self.alpha * reg

    def _grad_x(self, x, gradC):
        gradC = gradC * self._scale
        if self.model == "diag":
            return np.einsum("qab,nab->nq", self.E, gradC).ravel()
        n, d = self.nodes.size, self.roi.dim
        Lt = np.zeros((n, d, d))
        Lt[:, self._tril[0], self._tril[1]] = x.reshape(n, -1)
        gL = (gradC + np.swapaxes(gradC, 1, 2)) @ Lt
        return gL[:, self._tril[0], self._tril[1]].ravel()

    # -- fitting -------------------------------------------------------------------------------------
    def estimate(self) -> Compliance:
        """Fit C to the accumulated statistics, started from the prior (so the fit is order-independent)."""
        prior = self._prior.estimate()
        if not self.sets:
            prior.meta["estimator"] = "output_error (no manipulated observations: equation-error prior)"
            return prior
        d = self.roi.dim
        self._tril = np.tril_indices(d)
        self._x0 = self._params(prior.blocks)
        self._norm = sum(s[2] for s in self.sets.values()) or 1.0
        self._set_dofs = {key: (node_dofs(np.asarray(key), d), self.free_dofs(np.asarray(key))) for key in self.sets}
        x_init = self._x0
        bounds = [(_FLOOR, None)] * x_init.size if self.model == "diag" else None
        res = so.minimize(self._loss, x_init, jac=True, method="L-BFGS-B", bounds=bounds,
                          options={"maxiter": self.max_iter, "ftol": 1e-12, "gtol": 1e-10})
        meta = {"estimator": "output_error", "n_observations": self.n_observations, "iterations": int(res.nit),
                "converged": bool(res.success), "loss": float(res.fun),
                "rank_deficient_nodes": prior.meta["rank_deficient_nodes"]}
        return Compliance(self.nodes, self._blocks(res.x), self.model, meta)

    def _params(self, blocks):
        if self.model == "diag":
            diag = blocks[:, np.arange(self.roi.dim), np.arange(self.roi.dim)]
            return np.clip(diag / self._scale, _FLOOR, None).ravel()
        w, v = np.linalg.eigh(blocks / self._scale)
        w = np.clip(w, 2 * _FLOOR, None) - _FLOOR           # _blocks adds _FLOOR I back
        psd = np.einsum("nij,nj,nkj->nik", v, w, v)
        return np.linalg.cholesky(psd)[:, self._tril[0], self._tril[1]].ravel()

    # -- persistence ---------------------------------------------------------------------------------
    def state(self) -> dict:
        """JSON-ready sufficient statistics; :meth:`load_state` restores them exactly."""
        sets = [{"manipulated": list(k), "G": np.asarray(G).tolist(), "H": np.asarray(H).tolist(),
                 "uu": float(uu), "count": int(c)} for k, (G, H, uu, c) in self.sets.items()]
        return {"estimator": "output_error", "model": self.model, "nodes": self.nodes.tolist(),
                "n_observations": self.n_observations, "sets": sets, "prior": self._prior.state()}

    def load_state(self, state: dict) -> None:
        """Restore :meth:`state` output; raises ValueError naming the bad field and changes nothing then."""
        for key in ("estimator", "model", "nodes", "n_observations", "sets", "prior"):
            if key not in state:
                raise ValueError(f"output-error state lacks the field '{key}'")
        if state["estimator"] != "output_error" or state["model"] != self.model or \
                not np.array_equal(np.asarray(state["nodes"], np.int64), self.nodes):
            raise ValueError("saved estimator state is for another model or interface node set")
        n, d = self.roi.mesh.n_dofs, self.roi.dim
        sets = {}
        for i, entry in enumerate(state["sets"]):
            key = tuple(int(j) for j in entry["manipulated"])
            k = len(key) * d
            G, H = np.asarray(entry["G"], float), np.asarray(entry["H"], float)
            if G.shape != (k, k) or H.shape != (n, k) or not (np.isfinite(G).all() and np.isfinite(H).all()):
                raise ValueError(f"output-error state: 'sets'[{i}] has bad or non-finite G/H "
                                 f"(shapes {G.shape}, {H.shape}; expected {(k, k)}, {(n, k)})")
            sets[key] = (G, H, float(entry["uu"]), int(entry["count"]))
        prior = EquationErrorEstimator(self.roi, self.model)
        prior.load_state(state["prior"])
        self.sets, self._prior, self.n_observations = sets, prior, int(state["n_observations"])
