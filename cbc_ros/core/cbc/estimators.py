"""The paper's equation-error estimators of node-wise compliance (``diag`` and ``block``), streaming.

With no load on unmanipulated nodes, ``(K + C) u = 0`` on their rows, so at interface node i
``C_i u_i = b_i`` with ``b = -K u`` (paper, eq. 5-7).  C_i is parametrised as ``sum_q theta_q E_q`` with
symmetric basis matrices E_q: ``diag`` (d unknowns) or ``block`` (d (d + 1) / 2 unknowns: the diagonal, then
the off-diagonal pairs (0,1) in 2D; (0,1), (0,2), (1,2) in 3D).  The least-squares problem of one node depends
on the observations only through ``M = sum u u^T`` and ``Q = sum u b^T``: its normal matrix is
``N_qr = tr(E_q E_r M)`` and right-hand side ``h_q = tr(E_q Q)``.  Accumulating M and Q makes the estimator
streaming, and ``theta = pinv(N) h`` is exactly the paper's pseudo-inverse (minimum-norm) answer.

The estimate is kept PSD, as the true C is: ``diag`` clips negative springs (exact: its problem separates),
``block`` minimises the same objective over PSD blocks by accelerated projected gradient.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..observations.layout import (Observation, ObservationError, as_observation, check_observation, missing_nodes,
                                   require_information)
from ..observations.stats import forget_factor
from ..scene.model import RoiModel
from .compliance import Compliance, project_psd

log = logging.getLogger(__name__)


def basis(model: str, d: int) -> np.ndarray:
    """Symmetric basis matrices E_q of a node's compliance block, shape (p, d, d)."""
    mats = []
    for a in range(d):
        e = np.zeros((d, d))
        e[a, a] = 1.0
        mats.append(e)
    if model == "block":
        for a in range(d):
            for b in range(a + 1, d):
                e = np.zeros((d, d))
                e[a, b] = e[b, a] = 1.0
                mats.append(e)
    elif model != "diag":
        raise ValueError(f"model must be 'diag' or 'block', got {model!r}")
    return np.stack(mats)


class EquationErrorEstimator:
    """Streaming least-squares estimate of node-wise compliance on ``roi.interface`` (paper II-B).

    model: 'diag' or 'block'; psd: keep every block PSD (recommended: the true C is PSD).  K is applied to
    the observed field, so every observation must give every ROI node's displacement (``partial`` false);
    per-point ``sigma`` weights each node's equations by 1 / sigma^2; probe forces are accepted and ignored
    (:meth:`update`); forget_half_life: observations after which an observation's weight in M and Q halves
    (0: never; :func:`~cbc_ros.core.observations.stats.forget_factor`).
    """

    partial = False

    def __init__(self, roi: RoiModel, model: str = "diag", psd: bool = True, rcond: float = 1e-10,
                 forget_half_life: float = 0.0):
        self.roi, self.model, self.psd, self.rcond = roi, model, psd, rcond
        self._forget, self.forget_half_life = forget_factor(forget_half_life), float(forget_half_life)
        self.E = basis(model, roi.dim)
        self.nodes = roi.interface
        self.reset()

    def reset(self) -> None:
        """Forget every observation."""
        n, d = self.nodes.size, self.roi.dim
        self.M = np.zeros((n, d, d))
        self.Q = np.zeros((n, d, d))
        self.n_observations = 0

    @property
    def n_unknowns(self) -> int:
        """Values the estimator fits: the basis coefficients of every interface node."""
        return self.nodes.size * self.E.shape[0]

    def admit(self, obs: Observation) -> None:
        """Raise ObservationError when ``obs`` is not a full field (K cannot be applied to it)."""
        n = self.roi.mesh.n_nodes
        if not obs.layout.full:
            lack = missing_nodes(obs, n)
            detail = f"{lack.size} missing (first: {lack[:10].tolist()})" if lack.size else \
                "every node is given but not in node order with node points only"
            raise ObservationError(f"the equation-error estimator needs every ROI node's displacement in node "
                                   f"order: the ROI has {n} nodes, {detail}; use an output-error estimator "
                                   "(oe_padding, oe_diag, oe_block) for partial observations")
        require_information(self.roi, obs, 1, "the equation-error estimator")   # per node: pinv

    def update(self, u, manipulated=(), layout=None, sigma=None, force=None, sigma_f=None) -> None:
        """Add one observation (an :class:`Observation`, or its arrays; validated first, all or nothing: a
        rejected or failed one changes nothing).  A probe ``force`` (and ``sigma_f``) is validated and then
        ignored: the equation-error fit drops the probe's rows (paper, II-B), the only ones a force enters."""
        obs = as_observation(self.roi, u, manipulated, layout, sigma, force, sigma_f)
        self.admit(obs)
        b = -(self.roi.K @ obs.u.ravel()).reshape(obs.u.shape)
        keep = (~np.isin(self.nodes, obs.manipulated)).astype(float)
        if obs.sigma is not None:
            keep = keep / obs.sigma[self.nodes] ** 2
        ui, bi = obs.u[self.nodes], b[self.nodes]
        f = self._forget                         # forgetting: the past weighs f, applied with the new one
        M = f * self.M + keep[:, None, None] * np.einsum("na,nb->nab", ui, ui)
        Q = f * self.Q + keep[:, None, None] * np.einsum("na,nb->nab", ui, bi)
        if not (np.isfinite(M).all() and np.isfinite(Q).all()):
            raise ObservationError("the observation would make the statistics non-finite; it is not taken in")
        self.M, self.Q = M, Q                    # new arrays: a caller's reference to the old ones stays valid
        self.n_observations += 1

    def discount(self, factor: float) -> None:
        """Scale M and Q by ``factor`` in [0, 1]: the past observations weigh that much less."""
        if not 0.0 <= factor <= 1.0:
            raise ValueError(f"discount factor must be in [0, 1], got {factor!r}")
        self.M, self.Q = self.M * factor, self.Q * factor     # new arrays, as update

    def normal_equations(self):
        """Per-node normal matrices N (n, p, p) and right-hand sides h (n, p)."""
        N = np.einsum("qab,rbc,nca->nqr", self.E, self.E, self.M)
        h = np.einsum("qab,nba->nq", self.E, self.Q)
        return N, h

    def estimate(self) -> Compliance:
        """The current compliance; ``meta`` reports rank-deficient and PSD-clipped nodes."""
        N, h = self.normal_equations()
        p = self.E.shape[0]
        scale = np.abs(N).max(axis=(1, 2), initial=0.0)
        sv = np.linalg.svd(N, compute_uv=False) if len(N) else np.zeros((0, p))
        rank = np.sum(sv > self.rcond * np.maximum(scale, 1e-300)[:, None], axis=1)
        theta = np.einsum("nqr,nr->nq", np.linalg.pinv(N, rcond=self.rcond), h) if len(N) else np.zeros((0, p))
        blocks = np.einsum("nq,qab->nab", theta, self.E)
        clipped = np.zeros(len(blocks), bool)
        if self.psd and len(blocks):
            clipped = np.linalg.eigvalsh(blocks).min(axis=1) < 0
            if clipped.any():
                blocks[clipped] = self._psd_fit(blocks[clipped], clipped)
        deficient = self.nodes[rank < p]
        if deficient.size:
            log.info("%d of %d interface nodes are rank-deficient", deficient.size, self.nodes.size)
        meta = {"estimator": "equation_error", "n_observations": self.n_observations,
                "rank_deficient_nodes": deficient.tolist(), "psd_clipped_nodes": self.nodes[clipped].tolist()}
        return Compliance(self.nodes, blocks, self.model, meta)

    def _psd_fit(self, start, which, iters: int = 300):
        """Minimise tr(C C M) - 2 tr(C Q) over PSD C (diag: clip; block: FISTA with eigen projection)."""
        if self.model == "diag":
            return np.clip(start, 0.0, None)
        M, Q = self.M[which], self.Q[which]
        Qs = Q + np.swapaxes(Q, 1, 2)
        L = 2 * np.linalg.eigvalsh(M)[:, -1][:, None, None]
        L = np.where(L > 0, L, 1.0)
        x = y = project_psd(start)
        t = 1.0
        for _ in range(iters):
            grad = y @ M + M @ y - Qs
            x_new = project_psd(y - grad / L)
            t_new = 0.5 * (1 + np.sqrt(1 + 4 * t * t))
            y = x_new + (t - 1) / t_new * (x_new - x)
            x, t = x_new, t_new
        return x

    def state(self) -> dict:
        """Sufficient statistics for saving; :meth:`load_state` restores them."""
        return {"M": self.M.tolist(), "Q": self.Q.tolist(), "n_observations": self.n_observations,
                "model": self.model, "nodes": self.nodes.tolist(), "forget_half_life": self.forget_half_life}

    def load_state(self, state: dict) -> None:
        """Restore :meth:`state` output (raises ValueError when it does not match this ROI)."""
        missing = [k for k in ("M", "Q", "n_observations", "model", "nodes") if k not in state]
        if missing:
            raise ValueError(f"saved estimator state lacks field(s) {missing}")
        nodes = np.asarray(state["nodes"], np.int64)
        if state["model"] != self.model or not np.array_equal(nodes, self.nodes):
            raise ValueError("saved estimator state is for another model or interface node set")
        shape = self.M.shape
        arrays = {}
        for name in ("M", "Q"):
            a = np.asarray(state[name], float)
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise ValueError(f"field {name!r} of the saved estimator state must be finite with shape {shape}, "
                                 f"got {a.shape}")
            arrays[name] = a
        h = float(state.get("forget_half_life", self.forget_half_life))
        self._forget = forget_factor(h)
        self.forget_half_life = h
        self.M, self.Q, self.n_observations = arrays["M"], arrays["Q"], int(state["n_observations"])
