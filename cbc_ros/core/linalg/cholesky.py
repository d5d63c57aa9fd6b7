"""Sparse Cholesky ``A = L L^T`` with dense blocks over a nested-dissection tree (multifrontal).

The unknowns are ordered by :func:`~cbc_ros.core.linalg.ordering.dissection_tree`: each supernode t (a leaf part
or a separator) is a set of consecutive unknowns ``I``, and the unknowns of its ancestors that the filled
factor couples to its subtree are its boundary ``B``.  In post-order, each supernode's dense front
``F = [[A_II, .], [A_BI, 0]]`` plus its children's update matrices (extend-add) is factorised as
``L_II = chol(F_II)``, ``L_BI = F_BI L_II^-T``, and leaves ``F_BB - L_BI L_BI^T`` to its parent (LAPACK
potrf, BLAS trsm and syrk; lower triangles only).  A solve is two sweeps of dense triangular solves and
products per supernode, so many right-hand sides run at BLAS3 speed; one right-hand side is bound by
reading L twice.  Memory: the dense blocks of L (3.4 M entries, 32 MiB with the diagonal blocks stored
square, at 8.6k 3D DOFs; 46 M at 60k: about n^1.35) plus the update matrices on the current root path.
The work is about n^2 on 3D meshes (the top separators' dense fronts).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.linalg import blas, lapack

from .ordering import dissection_tree

LEAF = 256          # unknowns of a part below which it is not split (a dense leaf front)


class NotPositiveDefinite(ArithmeticError):
    """A front whose pivot block is not numerically positive definite."""


class SupernodalCholesky:
    """Factor of a sparse SPD ``A`` (n, n); ``coords`` (n, dim) are its unknowns' positions, or None.

    With ``keep`` (indices), the other unknowns are eliminated only: :attr:`schur` is then the dense
    Schur complement ``A_kk - A_ke A_ee^-1 A_ek`` in ``keep``'s order (the root front, never factorised),
    and there is no :meth:`solve`.  Raises :class:`NotPositiveDefinite` naming the supernode whose pivot
    block failed.
    """

    schur = None

    def __init__(self, A: sp.spmatrix, coords=None, leaf: int = LEAF, keep=None):
        A = sp.csr_matrix(A)
        self.n = A.shape[0]
        if A.shape[1] != self.n:
            raise ValueError(f"matrix must be square, got shape {A.shape}")
        if coords is not None and (np.ndim(coords) != 2 or len(coords) != self.n):
            raise ValueError(f"coords must have shape ({self.n}, dim), got {np.shape(coords)}")
        if keep is None:
            self.perm, self.starts, self.parent = dissection_tree(A, coords, leaf)
        else:
            keep = np.asarray(keep, np.int64)
            elim = np.setdiff1d(np.arange(self.n), keep)
            p, starts, parent = dissection_tree(A[elim][:, elim], None if coords is None else
                                                np.asarray(coords)[elim], leaf)
            self.perm = np.concatenate([elim[p], keep])
            self.starts = np.append(starts, self.n)
            self.parent = np.append(np.where(parent < 0, parent.size, parent), -1)
        self._inverse = np.empty_like(self.perm)
        self._inverse[self.perm] = np.arange(self.n)
        Ap = sp.csc_matrix(A[self.perm][:, self.perm])
        Ap.sort_indices()
        self.bound = self._symbolic(Ap)
        self.L11, self.L21 = self._numeric(Ap, keep is not None)

    @property
    def nnz(self) -> int:
        """Entries stored in L (the dense blocks, both triangles of the diagonal blocks counted once)."""
        return int(sum(d.shape[0] * (d.shape[0] + 1) // 2 + o.size for d, o in zip(self.L11, self.L21)))

    def _symbolic(self, Ap):
        """Boundary (sorted new indices above the supernode) of every supernode."""
        bound, kids = [], [[] for _ in self.parent]
        for t, par in enumerate(self.parent):
            s, e = self.starts[t], self.starts[t + 1]
            rows = Ap.indices[Ap.indptr[s]:Ap.indptr[e]]
            b = np.unique(np.concatenate([rows[rows >= e]] + [bound[c][bound[c] >= e] for c in kids[t]]))
            bound.append(b)
            if par >= 0:
                kids[par].append(t)
        self._kids = kids
        return bound

    def _numeric(self, Ap, schur: bool):
        L11, L21, updates = [], [], {}
        for t in range(len(self.parent)):
            s, e, B = self.starts[t], self.starts[t + 1], self.bound[t]
            ni, nb = e - s, B.size
            F11, F21, F22 = (np.zeros(shape, order="F") for shape in ((ni, ni), (nb, ni), (nb, nb)))
            lo, hi = Ap.indptr[s], Ap.indptr[e]
            rows, vals = Ap.indices[lo:hi], Ap.data[lo:hi]
            cols = np.repeat(np.arange(ni), np.diff(Ap.indptr[s:e + 1]))
            inner, outer = (rows >= s) & (rows < e), rows >= e
            F11[rows[inner] - s, cols[inner]] = vals[inner]
            F21[np.searchsorted(B, rows[outer]), cols[outer]] = vals[outer]
            for c in self._kids[t]:
                U = updates.pop(c)
                Bc = self.bound[c]
                k = int(np.searchsorted(Bc, e))                     # Bc[:k] in this supernode, Bc[k:] in B
                i, o = Bc[:k] - s, np.searchsorted(B, Bc[k:])
                F11[np.ix_(i, i)] += U[:k, :k]
                F21[np.ix_(o, i)] += U[k:, :k]
                F22[np.ix_(o, o)] += U[k:, k:]
            if schur and t == len(self.parent) - 1:
                self.schur = np.tril(F11) + np.tril(F11, -1).T         # lower triangles only were summed
                break
            if ni:
                L, info = lapack.dpotrf(F11, lower=1, clean=1, overwrite_a=1)
                if info != 0 or not np.all(np.isfinite(np.diagonal(L))):
                    raise NotPositiveDefinite(f"pivot block of supernode {t} ({ni} unknowns) is not positive "
                                              f"definite (LAPACK info {info})")
                if nb:
                    F21 = blas.dtrsm(1.0, L, F21, side=1, lower=1, trans_a=1, overwrite_b=1)
                    F22 = blas.dsyrk(-1.0, F21, beta=1.0, c=F22, lower=1, overwrite_c=1)
            else:
                L = F11
            L11.append(L)
            L21.append(F21)
            if self.parent[t] >= 0:
                updates[t] = F22
        return L11, L21

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``A^-1 b`` for b (n,) or (n, k)."""
        if self.schur is not None:
            raise TypeError("a partial factorisation (keep=...) has no solve")
        b = np.asarray(b, dtype=float)
        X = np.ascontiguousarray(b.reshape(self.n, -1)[self.perm])      # a copy, in the factor's order
        if X.shape[1] == 1:
            X[:, 0] = self._solve_vector(X[:, 0])
        else:
            self._solve_matrix(X)
        return X[self._inverse].reshape(b.shape)

    def _active(self, X):
        """Supernodes that the forward sweep must visit: the nonempty ones with a nonzero right-hand side
        in their subtree (the others have zero solution there and send no update)."""
        loaded = np.concatenate([[0], np.cumsum(np.any(X != 0, axis=1))])
        live = loaded[self.starts[1:]] > loaded[self.starts[:-1]]
        for t, par in enumerate(self.parent):                   # post-order: children before parents
            if live[t] and par >= 0:
                live[par] = True
        return np.flatnonzero(live & (np.diff(self.starts) > 0))

    def _solve_matrix(self, X):
        starts, bound, L11, L21 = self.starts, self.bound, self.L11, self.L21
        live = self._active(X)
        for t in live:                             # forward: L y = b
            s, e = starts[t], starts[t + 1]
            Y = blas.dtrsm(1.0, L11[t], X[s:e].T, side=1, lower=1, trans_a=1, overwrite_b=1).T
            X[s:e] = Y
            if bound[t].size:
                X[bound[t]] -= L21[t] @ Y
        for t in range(len(L11) - 1, -1, -1):                      # backward: L^T x = y
            s, e = starts[t], starts[t + 1]
            if s == e:
                continue
            if bound[t].size:
                X[s:e] -= L21[t].T @ X[bound[t]]
            X[s:e] = blas.dtrsm(1.0, L11[t], X[s:e].T, side=1, lower=1, trans_a=0, overwrite_b=1).T

    def _solve_vector(self, x):
        starts, bound, L11, L21 = self.starts, self.bound, self.L11, self.L21
        live = self._active(x[:, None])
        for t in live:
            s, e = starts[t], starts[t + 1]
            y = blas.dtrsv(L11[t], x[s:e], lower=1)
            x[s:e] = y
            if bound[t].size:
                x[bound[t]] -= L21[t] @ y
        for t in range(len(L11) - 1, -1, -1):
            s, e = starts[t], starts[t + 1]
            if s == e:
                continue
            if bound[t].size:
                x[s:e] -= L21[t].T @ x[bound[t]]
            x[s:e] = blas.dtrsv(L11[t], x[s:e], lower=1, trans=1)
        return x
