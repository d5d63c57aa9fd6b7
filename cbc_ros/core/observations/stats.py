"""Streamed statistics of observations, grouped by probe set, layout and weights (the output-error
estimators' sufficient statistics: :mod:`.layout`, module docstring).

Each distinct layout (and weighting) of a probe set is one group, and every fit visits every group (the
padding fit factorises one small matrix and keeps one reduction per group), so distinct layouts cost time
and memory that identical ones do not: 1,000 marker layouts took one batch fit to 57 s and an estimator to
4.6 GiB.  A probe set holds at most ``max_layouts`` groups (:data:`MAX_LAYOUTS`); an observation that would
open one more is refused with an :class:`~.layout.ObservationError` naming the probe set and the cap, the
statistics unchanged (merging is not possible: observations on different points share no statistics).
The statistics then hold at most ``max_layouts`` times :meth:`ObservationStats.group_bytes_bound` bytes per
probe set (:meth:`ObservationStats.nbytes` counts them), and a fit's cost per probe set is at most
``max_layouts`` groups.

Forgetting: with a half-life h > 0 (in observations) every stored sum is scaled by
``lambda = 2^(-1/h)`` (:func:`forget_factor`) before a new observation is added, so an observation of age
a (0 for the newest) weighs ``lambda^a``; h = 0 keeps every observation at weight 1 (no scaling at all).
:meth:`ObservationStats.discount` scales every sum once (a detected change down-weights the past).
"""
from __future__ import annotations

import hashlib

import numpy as np
import scipy.sparse as sp

from ..fem.locate import Locator
from ..linalg.solve import node_dofs
from ..scene.model import RoiModel
from .layout import (Layout, Observation, ObservationError, check_observation, full_layout, informative_rows,
                     make_layout)

MAX_LAYOUTS = 64     # distinct layouts (groups) held per probe set; a tracker with occlusions needs a few


def forget_factor(half_life: float) -> float:
    """``lambda = 2^(-1/half_life)``, the factor applied to the stored sums per new observation (1.0 for a
    half-life of 0: no forgetting); raises ValueError naming the value unless it is finite and >= 0."""
    h = float(half_life)
    if not np.isfinite(h) or h < 0:
        raise ValueError(f"forget_half_life must be a finite number >= 0 (0: no forgetting), got {half_life!r}")
    return 1.0 if h == 0 else float(2.0 ** (-1.0 / h))


def group_key(obs: Observation) -> tuple:
    """``(probe set, layout key, sigma digest)``: observations with equal keys share their statistics."""
    skey = b"" if obs.sigma is None else obs.sigma.tobytes()
    return tuple(obs.manipulated.tolist()), obs.layout.key, hashlib.sha1(skey).digest()


class Group:
    """The statistics of the observations that share a probe set, a layout and weights (``key``, see
    :func:`group_key`): ``G = sum g g^T`` (p d x p d), ``H = sum y g^T`` over the informative rows
    (r d x p d), ``yy = sum y^T w y``; over those that carry a probe force f (p d), weighted by
    ``w_f = 1 / sigma_f^2`` (1 without sigma_f): ``GF = sum w_f g g^T``, ``HF = sum w_f f g^T`` (q x q),
    ``ff = sum w_f f.f``, ``nf`` of them, ``nf_sigma`` of those with a sigma_f."""

    def __init__(self, key, manipulated, layout: Layout, sigma, rows: np.ndarray, d: int):
        self.key, self.manipulated, self.layout, self.sigma, self.rows = key, manipulated, layout, sigma, rows
        w = np.ones(rows.size) if sigma is None else 1.0 / sigma[rows] ** 2
        self.w = np.repeat(w, d)
        q = manipulated.size * d
        self.G, self.H, self.yy, self.count = np.zeros((q, q)), np.zeros((rows.size * d, q)), 0.0, 0
        self.GF, self.HF, self.ff, self.nf, self.nf_sigma = np.zeros((q, q)), np.zeros((q, q)), 0.0, 0, 0

    @property
    def nbytes(self) -> int:
        """Bytes of the group's arrays, its layout's included."""
        W = self.layout.W
        return sum(a.nbytes for a in (self.G, self.H, self.GF, self.HF, self.w, self.rows, self.layout.node,
                                      self.layout.points, W.data, W.indices, W.indptr))

    def add(self, y: np.ndarray, g: np.ndarray, factor: float = 1.0, f: np.ndarray | None = None,
            sigma_f: float | None = None) -> None:
        """Take in one observation's informative values ``y``, probe displacements ``g`` and probe force ``f``
        (q,) or None (with ``sigma_f``), every stored sum first scaled by ``factor`` (forgetting); all or
        nothing: ValueError, the group unchanged, if the sums would not be finite."""
        G = factor * self.G + np.outer(g, g)
        H, yy = factor * self.H + np.outer(y, g), factor * self.yy + float(y @ (self.w * y))
        GF, HF, ff = factor * self.GF, factor * self.HF, factor * self.ff
        if f is not None:
            w_f = 1.0 if sigma_f is None else 1.0 / sigma_f ** 2
            GF, HF, ff = GF + w_f * np.outer(g, g), HF + w_f * np.outer(f, g), ff + w_f * float(f @ f)
        if not all(np.isfinite(a).all() for a in (G, H, yy, GF, HF, ff)):
            raise ValueError("the observation would make the statistics non-finite; it is not taken in")
        self.G, self.H, self.yy, self.GF, self.HF, self.ff = G, H, yy, GF, HF, ff
        self.count += 1
        if f is not None:
            self.nf += 1
            self.nf_sigma += sigma_f is not None

    def scale(self, factor: float) -> None:
        """Multiply every sum by ``factor`` (the observation counts stay counts)."""
        self.G, self.H, self.yy = self.G * factor, self.H * factor, self.yy * factor   # new arrays, as add
        self.GF, self.HF, self.ff = self.GF * factor, self.HF * factor, self.ff * factor

    def operator(self, d: int) -> sp.csr_matrix:
        """The informative rows of the layout, DOF by DOF: (r d) x (n d), ``O u`` = observed components."""
        return sp.kron(self.layout.W[self.rows], sp.identity(d), format="csr")


class ObservationStats:
    """Streamed, grouped statistics of observations on ``roi`` (module docstring): :attr:`groups` maps
    :func:`group_key` to a :class:`Group`; observations without a probe count only.  half_life: in
    observations, 0 for none (module docstring)."""

    def __init__(self, roi: RoiModel, half_life: float = 0.0, max_layouts: int = MAX_LAYOUTS):
        self.roi, self.max_layouts = roi, int(max_layouts)
        self.forget = forget_factor(half_life)
        self.half_life = float(half_life)
        self.reset()

    def reset(self) -> None:
        self.groups: dict = {}
        self.n_observations = 0

    def add(self, obs: Observation, rows: np.ndarray | None = None) -> None:
        """Take in ``obs`` after scaling the stored sums by the forgetting factor, if any; all or nothing (a
        ValueError leaves the statistics as they were, unscaled)."""
        if obs.manipulated.size:                 # no probe: the model predicts zero; nothing to fit
            group = self._group(obs, rows, keep=False)
            force = getattr(obs, "force", None)
            group.add(obs.u[group.rows].ravel(), obs.g.ravel(), self.forget,
                      None if force is None else np.asarray(force, float).ravel(), getattr(obs, "sigma_f", None))
            if self.forget != 1.0:
                for other in self.groups.values():
                    if other is not group:
                        other.scale(self.forget)
            self.groups[group.key] = group
        elif self.forget != 1.0:
            self.discount(self.forget)
        self.n_observations += 1

    def check_room(self, obs: Observation) -> None:
        """Raise ObservationError if ``obs`` would open a group beyond ``max_layouts`` for its probe set."""
        if obs.manipulated.size:
            self._room(group_key(obs))

    def _room(self, key) -> None:
        if key in self.groups:
            return
        held = sum(1 for k in self.groups if k[0] == key[0])
        if held >= self.max_layouts:
            raise ObservationError(f"probe set {list(key[0])} already holds {held} distinct observation layouts "
                                   f"(max_layouts {self.max_layouts}): one with another layout is refused; observe "
                                   "the same points each time, or reset the estimator")

    def nbytes(self) -> int:
        """Bytes held by every group's arrays (see the module docstring for the bound)."""
        return sum(g.nbytes for g in self.groups.values())

    def group_bytes_bound(self, k: int, p: int) -> int:
        """Most bytes one group of a ``k``-point layout with ``p`` probe nodes holds: ``G``, ``GF``, ``HF``
        (q x q each, q = p d), ``H`` (k d x q), the weights and rows, and the layout (nodes, rest positions,
        interpolation weights of at most one cell's nodes per point)."""
        d, per_cell = self.roi.dim, self.roi.mesh.cells.shape[1]
        q = p * d
        return 8 * (3 * q * q + k * d * q + k * d + k) + 8 * k * (1 + d) + 16 * k * per_cell + 8 * (k + 1)

    def discount(self, factor: float) -> None:
        """Scale every group's sums by ``factor`` in [0, 1] (0 keeps the groups' layouts, weightless)."""
        if not 0.0 <= factor <= 1.0:
            raise ValueError(f"discount factor must be in [0, 1], got {factor!r}")
        for group in self.groups.values():
            group.scale(factor)

    def _group(self, obs: Observation, rows=None, keep: bool = True, cap: bool = True) -> Group:
        """The group ``obs`` belongs to (made empty if new, and kept unless ``keep`` is false); a new one
        beyond ``max_layouts`` raises ObservationError unless ``cap`` is false (a saved state is restored as
        it was)."""
        key = group_key(obs)
        if cap:
            self._room(key)
        if key not in self.groups:
            rows = informative_rows(self.roi, obs) if rows is None else rows
            group = Group(key, obs.manipulated, obs.layout, obs.sigma, rows, self.roi.dim)
            if not keep:
                return group
            self.groups[key] = group
        return self.groups[key]

    def by_probe(self) -> dict:
        """``{probe set (tuple): [groups]}``: groups that share one reduction of the ROI."""
        out: dict = {}
        for (probe, _, _), group in self.groups.items():
            out.setdefault(probe, []).append(group)
        return out

    def norm(self) -> float:
        """The sum of the weighted squared observations: the fit's loss is relative to it."""
        return sum(g.yy for g in self.groups.values()) or 1.0

    def norm_f(self) -> float:
        """The sum of the weighted squared probe forces ``sum ff`` (0 without force observations)."""
        return float(sum(g.ff for g in self.groups.values()))

    def free_dofs(self, manipulated) -> np.ndarray:
        """DOFs neither manipulated nor fixed: the unknowns of the ROI solve."""
        d = self.roi.dim
        held = np.concatenate([node_dofs(manipulated, d), node_dofs(self.roi.fixed, d)])
        return np.setdiff1d(np.arange(self.roi.mesh.n_dofs), held)

    # -- persistence ---------------------------------------------------------------------------------
    def state(self) -> list:
        """JSON-ready list of the groups; :meth:`load_state` restores them exactly."""
        out = []
        for g in self.groups.values():
            lay = g.layout
            off = np.flatnonzero(lay.node < 0)
            entry = {"manipulated": g.manipulated.tolist(), "G": g.G.tolist(), "H": g.H.tolist(), "yy": g.yy,
                     "count": g.count}
            if not lay.full:
                entry["layout"] = {"node": lay.node.tolist(), "off_node_points": lay.points[off].tolist()}
            if g.sigma is not None:
                entry["sigma"] = g.sigma.tolist()
            if g.nf:
                entry.update(GF=g.GF.tolist(), HF=g.HF.tolist(), ff=g.ff, nf=g.nf, nf_sigma=g.nf_sigma)
            out.append(entry)
        return out

    def load_state(self, entries: list, n_observations: int) -> None:
        """Restore :meth:`state` output (raises ValueError naming the bad entry; nothing changes then)."""
        roi, d = self.roi, self.roi.dim
        fresh = ObservationStats(roi, self.half_life, self.max_layouts)
        locator = None
        for i, e in enumerate(entries):
            try:
                m = np.asarray(e["manipulated"], np.int64)
                lay = e.get("layout")
                if lay is None:
                    layout = full_layout(roi.mesh)
                else:
                    node = np.asarray(lay["node"], np.int64)
                    pts = np.zeros((node.size, d))
                    pts[node < 0] = np.asarray(lay["off_node_points"], float).reshape(-1, d)
                    locator = locator or Locator(roi.mesh)
                    layout = make_layout(roi.mesh, node, pts, locator)
                sigma = None if e.get("sigma") is None else np.asarray(e["sigma"], float)
                obs = check_observation(roi, np.zeros((layout.k, d)), m, layout, sigma)
                rows = informative_rows(roi, obs)
                G, H = np.asarray(e["G"], float), np.asarray(e["H"], float)
                q = m.size * d
                if "uu" in e and H.shape == (roi.mesh.n_dofs, q):      # the full-field form before layouts
                    H, yy = H[node_dofs(rows, d)], float(e["uu"])
                else:
                    yy = float(e["yy"])
                if G.shape != (q, q) or H.shape != (rows.size * d, q) or not (
                        np.isfinite(G).all() and np.isfinite(H).all() and np.isfinite(yy)):
                    raise ValueError(f"bad or non-finite G/H/yy (shapes {G.shape}, {H.shape}; expected "
                                     f"{(q, q)}, {(rows.size * d, q)})")
                forces = _force_sums(e, q)
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"observation statistics: entry {i}: {exc}") from None
            group = fresh._group(obs, rows, cap=False)
            group.G, group.H, group.yy, group.count = G, H, yy, int(e["count"])
            group.GF, group.HF, group.ff, group.nf, group.nf_sigma = forces
        self.groups, self.n_observations = fresh.groups, int(n_observations)


def _force_sums(entry: dict, q: int) -> tuple:
    """``(GF, HF, ff, nf, nf_sigma)`` of a saved group (zeros for a state written before forces); ValueError
    naming the bad field."""
    if "GF" not in entry:
        return np.zeros((q, q)), np.zeros((q, q)), 0.0, 0, 0
    GF, HF, ff = np.asarray(entry["GF"], float), np.asarray(entry["HF"], float), float(entry["ff"])
    nf, nf_sigma = int(entry["nf"]), int(entry.get("nf_sigma", 0))
    if GF.shape != (q, q) or HF.shape != (q, q) or not (np.isfinite(GF).all() and np.isfinite(HF).all()):
        raise ValueError(f"bad or non-finite GF/HF (shapes {GF.shape}, {HF.shape}; expected {(q, q)})")
    if not (np.isfinite(ff) and ff >= 0 and 0 <= nf_sigma <= nf):
        raise ValueError(f"bad force sums: ff {ff}, nf {nf}, nf_sigma {nf_sigma}")
    return GF, HF, ff, nf, nf_sigma
