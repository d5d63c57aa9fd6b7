"""Two-level preconditioner for CG without pyamg: geometric aggregation, one direct coarse solve.

Nodes are grouped by binning their coordinates into cubes of about ``width^dim`` nodes (``width`` node
spacings a side); the coarse space is the nodal translations of each group, smoothed by one damped
block-Jacobi step (smoothed aggregation), and the coarse matrix ``P^T A P`` is factorised by SuperLU.
One application is a symmetric two-level cycle: a damped block-Jacobi sweep, the coarse correction, a
second sweep.  Used by :mod:`.iterative` when pyamg is missing and node coordinates are known: its
iteration count stays near 100 from 30k to 300k DOFs where block Jacobi alone needs 600 to 1300
(docs/bench/scaling.md).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

#: Group size: nodes per aggregate edge.
WIDTH = 3.0


def aggregates(points: np.ndarray, width: float = WIDTH) -> np.ndarray:
    """Aggregate index (0..n_agg-1) of every node: occupied cells of a grid of ``width`` mean node spacings."""
    span = np.ptp(points, axis=0)
    span = np.where(span > 0, span, 1.0)
    spacing = (np.prod(span) / len(points)) ** (1.0 / points.shape[1])
    cell = np.floor((points - points.min(axis=0)) / (width * spacing)).astype(np.int64)
    key = np.ravel_multi_index(cell.T, tuple(cell.max(axis=0) + 1))
    return np.unique(key, return_inverse=True)[1].ravel()


def _lambda_max(A, M, iterations: int = 15) -> float:
    """Largest eigenvalue of ``M A`` by power iteration from a fixed start (an estimate from below)."""
    x = np.random.default_rng(0).standard_normal(A.shape[0])
    lam = 1.0
    for _ in range(iterations):
        x = M @ (A @ x)
        lam = np.linalg.norm(x)
        x /= lam
    return float(lam)


def two_level(A: sp.csr_matrix, M: sp.spmatrix, points: np.ndarray, keep: np.ndarray, width: float = WIDTH):
    """``apply(r)`` of the two-level cycle for SPD ``A`` (held DOFs decoupled), block-Jacobi inverse ``M``,
    node ``points`` (n_nodes, dim) and the free-DOF indicator ``keep`` (n,); raises RuntimeError when the
    coarse matrix cannot be factorised."""
    n_nodes, dim = points.shape
    agg = aggregates(points, width)
    cols = (agg[:, None] * dim + np.arange(dim)).ravel()
    P = sp.csr_matrix((keep, (np.arange(n_nodes * dim), cols)), shape=(n_nodes * dim, (agg.max() + 1) * dim))
    used = np.flatnonzero(np.diff(P.tocsc().indptr) > 0)          # groups of held nodes only: no column
    P = P[:, used]
    omega = 1.0 / _lambda_max(A, M)
    P = (P - (4.0 / 3.0) * omega * (M @ (A @ P))).tocsr()        # one damped Jacobi step
    coarse = (P.T @ (A @ P)).tocsc()
    try:
        lu = spla.splu(coarse, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    except RuntimeError as exc:
        raise RuntimeError(f"coarse matrix of the two-level preconditioner is singular ({exc})") from exc
    PT = P.T.tocsr()

    def apply(r):
        x = omega * (M @ r)
        x += P @ lu.solve(PT @ (r - A @ x))
        return x + omega * (M @ (r - A @ x))
    apply.matrices = (P, PT, M)
    apply.factor = lu
    return apply
