"""Output-error fit of a coupled compliance: non-negative moduli of condensed virtual paddings.

The model is ``C(w) = P^T (sum_k w_k C_k) P`` over the dictionary of :mod:`.padding` (each ``C_k``
symmetric PSD on the compliance's c DOFs, ``P`` the restriction from the ROI's DOFs, the identity on the
interface DOFs below :data:`~cbc_ros.core.scene.surface.MAX_NODES` interface nodes; ``w_k >= 0`` in Pa), so every
estimate is symmetric PSD and couples interface nodes as tissue does.  The weights are chosen, as in
:mod:`.output_error`, so that the ROI model driven by the observed probe displacements reproduces the
observed fields (displacement space: no derivative of noisy data is taken), from the same streamed
per-probe-set statistics ``G_s = sum g g^T``, ``H_s = sum u~ g^T``.

Observations may cover any subset of the ROI, at nodes or between them (:mod:`cbc_ros.core.observations.layout`): ``O``
interpolates the observed components from the nodal field and ``w`` weighs them, ``O_f`` / ``O_m`` its
columns at the free / probe DOFs.  The ROI is reduced once per probe set onto the compliance's c DOFs,
never assembled with a dense block (Woodbury): with free DOFs f, probe DOFs m, ``A = K_ff + a P_f^T P_f`` (``a`` > 0 keeps A positive definite
where K_ff alone has rigid modes), ``Z = A^-1 P_f^T`` (one sparse factorisation and c solves),
``X0 = -A^-1 (K_fm + a P_f^T P_m)``, ``S = P_f Z`` and ``V0 = P_f X0 + P_m``.  The coarse displacements of the
unit probe fields are ``V = V0 - S W`` with ``W = (C - a I) V``, the fields ``X = X0 - Z W``.  With the
coarse DOFs a that the free DOFs reach (j: read only at the probe) this is the SPD system
``(S_aa^-1 - a I + C_aa) V_a = S_aa^-1 V0_a - C_aj V0_j``, and the output error is, up to a constant,
``|La - B (V0_a - V_a) Gh|^2`` with ``G = Gh Gh^T``, ``B = Lt S_aa^-1``, ``Lt^T Lt = Zo^T Zo`` for
``Zo = w^1/2 O_f Z_a`` (per probe set and layout) and ``La`` the projection onto Zo's range of the residual
of the reference fields, ``w^1/2 ((O_f X0 + O_m) Gh - H Gi)``: every loss evaluation is one c x c Cholesky
factorisation, whatever the ROI's size.  The fit is a bounded Gauss-Newton
(:func:`~cbc_ros.core.linalg.gauss_newton.bounded_gauss_newton`), its Jacobian ``-B (S_aa^-1 - a I + C_aa)^-1
(C_k V Gh)_a`` per modulus.  A few dozen weights against thousands of observed displacements: the fit is well
determined by the d independent fields of a single probe node, and noise averages out instead of being fitted.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ..linalg.gauss_newton import bounded_gauss_newton
from ..linalg.solve import SolveError, factorize, node_dofs
from ..observations.layout import Observation, as_observation, require_information
from ..observations.stats import ObservationStats
from ..scene.model import RoiModel
from ..scene.surface import MAX_NODES
from .compliance import CoupledCompliance
from .padding import THICKNESSES, cached_basis, label_key

log = logging.getLogger(__name__)

_GEOMETRY_SETS = 8   # probe sets whose reduction (one sparse factorisation and c solves each) is kept ...
_GEOMETRY_BYTES = 1 << 30   # ... within this many bytes per cache (the newest entry is always kept: at a
                            # 2.5 mm ROI one probe set's Z alone takes 0.4 GB)
_RTOL = 1e-5         # a Gauss-Newton step that lowers the loss by less than this fraction of it ends the fit
_FLOOR = 1e-6        # smallest weight, in units of the ROI's mean modulus: K + C stays positive definite
_CEIL = 1e6          # largest weight (bone against soft tissue): data that no finite exterior explains (a
                     # probe whose displacement does not spread) cannot drive K + C to round-off


class PaddingEstimator:
    """Streaming estimate of a coupled compliance (padding moduli) on ``roi.interface``.

    thicknesses: padding thicknesses as fractions of the ROI's median extent; max_iter: bound on the
    Gauss-Newton iterations (a fit that reaches it says so: ``meta['converged']`` false); max_nodes: moving
    interface nodes above which the padding is built on a coarse surface (:mod:`~cbc_ros.core.scene.surface`);
    forget_half_life: observations after which an observation's weight halves (0: never;
    :mod:`cbc_ros.core.observations.stats`).  The
    basis is built on first use (a few seconds for a 3D ROI of a few hundred interface nodes).
    """

    model = "coupled"
    partial = True

    def __init__(self, roi: RoiModel, thicknesses=THICKNESSES, max_iter: int = 200, max_nodes: int = MAX_NODES,
                 forget_half_life: float = 0.0):
        self.roi, self.thicknesses, self.max_iter, self.max_nodes = roi, tuple(thicknesses), max_iter, max_nodes
        self._stats = ObservationStats(roi, forget_half_life)
        self.forget_half_life = self._stats.half_life
        self._basis = self._mats = self._last = None
        self._geometry_cache, self._layout_cache = {}, {}
        self._E = _mean_modulus(roi)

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
        """The padding dictionary (:class:`~cbc_ros.core.cbc.padding.PaddingBasis`), built once."""
        if self._basis is None:
            self._basis = cached_basis(self.roi, self.thicknesses, self.max_nodes)
            self._mats = self._basis.mats
            self._alpha = self._E * float(np.median(np.diagonal(self._mats, axis1=1, axis2=2).mean(axis=0)))
            self._P = self._basis.restriction if self._basis.restriction is not None else \
                _selection(node_dofs(self._basis.nodes, self.roi.dim), self.roi.mesh.n_dofs)
        return self._basis

    def reset(self) -> None:
        """Forget every observation (the basis is kept)."""
        self._stats.reset()

    def discount(self, factor: float) -> None:
        """Scale every stored sum by ``factor`` in [0, 1]: the past observations weigh that much less."""
        self._stats.discount(factor)

    @property
    def n_unknowns(self) -> int:
        """Values the estimator fits: its moduli (builds the basis on first use)."""
        return len(self.basis.labels)

    def admit(self, obs: Observation) -> None:
        """Raise ObservationError when ``obs`` has fewer informative values than the estimator's moduli (a
        partial observation builds the basis, if not yet built, to count them), or when it would be one
        distinct layout too many for its probe set (:mod:`~cbc_ros.core.observations.stats`)."""
        require_information(self.roi, obs, 0 if obs.layout.full else self.n_unknowns, "oe_padding")
        self._stats.check_room(obs)

    def update(self, u, manipulated=(), layout=None, sigma=None, force=None, sigma_f=None) -> None:
        """Add one observation (an :class:`Observation`, or its arrays; validated first, all or nothing: a
        rejected or failed one changes nothing).  A probe ``force`` (and ``sigma_f``) is kept in the
        statistics (``GF``, ``HF``, ``ff``, ``nf`` of :class:`~cbc_ros.core.observations.stats.Group`, saved
        in :meth:`state`); this fit (``oe_padding_plain``) does not use it, the default
        (:class:`~.series_fit.SeriesPaddingEstimator`) does."""
        obs = as_observation(self.roi, u, manipulated, layout, sigma, force, sigma_f)
        self.admit(obs)
        self._stats.add(obs)

    # -- per probe set: the ROI reduced onto the compliance's DOFs ------------------------------------
    def _geometry(self, key):
        """What one probe set's reduction needs beyond the statistics (kept for ``_GEOMETRY_SETS`` sets
        within ``_GEOMETRY_BYTES``):
        ``(free, m, Z_a, X0, a, j, D, Sinv, q, V0)`` (module docstring) with ``A = K_ff + alpha P_f^T P_f``,
        ``Z = A^-1 P_f^T``, ``X0 = -A^-1 (K_fm + alpha P_f^T P_m)``, ``S = P_f Z``, ``V0 = P_f X0 + P_m``,
        ``D = S_aa^-1 - alpha I``, ``q = S_aa^-1 V0_a``."""
        hit = _hit(self._geometry_cache, key)
        if hit is not None:
            return hit
        d, K, P, alpha = self.roi.dim, self.roi.K, self._P, self._alpha
        m = node_dofs(np.asarray(key), d)
        free = self._stats.free_dofs(np.asarray(key))
        Pf, Pm = P[:, free], P[:, m]
        K_f = K[free]
        solve = factorize((K_f[:, free] + alpha * (Pf.T @ Pf)).tocsc(), coords=self.roi.mesh.points[free // d])
        Z = solve(Pf.T.toarray())
        X0 = solve(-(K_f[:, m] + alpha * (Pf.T @ Pm)).toarray())
        S = Pf @ Z
        S = 0.5 * (S + S.T)
        a = np.flatnonzero(np.abs(S).max(axis=1) > 0)                # j: coarse DOFs read only at the probe
        j = np.setdiff1d(np.arange(len(S)), a)
        Sinv = sla.cho_solve(sla.cho_factor(S[np.ix_(a, a)]), np.eye(a.size))
        Sinv = 0.5 * (Sinv + Sinv.T)
        V0 = Pf @ X0 + Pm.toarray()
        entry = (free, m, np.ascontiguousarray(Z[:, a]), X0, a, j, Sinv - alpha * np.eye(a.size), Sinv,
                 Sinv @ V0[a], V0)
        _keep(self._geometry_cache, key, entry)
        return entry

    def _observed(self, group):
        """One layout's view of a probe set's reduction (kept as the probe sets' reductions are):
        ``(Of, Om, wh, B, proj)`` with ``Zo = w^1/2 O_f Z_a``, ``Lt^T Lt = Zo^T Zo``, ``B = Lt S_aa^-1``
        and ``proj`` such that ``proj Zo^T`` projects onto Zo's range (Zo itself is not kept: ``Zo^T x =
        Z_a^T O_f^T w^1/2 x``)."""
        free, m, Za, *_, Sinv, _, _ = self._geometry(group.key[0])
        hit = _hit(self._layout_cache, group.key)
        if hit is not None:
            return hit
        O = group.operator(self.roi.dim)
        Of, Om = O[:, free], O[:, m].toarray()
        wh = np.sqrt(group.w)
        Zo = wh[:, None] * (Of @ Za)
        w, Q = np.linalg.eigh(Zo.T @ Zo)
        ok = w > 1e-12 * max(w.max(initial=0.0), 1e-300)
        Lt = np.sqrt(w[ok])[:, None] * Q[:, ok].T
        proj = Q[:, ok].T / np.sqrt(w[ok])[:, None]                  # La = proj Zo^T R0
        entry = (Of, Om, wh, Lt @ Sinv, proj)
        _keep(self._layout_cache, group.key, entry)
        return entry

    def _reduce(self, group):
        """The small matrices of one group (module docstring): ``(a, j, D, B, La, q, V0, Gh, const)``."""
        free, m, Za, X0, a, j, D, Sinv, q, V0 = self._geometry(group.key[0])
        Of, Om, wh, B, proj = self._observed(group)
        lam, U = np.linalg.eigh(group.G)
        keep = lam > 1e-12 * max(lam.max(), 1e-300)
        Gh, Gi = U[:, keep] * np.sqrt(lam[keep]), U[:, keep] / np.sqrt(lam[keep])
        HGi = wh[:, None] * (group.H @ Gi)
        R0 = wh[:, None] * ((Of @ X0 + Om) @ Gh) - HGi
        La = proj @ (Za.T @ (Of.T @ (wh[:, None] * R0)))
        const = float(np.sum(R0 * R0) - np.sum(La * La) - np.sum(HGi * HGi) + group.yy)
        return (a, j, D, B, La, q, V0, Gh, const)

    def _evaluate(self, theta, jacobian: bool):
        """Residual (and its Jacobian in theta) of every probe set, stacked and scaled by 1/sqrt(norm):
        ``r = La - B (V0_a - V_a) Gh`` with ``(S_aa^-1 - alpha I + C_aa) V_a = S_aa^-1 V0_a - C_aj V0_j``.
        The factorisations of the last theta are kept: its Jacobian, asked for after its residual (an
        accepted Gauss-Newton step), costs no second factorisation."""
        key = theta.tobytes()
        if self._last is None or self._last[0] != key:
            C = self._E * np.tensordot(theta, self._mats, 1)
            solved = []
            for a, j, D, B, La, q, V0, Gh, _ in self._fit_sets:
                whole = j.size == 0
                try:
                    factor = sla.cho_factor(D + (C if whole else C[np.ix_(a, a)]), check_finite=False)
                except np.linalg.LinAlgError:
                    raise SolveError("K + C is not positive definite for a padding weight vector") from None
                rhs = q if whole else q - C[np.ix_(a, j)] @ V0[j]
                solved.append((factor, sla.cho_solve(factor, rhs, check_finite=False)))
            self._last = (key, solved)
        solved = self._last[1]
        scale = 1.0 / np.sqrt(self._norm)
        res = [(La - B @ ((V0[a] - Va) @ Gh)).ravel()
               for (a, j, D, B, La, q, V0, Gh, _), (_, Va) in zip(self._fit_sets, solved)]
        if not jacobian:
            return np.concatenate(res) * scale, None
        jac = []
        for (a, j, D, B, La, q, V0, Gh, _), (factor, Va) in zip(self._fit_sets, solved):
            V = V0.copy()
            V[a] = Va
            CY = self._mats @ (V @ Gh)                                   # (k, c, r): C_k V Gh
            if j.size:
                CY = CY[:, a]
            k, c, r = CY.shape
            T = sla.cho_solve(factor, CY.transpose(1, 0, 2).reshape(c, k * r), check_finite=False)
            J = -self._E * (B @ T).reshape(-1, k, r)
            jac.append(J.transpose(0, 2, 1).reshape(-1, k))
        return np.concatenate(res) * scale, np.concatenate(jac) * scale

    def _loss(self, theta) -> float:
        """The normalised output error at ``theta`` (the sum of squares the fit minimises, plus constants)."""
        r, _ = self._evaluate(theta, False)
        return float(r @ r) + self._offset

    # -- fitting -------------------------------------------------------------------------------------
    def estimate(self) -> CoupledCompliance:
        """Fit the padding moduli to the accumulated statistics (bounded Gauss-Newton on the moduli,
        :mod:`~cbc_ros.core.linalg.gauss_newton`); raises ValueError with no probe observation (nothing
        determines the moduli then)."""
        if not self._stats.groups:
            raise ValueError("the padding estimator needs at least one observation with manipulated nodes")
        basis = self.basis
        self._norm = self._stats.norm()
        self._fit_sets = [self._reduce(group) for groups in self._stats.by_probe().values() for group in groups]
        self._last = None
        self._offset = sum(entry[-1] for entry in self._fit_sets) / self._norm
        theta, iterations, converged = bounded_gauss_newton(self._evaluate, self._start(len(basis.labels)),
                                                            _FLOOR, _CEIL, _RTOL, self.max_iter, self._offset)
        weights = self._E * theta
        meta = {"estimator": "padding", "n_observations": self.n_observations, "iterations": iterations,
                "converged": converged, "loss": self._loss(theta),
                "weights_Pa": {label_key(lb): float(w) for lb, w in zip(basis.labels, weights)},
                "rank_deficient_nodes": []}
        return basis.compliance(weights, self.roi.dim, meta)

    def _start(self, k: int) -> np.ndarray:
        """Equal weights at the best of a few overall scales (the loss is far from convex in the scale)."""
        scales = 10.0 ** np.arange(-3.0, 1.5, 1.0)
        losses = [self._loss(np.full(k, s / k)) for s in scales]
        return np.full(k, scales[int(np.argmin(losses))] / k)

    # -- persistence ---------------------------------------------------------------------------------
    def state(self) -> dict:
        """JSON-ready sufficient statistics; :meth:`load_state` restores them exactly."""
        return {"estimator": "padding", "thicknesses": list(self.thicknesses),
                "n_observations": self.n_observations, "sets": self._stats.state(),
                "forget_half_life": self.forget_half_life}

    def load_state(self, state: dict) -> None:
        """Restore :meth:`state` output; raises ValueError naming the bad field and changes nothing then."""
        if "stats" in state and "sets" not in state:                # the form before observation layouts
            state = {**state, "sets": state["stats"].get("sets"), "n_observations": state["stats"].get("n_observations")}
        for key in ("estimator", "thicknesses", "n_observations", "sets"):
            if state.get(key) is None:
                raise ValueError(f"padding estimator state lacks the field '{key}'")
        if state["estimator"] != "padding" or tuple(state["thicknesses"]) != self.thicknesses:
            raise ValueError("saved estimator state is for another estimator or padding thicknesses")
        stats = ObservationStats(self.roi, state.get("forget_half_life", self.forget_half_life),
                                 self._stats.max_layouts)
        stats.load_state(state["sets"], state["n_observations"])
        self._stats, self.forget_half_life = stats, stats.half_life


def _hit(cache: dict, key):
    """The entry of ``key`` in an LRU ``cache``, made the most recently used; None if absent."""
    if key not in cache:
        return None
    cache[key] = cache.pop(key)
    return cache[key]


def _keep(cache: dict, key, entry) -> None:
    """Add ``entry`` to an LRU ``cache`` of at most ``_GEOMETRY_SETS`` entries and ``_GEOMETRY_BYTES``
    bytes, evicting the least recently used first (the new entry stays, whatever its size)."""
    cache[key] = entry
    while len(cache) > 1 and (len(cache) > _GEOMETRY_SETS or sum(map(_nbytes, cache.values())) > _GEOMETRY_BYTES):
        cache.pop(next(iter(cache)))


def _nbytes(entry) -> int:
    """Bytes held by the arrays of a cache entry (dense and sparse)."""
    total = 0
    for a in entry:
        if sp.issparse(a):
            total += a.data.nbytes + getattr(a, "indices", a.data).nbytes + getattr(a, "indptr", a.data).nbytes
        elif isinstance(a, np.ndarray):
            total += a.nbytes
    return total


def _mean_modulus(roi: RoiModel) -> float:
    """Mean Young's modulus over the ROI's own cells (materials of the scene with no ROI cell do not count)."""
    labels = roi.mesh.labels
    return float(np.mean([roi.materials[int(k)].E for k in labels])) if labels.size else 1.0


def _selection(dofs: np.ndarray, n: int) -> sp.csr_matrix:
    """The rows of the identity at ``dofs``: a restriction that reads those DOFs."""
    return sp.csr_matrix((np.ones(dofs.size), (np.arange(dofs.size), dofs)), shape=(dofs.size, n))
