"""Output-error (displacement-space) estimation of node-wise compliance: the noise-robust estimator.

The equation-error fit applies K, a discrete second derivative, to measured displacements and so
amplifies their noise.  This estimator instead chooses PSD blocks C so that the ROI model, driven by the
known probe displacements g at the manipulated nodes, reproduces the observed fields:

    min_C  sum_k || w^1/2 (O u_k(C) - u~_k) ||^2  over the observed points,   u_k(C) = X(C) g_k,

where ``A_ff X = -A_fm`` with ``A = K + C``, ``O`` interpolates the nodal field at the observed points and
``w`` weighs them (:mod:`cbc_ros.core.observations.layout`: any subset of the ROI, at nodes or between them; without
manipulated or fixed nodes alone).  Observations sharing a probe set, a layout and weights enter only through
``G = sum g g^T`` and ``H = sum u~ g^T``: the estimator streams these statistics, so an update costs one
outer product and the fit never revisits the history.  The gradient comes from one adjoint solve per
probe set: with ``Lam = A_ff^-1 O_f^T w (O X G - H)``, ``dL/dC_i = -2 sym(Lam_i X_i^T)`` at node i (X, Lam
expanded to all DOFs, X with the identity at the manipulated DOFs).  ``diag`` uses bounds theta >= 0 (L-BFGS-B); ``block``
parametrises ``C_i = L_i L_i^T`` so every iterate is PSD.  A small ridge ``alpha`` pulls theta towards
``prior`` (the equation-error estimate of the full-field observations; without any, the best of a few
uniform spring scales) in directions the data do not determine.

Probe forces (a force/torque sensor on the probe; :mod:`.probe_force`): the model's predicted reaction at the
probe is ``S g`` with ``S = A_mm + A_mf X_f`` the ROI stiffness condensed onto the probe DOFs, from the same
factorisation and unit fields as the displacement term.  The objective adds ``lambda sum w_f |f - S g|^2``
(streamed through ``GF``, ``HF``, ``ff``; ``lambda`` from :func:`~.probe_force.force_factor` with
``force_weight``: chi^2 when displacements and forces both carry their sigma, else each term normalised by
its own sum of squares), whose gradient in ``C_i`` is ``lambda X_i sym(M) X_i^T``, ``M = 2 (S GF - HF)``.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.optimize as so

from ..linalg.solve import factorize, node_dofs
from ..observations.layout import Observation, as_observation, require_information
from ..observations.stats import ObservationStats
from ..scene.model import RoiModel
from .compliance import Compliance
from .estimators import EquationErrorEstimator, basis
from .probe_force import DEFAULT_FORCE_WEIGHT, force_factor, force_sums, misfit, probe_stiffness

log = logging.getLogger(__name__)

# Springs never drop below this fraction of the ROI's typical diagonal stiffness: K + C stays positive
# definite in every iterate even when one probe node is all that holds the ROI.
_FLOOR = 1e-6


class OutputErrorEstimator:
    """Streaming displacement-space fit of node-wise compliance on ``roi.interface``.

    model: 'diag' or 'block'; alpha: relative ridge weight towards the prior; max_iter: optimiser cap;
    forget_half_life: observations after which an observation's weight halves (0: never;
    :mod:`cbc_ros.core.observations.stats`); force_weight: the weight of the probe-force misfit
    (:func:`~cbc_ros.core.cbc.probe_force.force_factor`; 0: forces are stored but not fitted).
    """

    partial = True

    def __init__(self, roi: RoiModel, model: str = "diag", alpha: float = 0.0, max_iter: int = 60,
                 forget_half_life: float = 0.0, force_weight: float = DEFAULT_FORCE_WEIGHT):
        self.roi, self.model, self.alpha, self.max_iter = roi, model, alpha, max_iter
        self.force_weight = float(force_weight)
        if not (np.isfinite(self.force_weight) and self.force_weight >= 0):
            raise ValueError(f"force_weight must be a finite number >= 0, got {force_weight!r}")
        self.E = basis(model, roi.dim)
        self.nodes = roi.interface
        self.stats = ObservationStats(roi, forget_half_life)
        self.forget_half_life = self.stats.half_life
        self._prior = EquationErrorEstimator(roi, model, forget_half_life=forget_half_life)
        d = roi.dim
        self._scale = float(np.median(roi.K.diagonal()[node_dofs(self.nodes, d)])) if self.nodes.size else 1.0
        self.reset()

    @property
    def n_observations(self) -> int:
        """Observations taken so far."""
        return self.stats.n_observations

    @property
    def n_unknowns(self) -> int:
        """Values the estimator fits: the spring parameters of every interface node."""
        return self.nodes.size * self.E.shape[0]

    def reset(self) -> None:
        """Forget every observation."""
        self.stats.reset()
        self._prior.reset()

    def discount(self, factor: float) -> None:
        """Scale every stored sum (statistics and prior) by ``factor`` in [0, 1]."""
        self.stats.discount(factor)
        self._prior.discount(factor)

    def admit(self, obs: Observation) -> None:
        """Raise ObservationError when ``obs`` has fewer informative values than the estimator's unknowns, or
        would be one distinct layout too many for its probe set (:mod:`~cbc_ros.core.observations.stats`)."""
        require_information(self.roi, obs, self.n_unknowns, f"oe_{self.model}")
        self.stats.check_room(obs)

    def update(self, u, manipulated=(), layout=None, sigma=None, force=None, sigma_f=None) -> None:
        """Add one observation (an :class:`Observation`, or its arrays, with the probe ``force`` (p, d) N and
        ``sigma_f`` N when measured; validated first: a rejected one changes nothing; all or nothing: a
        failed one too).  The equation-error prior ignores the force."""
        obs = as_observation(self.roi, u, manipulated, layout, sigma, force, sigma_f)
        self.admit(obs)
        prior = self._prior
        before = prior.M, prior.Q, prior.n_observations        # its update makes new arrays
        if obs.layout.full:
            prior.update(obs)
        elif prior._forget != 1.0:
            prior.discount(prior._forget)                      # the prior ages with every observation too
        try:
            self.stats.add(obs)
        except BaseException:
            prior.M, prior.Q, prior.n_observations = before
            raise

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
        for key, groups in self._sets.items():
            m, free = self._set_dofs[key]
            A_f = A[free]
            solve = factorize(A_f[:, free])
            Xf = solve(-A_f[:, m].toarray())
            R = np.zeros_like(Xf)
            for group, Of, Om in groups:
                P = Of @ Xf + Om                                 # observed components of the unit fields
                WE = group.w[:, None] * (P @ group.G - group.H)
                loss += np.sum(P * WE) - np.sum(P * (group.w[:, None] * group.H)) + group.yy
                R += Of.T @ WE
            Lam = np.zeros((n * d, m.size))
            Lam[free] = solve(R)
            X = np.zeros((n * d, m.size))
            X[free] = Xf
            X[m] = np.eye(m.size)
            Li, Xi = Lam[idofs].reshape(-1, d, m.size), X[idofs].reshape(-1, d, m.size)
            gradC += -(Li @ np.swapaxes(Xi, 1, 2) + Xi @ np.swapaxes(Li, 1, 2))
            sums = self._force_sums[key]
            if sums is not None and self._lam_f:              # the probe reaction: S = A_mm + A_mf X_f
                loss_f, dS = misfit(probe_stiffness(A, m, free, Xf), sums)
                loss += self._lam_f * loss_f
                gradC += self._lam_f * (Xi @ dS @ np.swapaxes(Xi, 1, 2))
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
        if not self.stats.groups:
            prior.meta["estimator"] = "output_error (no manipulated observations: equation-error prior)"
            return prior
        d = self.roi.dim
        self._tril = np.tril_indices(d)
        self._norm = self.stats.norm()
        self._lam_f = force_factor(self.stats, self.force_weight)
        self._sets, self._set_dofs, self._force_sums = {}, {}, {}
        for key, groups in self.stats.by_probe().items():
            m, free = node_dofs(np.asarray(key), d), self.stats.free_dofs(np.asarray(key))
            self._set_dofs[key] = (m, free)
            self._force_sums[key] = force_sums(groups)
            ops = [(g, g.operator(d)) for g in groups]
            self._sets[key] = [(g, O[:, free], O[:, m].toarray()) for g, O in ops]
        self._x0 = self._params(prior.blocks) if self._prior.n_observations else self._uniform_start()
        x_init = self._x0
        bounds = [(_FLOOR, None)] * x_init.size if self.model == "diag" else None
        res = so.minimize(self._loss, x_init, jac=True, method="L-BFGS-B", bounds=bounds,
                          options={"maxiter": self.max_iter, "ftol": 1e-12, "gtol": 1e-10})
        meta = {"estimator": "output_error", "n_observations": self.n_observations, "iterations": int(res.nit),
                "converged": bool(res.success), "loss": float(res.fun), "force_factor": self._lam_f,
                "force_observations": int(sum(g.nf for g in self.stats.groups.values())),
                "rank_deficient_nodes": prior.meta["rank_deficient_nodes"] if self._prior.n_observations else []}
        return Compliance(self.nodes, self._blocks(res.x), self.model, meta)

    def _uniform_start(self) -> np.ndarray:
        """Without a full-field prior: equal springs at the best of a few scales (of the ROI's stiffness)."""
        n, d = self.nodes.size, self.roi.dim
        best = None
        for s in 10.0 ** np.arange(-3.0, 1.5, 1.0):
            x = self._params(np.broadcast_to(s * self._scale * np.eye(d), (n, d, d)).copy())
            self._x0 = x
            loss = self._loss(x)[0]
            if best is None or loss < best[0]:
                best = (loss, x)
        return best[1]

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
        return {"estimator": "output_error", "model": self.model, "nodes": self.nodes.tolist(),
                "n_observations": self.n_observations, "sets": self.stats.state(), "prior": self._prior.state(),
                "forget_half_life": self.forget_half_life}

    def load_state(self, state: dict) -> None:
        """Restore :meth:`state` output; raises ValueError naming the bad field and changes nothing then."""
        for key in ("estimator", "model", "nodes", "n_observations", "sets", "prior"):
            if key not in state:
                raise ValueError(f"output-error state lacks the field '{key}'")
        if state["estimator"] != "output_error" or state["model"] != self.model or \
                not np.array_equal(np.asarray(state["nodes"], np.int64), self.nodes):
            raise ValueError("saved estimator state is for another model or interface node set")
        h = state.get("forget_half_life", self.forget_half_life)
        stats = ObservationStats(self.roi, h, self.stats.max_layouts)
        stats.load_state(state["sets"], state["n_observations"])
        prior = EquationErrorEstimator(self.roi, self.model, forget_half_life=h)
        prior.load_state(state["prior"])
        self.stats, self._prior, self.forget_half_life = stats, prior, stats.half_life
