"""Precomputed responses on a loadable node set: force, contact-only and displacement queries as products.

Loads in real use act on a small, known set of nodes L (the ROI's free skin, a planned needle path).  The
response columns ``R_L = T (T^T A T)^-1 T^T E_L`` (n d x |L| d, A = K + C, T the solver's constraint basis,
E_L the unit loads on L's DOFs) are computed once per model by one multi-right-hand-side solve of the
solver's factorisation (:meth:`~cbc_ros.core.cbc.roi.RoiSolver.response_columns`, a chunk of unit loads
at a time so that the temporaries stay near ``chunk_bytes``; rows of the whole response matrix when the
solver holds it).  Then, for loads f on nodes of L (James and Pai's precomputed Green's functions):

- force query, full field: ``u = R_L[:, cols] f`` (:meth:`Responses.forces`, :meth:`Responses.solve`);
- contact-only: the displacement at the loaded nodes only, ``R_LL[cols, cols] f`` from the block
  ``R_LL = E_L^T R_L`` (|L| d square, always float64), never forming the field (:meth:`Responses.contact`);
- displacement query at k nodes of L (capacitance matrix): ``S = R_LL[cols, cols]`` (k d square, SPD),
  ``S lam = g`` gives the forces lam that produce the prescribed g, then ``u = R_L[:, cols] lam``; lam are
  the reactions ``(K + C) u`` at those nodes (:meth:`Responses.displace`).

Every query takes one load case or a batch (q, ., d), with the same nodes for every case or nodes per
case (q, k).  Loads on other nodes fall back to the solver's solve; ``counts`` counts the cases answered
by each path.  Memory: ``|L| d (n d)`` numbers of ``dtype`` plus ``(|L| d)^2`` doubles; above ``budget``
the constructor raises :class:`BudgetError` (naming the budget and the bytes needed: the caller chooses
float32, a smaller set, or the solver alone).  float32 columns: measured on the test scenes
(test/cbc/test_cbc_responses.py) the field differs from float64 by at most 3e-8 of its largest entry for
loads at shared nodes, 1.7e-7 for batches with nodes per case (their sparse product accumulates in
float32) and 3e-7 for displacement queries (the bound the tests assert: 1e-6; the phantoms' figures are in
docs/speed_accuracy.md); the block stays float64, so contact-only answers and capacitance forces keep
float64 accuracy and only the synthesised field carries the float32 rounding.
"""
from __future__ import annotations

import logging
import threading
import time

import numpy as np
import scipy.linalg.lapack as lapack
import scipy.sparse as sp

from ..linalg.solve import SolveError
from .roi import RoiSolver

log = logging.getLogger(__name__)

RESPONSE_BUDGET = 2**30        # default bytes for the columns and their block (Responses' budget)
CHUNK_BYTES = 64 * 2**20       # default bytes of the temporaries per chunk of unit loads
MIN_CHUNK = 64                 # default least unit loads per chunk: the factor is read once per 64 columns at most
DTYPES = ("float64", "float32")
_COUNT_LOCK = threading.Lock()    # one for every instance: a counts dict may be shared


class BudgetError(ValueError):
    """The response columns of a loadable set would take more memory than the budget allows."""


def loadable_nodes(roi, which) -> np.ndarray:
    """Sorted unique ROI nodes of ``which``: 'skin' (``roi.classes['surface']``), 'all', or node indices."""
    n = roi.mesh.n_nodes
    if isinstance(which, str):
        if which == "skin":
            return roi.classes["surface"].astype(np.int64)
        if which == "all":
            return np.arange(n, dtype=np.int64)
        raise ValueError(f"loadable must be 'skin', 'all' or node indices, got {which!r}")
    a = np.asarray(which).ravel()
    if a.size == 0 or a.dtype.kind not in "iu" or a.min() < 0 or a.max() >= n:
        raise ValueError(f"loadable nodes must be a nonempty array of integers in [0, {n}), got {a[:10].tolist()}")
    return np.unique(a.astype(np.int64))


class Responses:
    """Response columns of an :class:`~cbc_ros.core.cbc.roi.RoiSolver` on loadable nodes (module docstring).

    solver: any RoiSolver (node-wise, coupled or low-rank compliance, conventional conditions); nodes:
    'skin', 'all' or node indices (:func:`loadable_nodes`); dtype: 'float64' or 'float32' for the columns;
    budget: bytes allowed for columns and block (:class:`BudgetError` above it); chunk_bytes: temporaries
    per chunk of the build (about 4 arrays of n d doubles per unit load), but at least ``min_chunk`` unit
    loads per chunk (a solve reads the whole factor: at 2.5 mm 64 loads at once build the columns 25 %
    faster than 33); counts: a dict to count into (e.g. shared by a server's successive models), else a new
    one.  Attributes: ``nodes``, ``columns`` (``R_L^T``, |L| d x n d), ``block``
    (``R_LL``), ``nbytes``, ``build_s``, ``counts`` ({'columns', 'solve'}: cases per path).
    """

    def __init__(self, solver: RoiSolver, nodes="skin", dtype: str = "float64", budget: int = RESPONSE_BUDGET,
                 chunk_bytes: int = CHUNK_BYTES, min_chunk: int = MIN_CHUNK, counts: dict | None = None):
        if str(dtype) not in DTYPES:
            raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
        t0 = time.perf_counter()
        self.solver, self.dtype = solver, np.dtype(str(dtype))
        n, d = solver.roi.mesh.n_nodes, solver.roi.dim
        self.nodes = loadable_nodes(solver.roi, nodes)
        self._n, self._d = n, d
        self.position = np.full(n, -1, np.int64)
        self.position[self.nodes] = np.arange(self.nodes.size)
        # each node's rows of the columns (-1: not loadable); n more rows of -1 catch negative node indices
        rows = np.where(self.position[:, None] < 0, -1, self.position[:, None] * d + np.arange(d))
        self._rows = np.vstack([rows, np.full((n, d), -1)])
        self._prescribable = np.zeros(n, bool)
        self._prescribable[list(solver.node_cols)] = True
        dofs = (self.nodes[:, None] * d + np.arange(d)).ravel()
        m = dofs.size
        self.nbytes = m * n * d * self.dtype.itemsize + m * m * 8
        if self.nbytes > budget:
            raise BudgetError(f"response columns of {self.nodes.size} loadable nodes ({m} x {n * d} {self.dtype}) "
                              f"and their block need {self.nbytes / 2**20:.1f} MiB, above the budget of "
                              f"{budget / 2**20:.1f} MiB (budget={budget}); use float32, fewer loadable nodes "
                              f"or a larger budget")
        self.columns = np.empty((m, n * d), self.dtype)
        self.block = np.empty((m, m))
        step = max(1, int(min_chunk), int(chunk_bytes) // (n * d * 8 * 4))    # E, the solve's copies, T v
        for s in range(0, m, step):
            R = solver.response_columns(dofs[s:s + step])
            self.block[s:s + step] = R[:, dofs]
            self.columns[s:s + step] = R
        self.block = 0.5 * (self.block + self.block.T)
        self._own = None                         # contact_one's per-node blocks, made on first use
        self.counts = {"columns": 0, "solve": 0} if counts is None else counts
        for key in ("columns", "solve"):
            self.counts.setdefault(key, 0)
        self.build_s = time.perf_counter() - t0
        log.info("response columns: %d loadable nodes, %d x %d %s, %.1f MiB in %.3f s", self.nodes.size, m, n * d,
                 self.dtype, self.nbytes / 2**20, self.build_s)

    def _count(self, path: str, q: int) -> None:
        with _COUNT_LOCK:
            self.counts[path] += q

    def _cols(self, nodes: np.ndarray):
        """Rows of the columns for nodes (k,) or (q, k) -> (kd,) or (q, kd); None if one is not loadable."""
        try:
            cols = self._rows.take(nodes, 0)
        except IndexError:
            cols = None
        if cols is None or cols.min() < 0:
            if nodes.min() < 0 or nodes.max() >= self._n:
                raise ValueError(f"nodes must be (k,) or (q, k) integers in [0, {self._n}), got "
                                 f"{nodes.ravel()[:10].tolist()}")
            return None
        return cols.reshape(*nodes.shape[:-1], -1)

    def _field(self, cols, f) -> np.ndarray:
        """``f R_L[:, cols]^T`` (q, n d) for f (q, kd): one product for shared cols, a sparse one per case."""
        if cols.ndim == 1:
            return f @ self.columns.take(cols, 0)
        q, kd = f.shape
        F = sp.csr_matrix((f.ravel().astype(self.dtype), cols.ravel(), np.arange(q + 1) * kd),
                          shape=(q, self.columns.shape[0]))
        return np.asarray(F @ self.columns, float)

    def forces(self, nodes, forces) -> np.ndarray:
        """Full field (n, d) or (q, n, d) for forces (k, d) or (q, k, d) at ``nodes`` (k,) or (q, k)."""
        nodes, f, q = self._query(nodes, forces, "forces")
        n, d = self._n, self._d
        cols = self._cols(nodes)
        if cols is None:
            u = self.solver.solve(forces=self._dense(nodes, f)).reshape(-1, n * d)
            self._count("solve", u.shape[0])
        else:
            u = self._field(cols, f.reshape(f.shape[0], -1))
            self._count("columns", u.shape[0])
        return u.reshape(-1, n, d) if q else u.reshape(n, d)

    def contact(self, nodes, forces) -> np.ndarray:
        """Displacements (k, d) or (q, k, d) at the loaded ``nodes`` only, for forces at them (the haptic path)."""
        nodes, f, q = self._query(nodes, forces, "forces")
        d = self._d
        cols = self._cols(nodes)
        if cols is None:
            u = self.solver.solve(forces=self._dense(nodes, f))
            u = u.reshape(-1, *u.shape[-2:])[np.arange(f.shape[0])[:, None], nodes]
            self._count("solve", f.shape[0])
        elif cols.ndim == 1:
            u = f.reshape(f.shape[0], -1) @ self.block.take(cols, 0).take(cols, 1)
            self._count("columns", f.shape[0])
        else:
            u = np.einsum("qij,qj->qi", self.block[cols[:, :, None], cols[:, None, :]], f.reshape(f.shape[0], -1))
            self._count("columns", f.shape[0])
        return u.reshape(-1, nodes.shape[-1], d) if q else u.reshape(-1, d)

    def contact_one(self, node: int, force) -> tuple | None:
        """The displacement (a tuple of d floats) at ``node`` for the single force ``force`` (d floats) there, from
        the node's own d x d block of ``R_LL`` in plain Python: the haptic path, no array made per call.  None
        when ``node`` is not a loadable node (the caller then takes the general path).  Equals
        ``contact([node], [force])[0]`` to round-off (the block is symmetric); counted as one ``columns`` case."""
        own = self._own
        if own is None:                           # once per model: each loadable node's block, as Python floats
            d = self._d
            b = self.block.reshape(self.nodes.size, d, self.nodes.size, d)
            own = self._own = (self.position.tolist(),
                               [b[i, :, i, :].ravel().tolist() for i in range(self.nodes.size)])
        position, blocks = own
        i = position[node] if 0 <= node < self._n else -1
        if i < 0:
            return None
        b, d = blocks[i], self._d
        if d == 3:
            f0, f1, f2 = force
            u = (b[0] * f0 + b[1] * f1 + b[2] * f2, b[3] * f0 + b[4] * f1 + b[5] * f2,
                 b[6] * f0 + b[7] * f1 + b[8] * f2)
        else:
            u = tuple(sum(b[r * d + c] * force[c] for c in range(d)) for r in range(d))
        self._count("columns", 1)
        return u

    def displace(self, nodes, values, field: bool = True):
        """Prescribed displacements (k, d) or (q, k, d) at ``nodes`` (k,) or (q, k): ``(u, reactions)`` with u
        the full field (n, d) / (q, n, d) (None when ``field`` is false: the contact-only answer) and the
        reactions ``(K + C) u`` at those nodes (k, d) / (q, k, d), the forces the probe applies."""
        nodes, g, q = self._query(nodes, values, "values")
        n, d = self._n, self._d
        cols = self._cols(nodes)                                  # checks the range
        ok = self._prescribable.take(nodes)
        if not ok.all() or (nodes.shape[-1] > 1 and np.any(np.diff(np.sort(nodes, axis=-1), axis=-1) == 0)):
            raise ValueError(f"cannot prescribe displacement at held, constrained or repeated node(s) "
                             f"{np.unique(nodes[~ok]).tolist() or nodes.tolist()}")
        g = g.reshape(g.shape[0], -1)
        if cols is None:
            u, lam = self._displace_by_solve(nodes, g)
            self._count("solve", g.shape[0])
        else:
            if cols.ndim == 1:
                _, x, info = lapack.dposv(self.block.take(cols, 0).take(cols, 1), g.T)
                if info != 0:
                    raise SolveError(f"capacitance matrix of nodes {nodes.tolist()} is not positive definite "
                                     f"(LAPACK dposv info {info})")
                lam = x.T
            else:
                lam = np.linalg.solve(self.block[cols[:, :, None], cols[:, None, :]], g[..., None])[..., 0]
            u = self._field(cols, lam) if field else None
            self._count("columns", g.shape[0])
        lam = lam.reshape(-1, nodes.shape[-1], d)
        if u is not None:
            u = u.reshape(-1, n, d) if q else u.reshape(n, d)
        return u if field else None, lam if q else lam[0]

    def _displace_by_solve(self, nodes, g):
        """The fallback of :meth:`displace`: the solver's solve, one node set at a time."""
        s, n, d = self.solver, self._n, self._d
        sets = np.broadcast_to(np.atleast_2d(nodes), (g.shape[0], nodes.shape[-1]))
        u = np.stack([s.solve(nodes=row, values=gi.reshape(-1, d)) for row, gi in zip(sets, g)])
        lam = np.stack([s.reactions(ui)[row] for row, ui in zip(sets, u)])
        return u.reshape(g.shape[0], n * d), lam

    def solve(self, forces) -> np.ndarray:
        """Displacements (n, d) or (q, n, d) for nodal forces over all nodes (n, d) or (q, n, d), like
        :meth:`RoiSolver.solve`: a product when every loaded node is loadable, else the solver's solve."""
        n, d = self._n, self._d
        F = np.asarray(forces, float)
        if F.shape[-2:] != (n, d) or F.ndim not in (2, 3):
            raise ValueError(f"forces must have shape ({n}, {d}) or (q, {n}, {d}), got {F.shape}")
        Q = F.reshape(-1, n * d)
        loaded = np.flatnonzero(Q.any(axis=0))
        pos = self.position[loaded // d]
        if loaded.size == 0 or pos.min() < 0:
            self._count("solve", Q.shape[0])
            return self.solver.solve(forces=F)
        rows = pos * d + loaded % d
        sub = Q[:, loaded]
        if Q.shape[0] == 1 or np.count_nonzero(sub) > 0.5 * sub.size:
            u = sub @ self.columns[rows]
        else:
            S = sp.csr_matrix(sub.astype(self.dtype))
            S = sp.csr_matrix((S.data, rows[S.indices], S.indptr), shape=(Q.shape[0], self.columns.shape[0]))
            u = np.asarray(S @ self.columns, float)
        self._count("columns", Q.shape[0])
        return u.reshape(F.shape)

    def _query(self, nodes, a, name: str):
        """Nodes (k,) / (q, k) as int64 and ``a`` as (q, k, d), plus the batch size (None for one case); the
        nodes' range is checked by :meth:`_cols`."""
        n, d = self._n, self._d
        nodes = np.asarray(nodes)
        if nodes.ndim not in (1, 2) or nodes.shape[-1] == 0 or nodes.dtype.kind not in "iu":
            raise ValueError(f"nodes must be (k,) or (q, k) integers in [0, {n}), got shape {nodes.shape}")
        nodes = nodes.astype(np.int64, copy=False)
        k = nodes.shape[-1]
        a = np.asarray(a, float)
        q = a.shape[0] if a.ndim == 3 else None
        if a.shape[-2:] != (k, d) or a.ndim not in (2, 3) or (nodes.ndim == 2 and nodes.shape[0] != (q or 1)):
            raise ValueError(f"{name} must have shape ({k}, {d}) or (q, {k}, {d}) matching nodes {nodes.shape}, "
                             f"got {a.shape}")
        if nodes.ndim == 2 and q is None:
            nodes = nodes[0]
        return nodes, a.reshape(-1, k, d), q

    def _dense(self, nodes, f) -> np.ndarray:
        """Forces (q, k, d) at nodes (k,) / (q, k) spread over all nodes: (q, n, d) (repeats add up)."""
        F = np.zeros((f.shape[0], self._n, self._d))
        idx = np.broadcast_to(np.atleast_2d(nodes), f.shape[:2])
        np.add.at(F, (np.arange(f.shape[0])[:, None], idx), f)
        return F
