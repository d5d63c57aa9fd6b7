"""Streamed statistics of observations, grouped by probe set, layout and weights (the output-error
estimators' sufficient statistics: :mod:`.layout`, module docstring).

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
from .layout import Layout, Observation, check_observation, full_layout, informative_rows, make_layout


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
    (r d x p d), ``yy = sum y^T w y``."""

    def __init__(self, key, manipulated, layout: Layout, sigma, rows: np.ndarray, d: int):
        self.key, self.manipulated, self.layout, self.sigma, self.rows = key, manipulated, layout, sigma, rows
        w = np.ones(rows.size) if sigma is None else 1.0 / sigma[rows] ** 2
        self.w = np.repeat(w, d)
        q = manipulated.size * d
        self.G, self.H, self.yy, self.count = np.zeros((q, q)), np.zeros((rows.size * d, q)), 0.0, 0

    def add(self, y: np.ndarray, g: np.ndarray) -> None:
        self.G += np.outer(g, g)
        self.H += np.outer(y, g)
        self.yy += float(y @ (self.w * y))
        self.count += 1

    def scale(self, factor: float) -> None:
        """Multiply every sum by ``factor`` (the observation count stays a count)."""
        self.G *= factor
        self.H *= factor
        self.yy *= factor

    def operator(self, d: int) -> sp.csr_matrix:
        """The informative rows of the layout, DOF by DOF: (r d) x (n d), ``O u`` = observed components."""
        return sp.kron(self.layout.W[self.rows], sp.identity(d), format="csr")


class ObservationStats:
    """Streamed, grouped statistics of observations on ``roi`` (module docstring): :attr:`groups` maps
    :func:`group_key` to a :class:`Group`; observations without a probe count only.  half_life: in
    observations, 0 for none (module docstring)."""

    def __init__(self, roi: RoiModel, half_life: float = 0.0):
        self.roi = roi
        self.forget = forget_factor(half_life)
        self.half_life = float(half_life)
        self.reset()

    def reset(self) -> None:
        self.groups: dict = {}
        self.n_observations = 0

    def add(self, obs: Observation, rows: np.ndarray | None = None) -> None:
        """Add ``obs`` (after scaling the stored sums by the forgetting factor, if any)."""
        if self.forget != 1.0:
            self.discount(self.forget)
        self.n_observations += 1
        if obs.manipulated.size == 0:
            return                               # no probe: the model predicts zero; nothing to fit
        group = self._group(obs, rows)
        group.add(obs.u[group.rows].ravel(), obs.g.ravel())

    def discount(self, factor: float) -> None:
        """Scale every group's sums by ``factor`` in [0, 1] (0 keeps the groups' layouts, weightless)."""
        if not 0.0 <= factor <= 1.0:
            raise ValueError(f"discount factor must be in [0, 1], got {factor!r}")
        for group in self.groups.values():
            group.scale(factor)

    def _group(self, obs: Observation, rows=None) -> Group:
        """The group ``obs`` belongs to (made empty if new)."""
        key = group_key(obs)
        if key not in self.groups:
            rows = informative_rows(self.roi, obs) if rows is None else rows
            self.groups[key] = Group(key, obs.manipulated, obs.layout, obs.sigma, rows, self.roi.dim)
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
            out.append(entry)
        return out

    def load_state(self, entries: list, n_observations: int) -> None:
        """Restore :meth:`state` output (raises ValueError naming the bad entry; nothing changes then)."""
        roi, d = self.roi, self.roi.dim
        fresh = ObservationStats(roi, self.half_life)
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
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"observation statistics: entry {i}: {exc}") from None
            group = fresh._group(obs, rows)
            group.G, group.H, group.yy, group.count = G, H, yy, int(e["count"])
        self.groups, self.n_observations = fresh.groups, int(n_observations)
