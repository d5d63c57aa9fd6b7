"""The ROI solve ``(K + C) u = f`` under compliance and/or conventional boundary conditions.

Conventional conditions: zero displacement on node sets (``fixed``) and zero normal displacement on node
sets (``normal``: an axis per set, or per-node unit normals).  Normal constraints are imposed exactly by
the change of variables ``u = T v`` (tangent bases at constrained nodes), so the reduced system
``T^T (K + C) T`` stays symmetric positive definite.  One factorisation serves every query; a palpation
(prescribed displacement at a few nodes) reuses it through the solver's Schur complement.

Force queries loaded at a few DOFs ``L`` (a load at a node, or a point load spread over an element's
nodes) need only the columns ``R_L = T (T^T A T)^-1 T^T E_L`` of the model's inverse: ``u = R_L f_L``.
When the whole response matrix ``R = T (T^T A T)^-1 T^T`` ((n d)^2 doubles) fits ``precompute_bytes``
(default :data:`PRECOMPUTE_BYTES`, 64 MiB: up to about 2900 DOFs) it is built at construction by one
dense Cholesky factorisation and inversion (LAPACK potrf + potri) of the reduced matrix: the 3D
phantom's ROI (1323 DOFs, 13 MiB) in about 0.13 s, the pelvis ROI (960 DOFs, 8 MiB) in 0.05 s, single
threaded, against 0.03-0.25 s for its sparse factorisation; every force query is then one product
with the loaded rows (0.01 ms instead of 0.13-0.64 ms for a sparse solve; ``python -m cbc_ros.bench
tradeoff``).  This is the precomputed response (Green's function) of real-time surgical simulators,
affordable because the ROI is small: the full 3D phantom's would take 890 MiB.  Larger models keep
columns per loaded DOF set instead (least recently used first out, within a memory budget) from the
second query at a set on; the first query of a set is one sparse solve, so loads that move on each
query cost no more than without the cache.  Prescribed-displacement queries (palpations) always use
the sparse factor.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.linalg.lapack as lapack
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..fem.mesh import rigid_modes
from ..linalg.lowrank import LowRankSolver
from ..linalg.solve import LinearSolver, ResponseCache, SolveError
from ..scene.model import RoiModel
from .compliance import Compliance, CoupledCompliance

log = logging.getLogger(__name__)

PRECOMPUTE_BYTES = 64 * 2**20     # largest precomputed response matrix (bytes); RoiSolver's default


def _tangent_basis(normals: np.ndarray) -> np.ndarray:
    """Orthonormal basis (d x (d - r)) of the directions orthogonal to all rows of ``normals`` (r x d)."""
    _, s, vt = np.linalg.svd(np.atleast_2d(normals))
    rank = int(np.sum(s > 1e-12 * s.max()))
    return vt[rank:].T


class RoiSolver:
    """Factorised ROI model with compliance C and conventional boundary conditions.

    roi: the ROI model (its own fixed nodes are always held); compliance: a :class:`Compliance`, a
    sparse/dense matrix over all ROI DOFs, or None; fixed: extra node sets held at zero; normal:
    list of ``(nodes, axis_or_normals)`` with zero normal displacement; precompute_bytes: the response
    matrix is precomputed when it takes at most this many bytes (0: never; module docstring).
    """

    def __init__(self, roi: RoiModel, compliance=None, fixed=(), normal=(),
                 precompute_bytes: int = PRECOMPUTE_BYTES):
        self.roi = roi
        n, d = roi.mesh.n_nodes, roi.dim
        small = (n * d) ** 2 * 8 <= precompute_bytes
        low_rank = isinstance(compliance, CoupledCompliance) and compliance.low_rank and not small
        if low_rank:
            _check_compliance(compliance, n, d)
            P, C = compliance.restriction, compliance.coupled
            A = spla.LinearOperator((n * d, n * d), dtype=float,
                                    matvec=lambda x: roi.K @ x + P.T @ (C @ (P @ x)),
                                    matmat=lambda X: roi.K @ X + P.T @ (C @ (P @ X)))
        else:
            A = roi.K if compliance is None else roi.K + _compliance_matrix(compliance, n, d)
        held = np.unique(np.concatenate([roi.fixed] + [_nodes(f, n, "fixed") for f in fixed]))
        self.T, self.node_cols = self._transform(n, d, held, normal)
        if held.size == 0 and not normal:
            self._check_held(A)
        Tc = self.T.tocsc()
        node_of_col = Tc.indices[Tc.indptr[:-1]] // d                         # each reduced DOF's node
        if low_rank:
            Ar = None
            self._solver = LowRankSolver((self.T.T @ roi.K @ self.T).tocsr(), (self.T.T @ P.T).tocsc(), C,
                                         roi.mesh.points[node_of_col])
        else:
            Ar = (self.T.T @ A @ self.T).tocsr()
            self._solver = LinearSolver(Ar, (), coords=roi.mesh.points[node_of_col])
        self.A = A
        self._Tt = self.T.T.tocsr()
        self._responses = ResponseCache()
        self.response = self._precompute(Ar, bool(normal)) if small else None

    def _precompute(self, Ar, tangent_bases: bool):
        """The dense response matrix ``R`` (n d, n d), or None when the reduced matrix is not numerically
        positive definite for a dense Cholesky (the sparse factor answers then).  Without normal
        constraints (``tangent_bases`` false) T only drops held DOFs and R is the inverse spread out."""
        c, info = lapack.dpotrf(Ar.toarray(), lower=1, overwrite_a=1)
        if info == 0:
            inv, info = lapack.dpotri(c, lower=1, overwrite_c=1)
        if info != 0:
            log.info("response matrix not precomputed: dense Cholesky failed (LAPACK info %d)", info)
            return None
        inv = np.tril(inv)
        inv += np.tril(inv, -1).T                          # potri fills the lower triangle only
        n_dofs = self.T.shape[0]
        if not tangent_bases:
            rows = _selected_rows(self.T)
            R = np.zeros((n_dofs, n_dofs))
            R[np.ix_(rows, rows)] = inv
        else:
            R = self.T @ (self.T @ inv).T                  # T inv T^T, symmetric to round-off
            R = 0.5 * (R + R.T)
        return R if np.all(np.isfinite(R)) else None

    def _transform(self, n, d, held, normal):
        normals = {}
        for nodes, direction in normal:
            nodes = _nodes(nodes, n, "normal")
            dirs = _normals(direction, nodes, d)
            for node, nv in zip(nodes.tolist(), dirs):
                normals.setdefault(node, []).append(nv)
        held_set = set(held.tolist())
        rows, cols, vals, node_cols = [], [], [], {}
        c = 0
        for node in range(n):
            if node in held_set:
                continue
            B = _tangent_basis(np.array(normals[node])) if node in normals else np.eye(d)
            r, k = np.indices(B.shape).reshape(2, -1)
            rows.append(node * d + r)
            cols.append(c + k)
            vals.append(B[r, k])
            if B.shape[1] == d:
                node_cols[node] = c
            c += B.shape[1]
        T = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n * d, c))
        return T, node_cols

    def _check_held(self, A):
        R, _ = np.linalg.qr(rigid_modes(self.roi.mesh.points))   # orthonormal: free of the ROI's size and units
        E = R.T @ (A @ R)
        scale = abs(self.roi.K.diagonal()).max()
        if np.linalg.eigvalsh(0.5 * (E + E.T)).min() <= 1e-10 * scale:
            raise SolveError("the ROI is not held: it has no fixed nodes and its compliance does not resist "
                             "every rigid-body motion (K + C is singular)")

    def solve(self, forces=None, nodes=None, values=None) -> np.ndarray:
        """ROI displacements (m), shape (n, d) or (q, n, d) for q stacked queries.

        forces: nodal forces (N), (n, d) or (q, n, d); nodes / values: prescribed displacement (m) of
        ``nodes`` (k,), values (k, d) or (q, k, d).  Prescribed nodes must not be held or normal-constrained.
        """
        n, d = self.roi.mesh.n_nodes, self.roi.dim
        q = _batch(forces, 3) or _batch(values, 3)
        F = np.zeros((q or 1, n, d)) if forces is None else _queries(forces, n, d, "forces")
        if forces is not None and (nodes is None or not len(nodes)):
            u = self._force_response(F.reshape(F.shape[0], -1)).reshape(-1, n, d)
            return u if q else u[0]
        rhs = self._Tt @ F.reshape(F.shape[0], -1).T                   # (n_red, q)
        extra = vals = None
        if nodes is not None and len(nodes):
            nodes = np.asarray(nodes, np.int64).ravel()
            missing = [int(i) for i in nodes if int(i) not in self.node_cols]
            if missing:
                raise ValueError(f"cannot prescribe displacement at held or constrained node(s) {missing}")
            extra = np.concatenate([self.node_cols[int(i)] + np.arange(d) for i in nodes])
            vals = _queries(values, nodes.size, d, "values").reshape(-1, nodes.size * d).T  # (k d, q)
            if vals.shape[1] != rhs.shape[1]:
                if min(vals.shape[1], rhs.shape[1]) != 1:
                    raise ValueError(f"{rhs.shape[1]} force queries but {vals.shape[1]} displacement queries")
                width = max(vals.shape[1], rhs.shape[1])
                rhs = np.broadcast_to(rhs, (rhs.shape[0], width))
                vals = np.broadcast_to(vals, (vals.shape[0], width))
        if extra is None:
            v = self._solver.displacements(np.ascontiguousarray(rhs))
        else:
            v, _ = self._solver.solve(rhs, extra_dofs=extra, extra_values=vals)
        u = (self.T @ v).T.reshape(-1, n, d)
        return u if q else u[0]

    def _force_response(self, F: np.ndarray) -> np.ndarray:
        """Displacements (q, n d) for loads F (q, n d): the precomputed response matrix's loaded rows, else
        cached response columns at the loaded DOFs, else one sparse solve (see the module docstring)."""
        loaded = np.flatnonzero(F.any(axis=0))
        R = self.response[loaded] if self.response is not None else \
            self._responses.get(loaded, self.response_columns)
        if R is None:
            u = (self.T @ self._solver.displacements(self._Tt @ F.T)).T
        else:
            u = F[:, loaded] @ R
        if not np.all(np.isfinite(u)):
            raise SolveError("solve produced non-finite displacements")
        return u

    def response_columns(self, dofs: np.ndarray) -> np.ndarray:
        """``R_L^T`` (k, n d): the displacement of every DOF per unit load at each of the k DOFs ``dofs``
        (ROI DOF indices, node-major): rows of the precomputed response matrix when there is one (R is
        symmetric), else one multi-right-hand-side solve of the factor on the k unit loads."""
        dofs = np.asarray(dofs, np.int64).ravel()
        if self.response is not None:
            return self.response[dofs]
        E = self._Tt[:, dofs].toarray()
        return np.ascontiguousarray((self.T @ self._solver.displacements(E)).T)

    def reactions(self, u: np.ndarray, forces=None) -> np.ndarray:
        """Nodal forces ``(K + C) u - f`` (N), nonzero where displacement is held or prescribed."""
        n, d = self.roi.mesh.n_nodes, self.roi.dim
        f = 0.0 if forces is None else np.asarray(forces, float).reshape(-1)
        return (self.A @ np.asarray(u, float).reshape(-1) - f).reshape(n, d)


def _selected_rows(T) -> np.ndarray:
    """Row of the single unit entry in each column of a selection matrix T (no normal constraints)."""
    coo = T.tocoo()
    unit = coo.data != 0.0                          # T stores the tangent bases' zeros explicitly
    rows = np.empty(T.shape[1], np.int64)
    rows[coo.col[unit]] = coo.row[unit]
    return rows


def _check_compliance(compliance: Compliance, n: int, d: int) -> None:
    """ValueError when a compliance does not fit the ROI (dimension, node range)."""
    if compliance.nodes.size and compliance.dim != d:
        raise ValueError(f"compliance has {compliance.dim}D blocks but the ROI is {d}D")
    bad = compliance.nodes[compliance.nodes >= n]
    if bad.size:
        raise ValueError(f"compliance node(s) {bad[:10].tolist()} outside the ROI's nodes [0, {n})")


def _compliance_matrix(compliance, n: int, d: int) -> sp.csr_matrix:
    """The compliance over all ROI DOFs, checked against the ROI (dimension, node range, shape)."""
    if isinstance(compliance, Compliance):
        _check_compliance(compliance, n, d)
        return compliance.matrix(n)
    C = sp.csr_matrix(compliance)
    if C.shape != (n * d, n * d):
        raise ValueError(f"compliance matrix must be ({n * d}, {n * d}) for this ROI, got {C.shape}")
    if not np.all(np.isfinite(C.data)):
        raise ValueError("compliance matrix has non-finite entries")
    return C


def _nodes(nodes, n: int, name: str) -> np.ndarray:
    """Integer node indices in [0, n); raises ValueError naming the condition ``name``."""
    a = np.asarray(nodes).ravel()
    if a.size and (a.dtype.kind not in "iu" or a.min() < 0 or a.max() >= n):
        raise ValueError(f"{name} nodes must be integers in [0, {n}), got {a[:10].tolist()}")
    return a.astype(np.int64)


def _normals(direction, nodes: np.ndarray, d: int) -> np.ndarray:
    """Per-node normals (k, d) from an axis index, one vector or one vector per node."""
    dirs = np.asarray(direction)
    if dirs.ndim == 0:
        if dirs.dtype.kind not in "iu" or not 0 <= int(dirs) < d:
            raise ValueError(f"normal axis must be an integer in [0, {d}), got {direction!r}")
        dirs = np.eye(d)[int(dirs)]
    dirs = np.asarray(dirs, float)
    if dirs.shape not in ((d,), (nodes.size, d)):
        raise ValueError(f"normals must have shape ({d},) or ({nodes.size}, {d}), got {dirs.shape}")
    dirs = np.broadcast_to(dirs, (nodes.size, d))
    length = np.linalg.norm(dirs, axis=1) if nodes.size else np.ones(0)
    bad = np.flatnonzero(~(np.isfinite(length) & (length > 0)))
    if bad.size:
        raise ValueError(f"normal of node {nodes[bad[0]]} is zero or not finite: {dirs[bad[0]].tolist()}")
    return dirs


def _batch(a, nd):
    return None if a is None or np.ndim(a) < nd else np.shape(a)[0]


def _queries(a, k: int, d: int, name: str) -> np.ndarray:
    """``a`` as (q, k, d): accepts (k, d), (k d,) or (q, k, d); raises ValueError naming ``name`` otherwise."""
    a = np.asarray(a, float)
    if a.shape in ((k, d), (k * d,)):
        return a.reshape(1, k, d)
    if a.ndim == 3 and a.shape[1:] == (k, d):
        return a
    raise ValueError(f"{name} must have shape ({k}, {d}) or (q, {k}, {d}), got {a.shape}")


def delta(u, d, d0: float) -> float:
    """The paper's error: mean Euclidean nodal error over all nodes divided by d0 (a fraction)."""
    u, d = np.asarray(u, float), np.asarray(d, float)
    return float(np.linalg.norm(u - d, axis=-1).mean() / d0)
