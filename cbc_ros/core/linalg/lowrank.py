"""Solves with a sparse stiffness plus a low-rank compliance, ``(A + U C U^T) x = b``, without forming it.

A coarse interface compliance (:mod:`cbc_ros.core.scene.surface`) enters the ROI model as ``P^T C P``: dense on the
ROI's interface DOFs, so forming it would put an ``(m d)^2`` block into the sparse factorisation.  Instead
(Woodbury): factor the sparse ``A_a = A + a U U^T`` once (``a`` > 0, the median diagonal of C, keeps it
positive definite even where A alone has rigid modes), precompute ``Z = A_a^-1 U`` (one solve per
coarse DOF) and the small capacitance ``I + E S`` with ``S = U^T Z``, ``E = C - a I``.  Each solve is then
one sparse solve and two products: ``y = A_a^-1 b``, ``(I + E S) w = E U^T y``, ``x = y - Z w``; for a load
on few DOFs, ``U^T y = Z^T b`` reads only Z's loaded rows and ``x = A_a^-1 (b - U w)`` skips the product ``Z w``.
Memory: the factor plus Z (n x c doubles).
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .solve import LinearSolver, SolveError, factorize


_SPARSE_LOAD = 0.05   # loads on at most this fraction of the DOFs take the one-solve path of _solve


class LowRankSolver(LinearSolver):
    """:class:`~cbc_ros.core.linalg.solve.LinearSolver` (no fixed DOFs) for ``A + U C U^T``.

    A: (n, n) sparse SPD or PSD; U: (n, c) sparse; C: (c, c) dense symmetric PSD; coords: (n, dim)
    positions of the unknowns, for the factorisation's ordering (:func:`~cbc_ros.core.linalg.solve.factorize`).
    Extra prescribed DOFs and reactions work as in the base class.
    """

    def __init__(self, A: sp.spmatrix, U: sp.spmatrix, C: np.ndarray, coords=None):
        A, U = sp.csr_matrix(A), sp.csc_matrix(U)
        n, c = U.shape
        self.alpha = float(np.median(np.diag(C))) if c else 0.0
        if not self.alpha > 0.0:
            raise SolveError("low-rank compliance has no positive diagonal entry")
        base = factorize((A + self.alpha * (U @ U.T)).tocsc(), coords=coords)
        self._Z = base(U.toarray())
        self._U = U
        E = C - self.alpha * np.eye(c)
        self._E = E
        self._cap = sla.lu_factor(np.eye(c) + E @ (U.T @ self._Z))
        self._base = base
        self.K = spla.LinearOperator((n, n), matvec=lambda x: A @ x + U @ (C @ (U.T @ x)),
                                     matmat=lambda X: A @ X + U @ (C @ (U.T @ X)), dtype=float)
        self.fixed = np.zeros(0, np.int64)
        self.free = np.arange(n)
        self._free_pos = np.arange(n)
        self._Kfc = sp.csr_matrix((n, 0))
        self._extra_cache = None

    @property
    def n(self) -> int:
        """Number of DOFs."""
        return self._U.shape[0]

    def _solve(self, b: np.ndarray) -> np.ndarray:
        rows = np.flatnonzero(np.any(b != 0, axis=1) if b.ndim == 2 else b != 0)
        if rows.size > _SPARSE_LOAD * b.shape[0]:
            y = self._base(b)
            w = sla.lu_solve(self._cap, self._E @ (self._U.T @ y))
            return y - self._Z @ w
        # A load on a few DOFs: U^T y = Z^T b needs only Z's loaded rows, and then x = A_a^-1 (b - U w) is one
        # sparse solve without the n x c product Z w (the larger cost at thousands of coarse DOFs).
        w = sla.lu_solve(self._cap, self._E @ (self._Z[rows].T @ b[rows]))
        return self._base(b - self._U @ w)
