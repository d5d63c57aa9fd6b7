"""Shared helpers for the mesh generators: gmsh set-up, extraction of simplices, quality and topology.

Development-only (gmsh).  The numerical helpers are numpy/scipy; orientation and validation reuse
``cbc_ros.core.fem.mesh`` so the shipped files are checked by the same code that later loads them.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from cbc_ros.core.fem.mesh import Mesh, orient_cells, signed_volumes, validate_mesh  # noqa: E402

SEED = 12345


def init_gmsh(name: str):
    """Start gmsh with every option that affects the result fixed, so reruns reproduce the mesh."""
    import gmsh

    gmsh.initialize(interruptible=False)
    for key, value in (("General.Terminal", 0), ("General.Verbosity", 2), ("General.NumThreads", 1),
                       ("Mesh.RandomSeed", SEED), ("Mesh.Algorithm", 6), ("Mesh.Algorithm3D", 1),
                       ("Mesh.ElementOrder", 1), ("Mesh.Optimize", 1), ("Mesh.OptimizeNetgen", 1),
                       ("Mesh.MaxNumThreads1D", 1), ("Mesh.MaxNumThreads2D", 1),
                       ("Mesh.MaxNumThreads3D", 1)):
        gmsh.option.setNumber(key, value)
    gmsh.model.add(name)
    return gmsh


def extract_simplices(gmsh, dim: int):
    """Nodes and first-order simplices per entity of dimension ``dim``.

    Returns (points (n, 3), {entity tag: cells (m, dim + 1) int64}); nodes not used by any simplex
    are dropped and the rest renumbered 0..n-1 in gmsh's tag order.  Raises RuntimeError if gmsh
    left an entity without elements (it only warns).
    """
    etype = {2: 2, 3: 4}[dim]
    blocks = {}
    for _, ent in gmsh.model.getEntities(dim):
        nodes = gmsh.model.mesh.getElementsByType(etype, ent)[1]
        if nodes.size == 0:
            raise RuntimeError(f"gmsh produced no elements in entity {ent} (dimension {dim})")
        blocks[ent] = nodes.astype(np.int64).reshape(-1, dim + 1)
    tags, coords, _ = gmsh.model.mesh.getNodes()
    order = np.argsort(tags)
    tags, coords = tags[order].astype(np.int64), coords.reshape(-1, 3)[order]
    used = np.isin(tags, np.concatenate(list(blocks.values())))
    tags = tags[used]
    return coords[used].copy(), {ent: np.searchsorted(tags, c) for ent, c in blocks.items()}


def stack_blocks(blocks: dict):
    """The cells of every entity of ``blocks`` (from :func:`extract_simplices`) in tag order, and
    ``flag(tags, value=1)``: int32 per cell, ``value`` on the cells of entities in ``tags``, else 0."""
    ents = sorted(blocks)

    def flag(tags, value: int = 1) -> np.ndarray:
        return np.concatenate([np.full(len(blocks[e]), value if e in tags else 0, np.int32) for e in ents])
    return np.concatenate([blocks[e] for e in ents]), flag


def snap(points: np.ndarray, planes, tol: float = 1e-6) -> np.ndarray:
    """Set coordinates within ``tol`` of the given (axis, value) planes to the exact value."""
    points = points.copy()
    for axis, value in planes:
        near = np.abs(points[:, axis] - value) < tol
        points[near, axis] = value
    return points


def oriented(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Cells reordered to positive signed volume (area in 2D)."""
    return orient_cells(points[:, :cells.shape[1] - 1], cells)


def tet_quality(points: np.ndarray, cells: np.ndarray):
    """Per-tetrahedron minimum dihedral angle (degrees) and radius ratio 3 r_in / r_circ (1 = regular)."""
    x = points[cells]
    faces = ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1))
    normals = np.stack([np.cross(x[:, b] - x[:, a], x[:, c] - x[:, a]) for a, b, c in faces], axis=1)
    areas = np.linalg.norm(normals, axis=2)
    unit = normals / areas[..., None]
    pairs = [(i, j) for i in range(4) for j in range(i + 1, 4)]
    cos = np.stack([-(unit[:, i] * unit[:, j]).sum(axis=1) for i, j in pairs], axis=1)
    dihedral = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).min(axis=1)
    vol = signed_volumes(points, cells)
    a, b, c = (x[:, k] - x[:, 0] for k in (1, 2, 3))
    sq = lambda v: (v * v).sum(axis=1, keepdims=True)  # noqa: E731
    circ = np.linalg.norm(sq(a) * np.cross(b, c) + sq(b) * np.cross(c, a) + sq(c) * np.cross(a, b),
                          axis=1) / (12.0 * vol)
    inradius = 3.0 * vol / (0.5 * areas.sum(axis=1))
    return dihedral, 3.0 * inradius / circ


def triangle_quality(points: np.ndarray, cells: np.ndarray):
    """Per-triangle minimum angle (degrees) and radius ratio 2 r_in / r_circ (1 = equilateral)."""
    x = points[cells][:, :, :2]
    edges = [x[:, (k + 2) % 3] - x[:, (k + 1) % 3] for k in range(3)]   # edge opposite vertex k
    lengths = np.stack([np.linalg.norm(e, axis=1) for e in edges], axis=1)
    area = signed_volumes(points[:, :2], cells)
    s = lengths.sum(axis=1) / 2
    ratio = 2.0 * (area / s) / (lengths.prod(axis=1) / (4.0 * area))
    cosines = [(lengths[:, (k + 1) % 3] ** 2 + lengths[:, (k + 2) % 3] ** 2 - lengths[:, k] ** 2)
               / (2 * lengths[:, (k + 1) % 3] * lengths[:, (k + 2) % 3]) for k in range(3)]
    angle = np.degrees(np.arccos(np.clip(np.stack(cosines, axis=1), -1, 1))).min(axis=1)
    return angle, ratio


def n_components(n_nodes: int, cells: np.ndarray) -> int:
    """Number of connected pieces of the mesh (cells joined through shared nodes)."""
    rows = np.repeat(np.arange(len(cells)), cells.shape[1])
    inc = sp.csr_matrix((np.ones(rows.size), (rows, cells.ravel())), shape=(len(cells), n_nodes))
    return connected_components(inc.T @ inc, directed=False)[0]


def check_basic(points: np.ndarray, cells: np.ndarray, name: str) -> None:
    """Raise RuntimeError unless the mesh is valid, oriented, without unused nodes and in one piece."""
    dim = cells.shape[1] - 1
    validate_mesh(Mesh(points[:, :dim], cells))
    unused = len(points) - len(np.unique(cells))
    if unused:
        raise RuntimeError(f"{name}: {unused} unused nodes")
    pieces = n_components(len(points), cells)
    if pieces != 1:
        raise RuntimeError(f"{name}: mesh falls into {pieces} disconnected pieces")


def interface_nodes(cells: np.ndarray, in_roi: np.ndarray) -> np.ndarray:
    """Nodes shared by ROI cells and non-ROI cells."""
    return np.intersect1d(cells[in_roi].ravel(), cells[~in_roi].ravel())
