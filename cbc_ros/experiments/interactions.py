"""Interactions: palpation directions and probe nodes, observation noise, and the needle load.

Palpation (paper III-B, NOTES item 6): a probe node is displaced by ``d0`` in direction
``(cos(pi i/M), sin(pi i/M))``, i = 1..M, in 2D, or ``(sin t cos p, sin t sin p, cos t)`` with
``t = pi i/m``, ``p = pi j/n``, i = 1..m, j = 1..n, in 3D.  Probe nodes are the free top-surface ROI nodes
nearest to fixed fractions of the ROI's top face (``LAYOUTS``).

Noise (NOTES item 8): every observed displacement component gets independent ``U(-a, a)`` noise with
``a = max_i |u_i| / SNR`` (largest nodal displacement magnitude of that observation); the probe's own
displacement and the ROI's fixed nodes are known exactly.

Needle (paper III-D): a straight shaft from ``entry`` to ``tip``.  The friction force acts on the free ROI
nodes within radius R of the shaft segment, R the smallest radius holding ``n_nodes`` (8) nodes;
node k gets the weight ``1 / max(r_k, R / 4)`` (inversely proportional to its distance r_k to the shaft,
capped at 4x the outermost node's weight), the force points from entry to tip, and its total is scaled so
that the full model's displacement at the tip point (linear interpolation in the cell containing it)
has magnitude 4.5 mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.mesh import Mesh

# Probe layouts on the ROI top face as fractions of its horizontal extent: row -> (observed, evaluated).
# same: observe and evaluate at one node; diff1: evaluate at another node than the observed one;
# diff2: observations at several nodes (more linearly independent observations), evaluated as diff1.
LAYOUTS = {
    2: {"same": ([(1 / 2,)], (1 / 2,)),
        "diff1": ([(1 / 3,)], (2 / 3,)),
        "diff2": ([(1 / 6,), (1 / 3,), (5 / 6,)], (2 / 3,))},
    3: {"same": ([(1 / 2, 1 / 2)], (1 / 2, 1 / 2)),
        "diff1": ([(1 / 3, 1 / 3)], (2 / 3, 2 / 3)),
        "diff2": ([(1 / 3, 1 / 3), (2 / 3, 1 / 6), (1 / 6, 2 / 3)], (2 / 3, 2 / 3))},
}
EVAL_DIRECTIONS = {2: (7,), 3: (3, 3)}        # Table I: seven evaluations in 2D, m = n = 3 in 3D
OBS_DIRECTIONS = {2: (3,), 3: (3, 3)}         # Table I: three observations in 2D, m = n = 3 in 3D


def directions(dim: int, counts, d0: float) -> np.ndarray:
    """Palpation displacements (k, dim) of magnitude d0: counts = (M,) in 2D, (m, n) in 3D."""
    if dim == 2:
        (M,) = counts
        a = np.pi * np.arange(1, M + 1) / M
        return d0 * np.stack([np.cos(a), np.sin(a)], axis=1)
    m, n = counts
    t = np.repeat(np.pi * np.arange(1, m + 1) / m, n)
    p = np.tile(np.pi * np.arange(1, n + 1) / n, m)
    return d0 * np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=1)


def probe_node(points: np.ndarray, surface: np.ndarray, fractions) -> int:
    """The node of ``surface`` nearest to the point at ``fractions`` of the horizontal extent of the
    top face (the last axis is vertical), in ROI numbering."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    target = hi.copy()
    target[:-1] = lo[:-1] + np.asarray(fractions, float) * (hi[:-1] - lo[:-1])
    return int(surface[np.argmin(np.linalg.norm(points[surface] - target, axis=1))])


NOISE_MODES = ("max", "rms", "node")


def add_noise(u: np.ndarray, known, snr: float, rng: np.random.Generator, mode: str = "max") -> np.ndarray:
    """``u`` (n, d) plus U(-a, a) per component; rows ``known`` unchanged.

    mode 'max' (NOTES item 8, the default): a = max nodal |u| / snr.  Alternatives for sensitivity
    studies: 'rms', noise RMS = displacement RMS / snr (a = sqrt(3) rms(u) / snr); 'node', a_i = |u_i| / snr
    per node (relative noise).
    """
    norms = np.linalg.norm(u, axis=1)
    if mode == "max":
        a = float(norms.max()) / snr
    elif mode == "rms":
        a = np.sqrt(3.0) * float(np.sqrt(np.mean(u * u))) / snr
    elif mode == "node":
        a = (norms / snr)[:, None]
    else:
        raise ValueError(f"noise mode must be one of {NOISE_MODES}, got {mode!r}")
    noisy = u + rng.uniform(-1.0, 1.0, u.shape) * a
    known = np.asarray(known, np.int64)
    noisy[known] = u[known]
    return noisy


def segment_distance(points: np.ndarray, a, b) -> np.ndarray:
    """Distance of every point to the segment [a, b]."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip((points - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def point_weights(mesh: Mesh, x) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and barycentric weights of the cell containing point x (raises ValueError if none does)."""
    x = np.asarray(x, float)
    P = mesh.points[mesh.cells]                                   # (m, d+1, d)
    J = np.swapaxes(P[:, 1:] - P[:, :1], 1, 2)                    # columns are edge vectors
    lam = np.linalg.solve(J, (x - P[:, 0])[..., None])[..., 0]
    bary = np.concatenate([1.0 - lam.sum(axis=1, keepdims=True), lam], axis=1)
    inside = np.flatnonzero(bary.min(axis=1) >= -1e-9)
    if inside.size == 0:
        raise ValueError(f"point {x.tolist()} lies in no cell of the mesh")
    c = inside[np.argmax(bary[inside].min(axis=1))]
    return mesh.cells[c], bary[c]


@dataclass
class NeedleLoad:
    """Nodal friction forces of a needle, for a total force of 1 N: ``nodes`` (ROI numbering), ``forces``
    (k, d) N, radius ``R`` (m), unit ``direction``, the tip's cell ``tip_nodes`` / ``tip_weights``."""

    nodes: np.ndarray
    forces: np.ndarray
    R: float
    direction: np.ndarray
    tip_nodes: np.ndarray
    tip_weights: np.ndarray

    def field(self, n: int, scale: float = 1.0) -> np.ndarray:
        """Nodal forces (n, d) over all n ROI nodes times ``scale``."""
        F = np.zeros((n, self.forces.shape[1]))
        F[self.nodes] = scale * self.forces
        return F

    def at_tip(self, u: np.ndarray) -> np.ndarray:
        """Displacement (..., d) at the tip point interpolated from nodal u (..., n, d)."""
        return np.einsum("k,...kd->...d", self.tip_weights, u[..., self.tip_nodes, :])


def needle_load(mesh: Mesh, free: np.ndarray, entry, tip, n_nodes: int = 8) -> NeedleLoad:
    """Friction forces of a straight needle on the ``free`` nodes of ``mesh`` (see the module docstring)."""
    entry, tip = np.asarray(entry, float), np.asarray(tip, float)
    free = np.asarray(free, np.int64)
    r = segment_distance(mesh.points[free], entry, tip)
    if free.size < n_nodes:
        raise ValueError(f"needle needs {n_nodes} loaded nodes, the mesh offers {free.size}")
    R = float(np.sort(r)[n_nodes - 1])
    near = r <= R * (1 + 1e-9)
    w = 1.0 / np.maximum(r[near], R / 4)
    direction = (tip - entry) / np.linalg.norm(tip - entry)
    forces = (w / w.sum())[:, None] * direction
    tn, tw = point_weights(mesh, tip)
    return NeedleLoad(free[near], forces, R, direction, tn, tw)


def ring_probes(points: np.ndarray, surface: np.ndarray, centre, radius: float, k: int = 3,
                exclude=()) -> np.ndarray:
    """k distinct ``surface`` nodes (not in ``exclude``) nearest to points on a horizontal circle (radius,
    around centre), at angles 90 + 360 j / k degrees (the pelvis palpations around the needle entry)."""
    angles = np.radians(90.0 + 360.0 * np.arange(k) / k)
    surface = np.setdiff1d(surface, np.asarray(exclude, np.int64))
    if surface.size < k:
        raise ValueError(f"{k} probes requested but only {surface.size} probe-surface nodes are available")
    chosen = []
    for a in angles:
        target = np.asarray(centre, float) + radius * np.array([np.cos(a), np.sin(a), 0.0])
        order = surface[np.argsort(np.linalg.norm(points[surface] - target, axis=1))]
        chosen.append(int(next(n for n in order if n not in chosen)))
    return np.array(chosen)
