"""Interactions with the tissue: palpation directions, observation noise and the needle load.

One definition each, used by the ROS nodes, the demo and the experiments.

Palpation (paper III-B, NOTES item 6): unit directions ``(cos(pi i/M), sin(pi i/M))``, i = 1..M, in 2D;
``(sin t cos p, sin t sin p, cos t)`` with ``t = pi i/m``, ``p = pi j/n``, i = 1..m, j = 1..n (i-major), in
3D.  A palpation of magnitude d0 prescribes ``d0 * direction`` at the probe node.  The 3D grid repeats the
pole -z (``t = pi``) n times; :func:`distinct_directions` keeps each direction once (what the scanner scans).
The ring (:func:`ring_directions`) instead moves the probe sideways, evenly round the ROI's up axis, then pushes
it in along ``-up``: on a body whose ROI rests on a soft stalk or column, a sideways palpation's reaction is the
bending one that a force sensor can resolve (every grid direction has a part along the axis, whose reaction
dwarfs the bending one).  :func:`scan_directions` names the protocols: the grid, the ring, or both (the
grid's directions, then the ring's it lacks).

Noise (NOTES item 8): every observed displacement component gets independent ``U(-a, a)`` noise with
``a = max_i |u_i| / SNR`` (largest nodal displacement magnitude of that observation); the probe's own
displacement and the fixed nodes are known exactly (``known`` rows are left unchanged).  A force sensor on
the probe (:func:`force_noise`): independent Gaussian noise per component with ``sigma_f = max_i |f_i| /
SNR`` (largest probe-node force magnitude of that observation), reported with the force.

Needle (paper III-D, issue 4), built by :func:`needle_load` and scaled by the caller:

1. The shaft is the straight segment from ``entry`` to ``tip``; ``r_k`` is the distance of candidate node
   k (the ``free`` nodes, normally every ROI node that is not fixed) to that segment.
2. The radius R is the smallest one holding ``n_nodes`` (default 8) candidates: the ``n_nodes``-th
   smallest ``r_k`` (it must be > 0).  Every candidate with ``r_k <= R`` is loaded (nodes tied at
   distance R are all loaded, so on a regular grid there can be more than ``n_nodes``).
3. Node k gets the weight ``w_k = 1 / max(r_k, R / 4)`` (inversely proportional to its distance to the
   shaft, capped at 4x the outermost node's weight); its force is ``w_k / sum(w) * (tip - entry) /
   |tip - entry|``, so the forces point from entry to tip and sum to a total of exactly 1 N.
4. The tip point's cell (``tip_nodes``, barycentric ``tip_weights``) is found so that a displacement
   at the tip is the linear interpolation of the nodal displacements (:meth:`NeedleLoad.at_tip`).
5. Scaling: the caller solves the full model (ground truth) for the 1 N load, ``u_unit``, and multiplies
   the load by ``s = target / |at_tip(u_unit)|`` (:meth:`NeedleLoad.scale_for`), target =
   :data:`NEEDLE_TIP_DISPLACEMENT` = 4.5 mm, so that the true displacement of the tip point is 4.5 mm;
   ``s`` is then the total friction force in N.  The model is linear, so the truth for the scaled load is
   ``s * u_unit``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..fem.mesh import Mesh

log = logging.getLogger(__name__)

NEEDLE_TIP_DISPLACEMENT = 4.5e-3     # m: the full model's displacement at the needle tip (paper III-D)
NOISE_MODES = ("max", "rms", "node")


def palpation_directions(dim: int, grid) -> np.ndarray:
    """Unit palpation directions (k, dim) (module docstring): grid = [M] in 2D, [m, n] in 3D."""
    grid = [int(g) for g in np.atleast_1d(grid)]
    if dim not in (2, 3) or len(grid) != dim - 1 or min(grid) < 1:
        raise ValueError(f"palpation grid must be {'[M]' if dim == 2 else '[m, n]'} of positive counts "
                         f"for dim {dim}, got {grid}")
    if dim == 2:
        t = np.pi * np.arange(1, grid[0] + 1) / grid[0]
        return np.stack([np.cos(t), np.sin(t)], axis=1)
    t = np.repeat(np.pi * np.arange(1, grid[0] + 1) / grid[0], grid[1])
    p = np.tile(np.pi * np.arange(1, grid[1] + 1) / grid[1], grid[0])
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=1)


def distinct_directions(dim: int, grid, tol: float = 1e-9) -> np.ndarray:
    """The directions of :func:`palpation_directions` with each one kept once (its first occurrence, in the
    grid's order): in 3D every ``t = pi`` row is the pole -z, so an [m, n] grid holds it n times ([2, 2]: 3
    distinct directions of 4).  Directions closer than ``tol`` are the same.  The scanner scans these; the
    experiments keep the paper's grid."""
    full = palpation_directions(dim, grid)
    keep = []
    for k, direction in enumerate(full):
        if not keep or np.linalg.norm(full[keep] - direction, axis=1).min() > tol:
            keep.append(k)
    return full[keep]


def ring_directions(up, dim: int, count: int = 8) -> np.ndarray:
    """``count`` unit directions evenly round the plane normal to ``up`` (2D: the two along it), then the
    push ``-up`` (module docstring; the scanner's ``palpation_directions: ring``)."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    if dim == 2:
        a = np.array([up[1], -up[0]])
        return np.stack([a, -a, -up])
    a = np.cross(up, np.eye(3)[int(np.argmin(np.abs(up)))])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    t = 2.0 * np.pi * np.arange(count) / count
    return np.vstack([np.cos(t)[:, None] * a + np.sin(t)[:, None] * b, -up[None]])


DIRECTION_KINDS = ("grid", "ring", "both")


def scan_directions(kind: str, dim: int, grid, up) -> np.ndarray:
    """The distinct unit directions a scan protocol palpates: ``grid`` (:func:`distinct_directions` of
    ``grid``), ``ring`` (:func:`ring_directions` round ``up``) or ``both`` (the grid's, then the ring's that
    the grid lacks); ValueError naming the kind otherwise."""
    if kind not in DIRECTION_KINDS:
        raise ValueError(f"palpation directions must be one of {list(DIRECTION_KINDS)}, got {kind!r}")
    if kind == "ring":
        return ring_directions(up, dim)
    D = distinct_directions(dim, grid)
    if kind == "both":
        ring = ring_directions(up, dim)
        new = [r for r in ring if np.linalg.norm(D - r, axis=1).min() > 1e-9]
        D = np.vstack([D] + [np.asarray(new).reshape(-1, dim)])
    return D


def add_noise(u: np.ndarray, known, snr: float, rng: np.random.Generator, mode: str = "max") -> np.ndarray:
    """``u`` (n, d) plus U(-a, a) per component; rows ``known`` unchanged.

    mode 'max' (NOTES item 8, the default): a = max nodal |u| / snr.  Alternatives for sensitivity
    studies: 'rms', noise RMS = displacement RMS / snr (a = sqrt(3) rms(u) / snr); 'node', a_i = |u_i| / snr
    per node (relative noise).
    """
    if not np.isfinite(snr) or snr <= 0:
        raise ValueError(f"snr must be a positive number, got {snr!r}")
    u = np.asarray(u, float)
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


def force_noise(f: np.ndarray, snr: float, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """``(f + N(0, sigma_f^2) per component, sigma_f)`` for probe forces ``f`` (p, d) N, ``sigma_f = max_i
    |f_i| / snr`` (module docstring); ValueError for a non-positive snr or a zero force (no sigma_f)."""
    if not np.isfinite(snr) or snr <= 0:
        raise ValueError(f"snr must be a positive number, got {snr!r}")
    f = np.asarray(f, float)
    sigma_f = float(np.linalg.norm(f, axis=1).max(initial=0.0)) / snr
    if not sigma_f > 0:
        raise ValueError(f"the probe force is zero: no noise scale (sigma_f = max|f| / snr = {sigma_f})")
    return f + rng.normal(0.0, sigma_f, f.shape), sigma_f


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
    """Nodal friction forces of a needle, for a total force of 1 N: ``nodes`` (mesh numbering), ``forces``
    (k, d) N, radius ``R`` (m), unit ``direction``, the tip's cell ``tip_nodes`` / ``tip_weights``."""

    nodes: np.ndarray
    forces: np.ndarray
    R: float
    direction: np.ndarray
    tip_nodes: np.ndarray
    tip_weights: np.ndarray

    def field(self, n: int, scale: float = 1.0) -> np.ndarray:
        """Nodal forces (n, d) over all n mesh nodes times ``scale``."""
        F = np.zeros((n, self.forces.shape[1]))
        F[self.nodes] = scale * self.forces
        return F

    def at_tip(self, u: np.ndarray) -> np.ndarray:
        """Displacement (..., d) at the tip point interpolated from nodal u (..., n, d)."""
        return np.einsum("k,...kd->...d", self.tip_weights, u[..., self.tip_nodes, :])

    def scale_for(self, u_unit: np.ndarray, target: float = NEEDLE_TIP_DISPLACEMENT) -> float:
        """Total force (N) that moves the tip point by ``target`` (m), given the true displacement
        ``u_unit`` (n, d) under this 1 N load; ValueError if the tip does not move."""
        moved = float(np.linalg.norm(self.at_tip(u_unit)))
        if not np.isfinite(moved) or moved == 0:
            raise ValueError(f"the needle tip does not move under the unit load (|u_tip| = {moved})")
        return target / moved


def needle_load(mesh: Mesh, free: np.ndarray, entry, tip, n_nodes: int = 8) -> NeedleLoad:
    """Friction forces of a straight needle on the ``free`` nodes of ``mesh``, 1 N in total (the module
    docstring gives the construction and how to scale it)."""
    entry, tip = np.asarray(entry, float), np.asarray(tip, float)
    if entry.shape != (mesh.dim,) or tip.shape != (mesh.dim,):
        raise ValueError(f"needle entry {entry.tolist()} and tip {tip.tolist()} must have {mesh.dim} coordinates")
    length = float(np.linalg.norm(tip - entry))
    if not np.isfinite(length) or length == 0:
        raise ValueError(f"needle entry {entry.tolist()} and tip {tip.tolist()} must be finite and distinct")
    free = np.asarray(free, np.int64)
    if n_nodes < 1 or free.size < n_nodes:
        raise ValueError(f"needle needs n_nodes = {n_nodes} >= 1 loaded nodes, the mesh offers {free.size}")
    r = segment_distance(mesh.points[free], entry, tip)
    R = float(np.sort(r)[n_nodes - 1])
    if R == 0:
        raise ValueError(f"{n_nodes} or more nodes lie on the needle shaft; raise n_nodes above that number")
    near = r <= R * (1 + 1e-9)
    w = 1.0 / np.maximum(r[near], R / 4)
    direction = (tip - entry) / length
    forces = (w / w.sum())[:, None] * direction
    tn, tw = point_weights(mesh, tip)
    log.debug("needle: %d nodes within R = %.4g m of the shaft", int(near.sum()), R)
    return NeedleLoad(free[near], forces, R, direction, tn, tw)
