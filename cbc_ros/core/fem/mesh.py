"""Linear simplex meshes: validation, rigid-body modes and structured generation (files: :mod:`.mesh_io`).

A :class:`Mesh` holds first-order triangles (2D) or tetrahedra (3D) with coordinates in metres, one
integer material label per cell and named node sets.  DOFs everywhere in the core are numbered
node-major: ``dof = node * dim + component``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)


class MeshError(ValueError):
    """A mesh that cannot be used, with the reason (element index, value) in the message."""


@dataclass
class Mesh:
    """First-order simplex mesh.

    points: (n, dim) float64 coordinates in metres; cells: (m, dim + 1) int64 node indices;
    labels: (m,) int64 material label per cell; node_sets: name -> sorted int64 node indices.
    """

    points: np.ndarray
    cells: np.ndarray
    labels: np.ndarray = None
    node_sets: dict = field(default_factory=dict)

    def __post_init__(self):
        self.points = np.ascontiguousarray(self.points, dtype=np.float64)
        self.cells = np.ascontiguousarray(self.cells, dtype=np.int64)
        if self.labels is None:
            self.labels = np.ones(len(self.cells), dtype=np.int64)
        self.labels = np.asarray(self.labels, dtype=np.int64).ravel()
        self.node_sets = {k: np.unique(np.asarray(v, dtype=np.int64)) for k, v in self.node_sets.items()}

    @property
    def dim(self) -> int:
        """Spatial dimension, 2 or 3."""
        return self.points.shape[1]

    @property
    def n_nodes(self) -> int:
        """Number of nodes."""
        return len(self.points)

    @property
    def n_dofs(self) -> int:
        """Number of degrees of freedom, ``n_nodes * dim``."""
        return self.points.size

    def used_nodes(self) -> np.ndarray:
        """Indices of the nodes referenced by at least one cell."""
        return np.unique(self.cells)

    def boundary_facets(self, opposite: bool = False):
        """Facets (edges in 2D, triangles in 3D) that belong to exactly one cell, as node index rows;
        with ``opposite``, also the node of that cell not on the facet (which side is inside)."""
        k = self.dim + 1
        faces = np.concatenate([np.delete(self.cells, j, axis=1) for j in range(k)])
        key = np.sort(faces, axis=1)
        _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        once = cnt[inv.ravel()] == 1
        if not opposite:
            return faces[once]
        return faces[once], np.concatenate([self.cells[:, j] for j in range(k)])[once]

    def boundary_nodes(self) -> np.ndarray:
        """Nodes on the mesh boundary."""
        return np.unique(self.boundary_facets())


def signed_volumes(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Signed area (2D) or volume (3D) of every simplex; positive for counter-clockwise / right-handed."""
    dim = points.shape[1]
    x = points[cells]                                   # (m, dim+1, dim)
    jac = x[:, 1:, :] - x[:, :1, :]                     # rows are edge vectors
    return np.linalg.det(jac) / (2.0 if dim == 2 else 6.0)


def validate_mesh(mesh: Mesh, materials=None, rel_tol: float = 1e-12, warn_unused: bool = True) -> None:
    """Raise :class:`MeshError` for a mesh the FEM cannot use; log unused nodes (``warn_unused``).

    Checks: shapes, finite coordinates, connectivity in range and without repeated nodes, positive
    signed volume (relative to the mesh's size scale), node sets in range, and (when ``materials``
    is given) that every label has a material.  Nodes no cell uses have no stiffness (a solve then fails as
    if the model were not held): they are named in a warning; :func:`drop_unused_nodes` removes them.
    """
    pts, cells = mesh.points, mesh.cells
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise MeshError(f"points must be (n, 2) or (n, 3), got shape {pts.shape}")
    if cells.ndim != 2 or cells.shape[1] != pts.shape[1] + 1:
        raise MeshError(f"{pts.shape[1]}D mesh needs cells with {pts.shape[1] + 1} nodes, got shape {cells.shape}")
    if len(cells) == 0:
        raise MeshError("mesh has no cells")
    bad = np.flatnonzero(~np.isfinite(pts).all(axis=1))
    if bad.size:
        raise MeshError(f"node {bad[0]} has non-finite coordinates {pts[bad[0]].tolist()} ({bad.size} such nodes)")
    out = np.flatnonzero(((cells < 0) | (cells >= len(pts))).any(axis=1))
    if out.size:
        raise MeshError(f"element {out[0]} references node(s) out of range [0, {len(pts)}): {cells[out[0]].tolist()}")
    srt = np.sort(cells, axis=1)
    rep = np.flatnonzero((srt[:, 1:] == srt[:, :-1]).any(axis=1))
    if rep.size:
        raise MeshError(f"element {rep[0]} repeats a node: {cells[rep[0]].tolist()}")
    if len(mesh.labels) != len(cells):
        raise MeshError(f"{len(mesh.labels)} labels for {len(cells)} cells")
    vol = signed_volumes(pts, cells)
    used = np.unique(cells)
    scale = np.ptp(pts[used], axis=0).max() ** mesh.dim
    tiny = rel_tol * scale
    inv = np.flatnonzero(vol < -tiny)
    if inv.size:
        raise MeshError(f"element {inv[0]} is inverted: signed volume {vol[inv[0]]:.6g} ({inv.size} inverted elements)")
    deg = np.flatnonzero(np.abs(vol) <= tiny)
    if deg.size:
        raise MeshError(f"element {deg[0]} is degenerate: signed volume {vol[deg[0]]:.6g} ({deg.size} degenerate elements)")
    for name, nodes in mesh.node_sets.items():
        if nodes.size and (nodes.min() < 0 or nodes.max() >= len(pts)):
            raise MeshError(f"node set '{name}' has indices outside [0, {len(pts)})")
    if materials is not None:
        check_materials(mesh, materials)
    if warn_unused and len(used) < len(pts):
        unused = np.setdiff1d(np.arange(len(pts)), used)
        log.warning("mesh has %d unused node(s) (not referenced by any cell): %s; they have no stiffness, drop "
                    "them (drop_unused_nodes)", unused.size, _first(unused))


def drop_unused_nodes(mesh: Mesh) -> tuple:
    """``(mesh without the nodes no cell uses, their indices)``; ``mesh`` itself when there are none.

    The other nodes keep their order (node i becomes i minus the number of unused nodes before it); the cells
    and the node sets are renumbered the same way, and the unused nodes leave the sets.
    """
    used = np.unique(mesh.cells)
    if used.size == mesh.n_nodes:
        return mesh, np.empty(0, np.int64)
    new = np.full(mesh.n_nodes, -1, np.int64)
    new[used] = np.arange(used.size)
    sets = {name: new[nodes][new[nodes] >= 0] for name, nodes in mesh.node_sets.items()}
    return Mesh(mesh.points[used], new[mesh.cells], mesh.labels, sets), np.setdiff1d(np.arange(mesh.n_nodes), used)


def _first(nodes, k: int = 10) -> str:
    """``[a, b, ...]``: the first ``k`` of ``nodes``, and how many more."""
    more = f" and {nodes.size - k} more" if nodes.size > k else ""
    return f"{nodes[:k].tolist()}{more}"


def check_materials(mesh: Mesh, materials) -> None:
    """Raise :class:`MeshError` naming the labels of ``mesh`` that ``materials`` (label -> ...) lacks."""
    missing = sorted(set(np.unique(mesh.labels).tolist()) - set(materials))
    if missing:
        first = int(np.flatnonzero(mesh.labels == missing[0])[0])
        raise MeshError(f"label(s) {missing} have no material (first at element {first})")


def rigid_modes(points: np.ndarray) -> np.ndarray:
    """Rigid-body modes as columns, shape (n d, 3) in 2D or (n d, 6) in 3D (centred rotations)."""
    n, d = points.shape
    x = points - points.mean(axis=0)
    modes = []
    for a in range(d):
        m = np.zeros((n, d))
        m[:, a] = 1.0
        modes.append(m)
    for a, b in ([(0, 1)] if d == 2 else [(0, 1), (1, 2), (0, 2)]):
        m = np.zeros((n, d))
        m[:, a], m[:, b] = -x[:, b], x[:, a]
        modes.append(m)
    return np.stack([m.ravel() for m in modes], axis=1)


def orient_cells(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Return cells with the first two nodes swapped where the signed volume is negative."""
    cells = cells.copy()
    neg = signed_volumes(points, cells) < 0
    cells[neg, 0], cells[neg, 1] = cells[neg, 1], cells[neg, 0].copy()
    return cells


def box_mesh(lengths, divisions, origin=None, perturb: float = 0.0, seed: int = 0) -> Mesh:
    """Structured simplex mesh of a box: 2 triangles per quad (2D) or 6 tetrahedra per hex (3D).

    lengths: box size per axis (m); divisions: cells per axis; perturb: random shift of interior
    nodes as a fraction of the cell size (keeps elements valid for perturb < ~0.25).
    Node sets ``min0``/``max0``/``min1``... hold the nodes on each face of the box.
    """
    lengths = np.asarray(lengths, float)
    div = np.asarray(divisions, int)
    dim = len(lengths)
    origin = np.zeros(dim) if origin is None else np.asarray(origin, float)
    axes = [np.linspace(0.0, lengths[a], div[a] + 1) for a in range(dim)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
    shape = tuple(div + 1)
    idx = np.arange(grid.shape[0]).reshape(shape)
    cells = _split_cells(idx, dim)
    ijk = np.stack(np.unravel_index(np.arange(grid.shape[0]), shape), axis=-1)
    sets = {}
    for a in range(dim):
        sets[f"min{a}"] = np.flatnonzero(ijk[:, a] == 0)
        sets[f"max{a}"] = np.flatnonzero(ijk[:, a] == div[a])
    if perturb:
        h = lengths / div
        interior = np.all((ijk > 0) & (ijk < div), axis=1)
        rng = np.random.default_rng(seed)
        grid[interior] += perturb * h * rng.uniform(-1, 1, (interior.sum(), dim))
    pts = grid + origin
    return Mesh(pts, orient_cells(pts, cells), None, sets)


def _split_cells(idx: np.ndarray, dim: int) -> np.ndarray:
    if dim == 2:
        a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
        c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
        return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    corner = {}
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                sl = tuple(slice(s, s + n - 1) for s, n in zip((i, j, k), idx.shape))
                corner[(i, j, k)] = idx[sl].ravel()
    # Kuhn split of each hex along the main diagonal (0,0,0)-(1,1,1): six tetrahedra, conforming.
    tets = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        path = [(0, 0, 0)]
        for ax in perm:
            nxt = list(path[-1])
            nxt[ax] = 1
            path.append(tuple(nxt))
        tets.append(np.stack([corner[p] for p in path], 1))
    return np.concatenate(tets)
