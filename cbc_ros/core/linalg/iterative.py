"""Preconditioned conjugate gradients for stiffness systems too large to factorise.

The held DOFs are decoupled (their rows and columns replaced by the identity), so the system keeps all n
DOFs and its nodal block structure: ``A = D K D + (I - D)`` with D the 0/1 diagonal of the DOFs left free.
DOFs pinned for a single solve (a palpation) are handled the same way inside CG: their entries of the
search direction, the residual and the preconditioned residual stay zero, which solves the system of the
remaining DOFs with the lifted right-hand side the caller passes.

Preconditioner: one V-cycle of smoothed-aggregation algebraic multigrid (pyamg, optional) with the
rigid-body modes as near-null space; without pyamg, a two-level cycle on geometric aggregates when the
node coordinates are known (:mod:`.twolevel`), else the inverses of the nodal diagonal blocks (block
Jacobi), which converges too but needs many more iterations (docs/bench/scaling.md).
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ..fem.mesh import rigid_modes
from .twolevel import two_level

try:                                        # optional: the core works without it
    import pyamg
except ImportError:                         # pragma: no cover - depends on the installation
    pyamg = None

log = logging.getLogger(__name__)

#: Default relative residual ``|b - A x| / |b|`` at which CG stops (see docs/bench/scaling.md for the
#: displacement error this leaves against the direct solve).
RTOL = 1e-10
# As in solve.factorize: rigid modes left free have a Rayleigh quotient of round-off size.
_SINGULAR_RTOL = 1e-14


class PcgError(RuntimeError):
    """CG failed: the system is not positive definite, or did not converge (re-raised as SolveError)."""


def amg_available() -> bool:
    """True when pyamg is importable (the AMG preconditioner is then used)."""
    return pyamg is not None


def near_null_space(K: sp.spmatrix, points=None):
    """``(modes (n, r), block size)``: the rigid-body modes from node ``points`` (n_nodes, dim); without
    points, the nodal translations when K (node-major DOFs) does not resist them, else ``(None, 1)``."""
    n = K.shape[0]
    if points is not None:
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[0] * points.shape[1] != n:
            raise ValueError(f"points must have shape (n_nodes, dim) with n_nodes * dim = {n}, "
                             f"got {points.shape}")
        return rigid_modes(points), points.shape[1]
    scale = abs(K).sum(axis=1).max() if K.nnz else 0.0
    for dim in (3, 2):
        if n % dim == 0 and n > dim:
            T = np.kron(np.ones((n // dim, 1)), np.eye(dim))
            if np.abs(K @ T).max() <= 1e-8 * scale:
                return T, dim
    return None, 1


class PcgSolver:
    """CG on ``K`` with the DOFs where ``held`` (bool, (n,)) is True kept at zero.

    modes: near-null space (n, r) for the aggregation (rigid-body modes) or None; block: DOFs per node;
    amg: use pyamg (default: when importable); points: node coordinates (n / block, block) for the
    two-level preconditioner used without pyamg; maxiter: CG iterations per right-hand side.
    """

    def __init__(self, K: sp.spmatrix, held: np.ndarray, modes=None, block: int = 1, rtol: float = RTOL,
                 amg: bool | None = None, maxiter: int | None = None, points=None):
        n = K.shape[0]
        if not rtol > 0:
            raise ValueError(f"rtol must be > 0, got {rtol}")
        self.n, self.rtol, self.held = n, float(rtol), np.asarray(held, bool)
        keep = (~self.held).astype(float)
        A = (sp.diags(keep) @ sp.csr_matrix(K) @ sp.diags(keep) + sp.diags(1.0 - keep)).tocsr()
        A.eliminate_zeros()
        self.A = A
        if modes is not None:
            modes = np.asarray(modes, dtype=float) * keep[:, None]
            self._check_held(modes)
        block = block if block > 1 and n % block == 0 else 1
        self.amg = amg_available() if amg is None else bool(amg)
        if self.amg and pyamg is None:
            raise ValueError("amg=True needs pyamg, which is not importable")
        coarse = not self.amg and points is not None and block > 1 and np.shape(points) == (n // block, block)
        self.method = "amg-pcg" if self.amg else "two-level-pcg" if coarse else \
            "block-jacobi-pcg" if block > 1 else "jacobi-pcg"
        if self.amg:
            self._precondition = self._amg(modes, block)
        else:
            self._precondition = _block_jacobi(A, block)
            if coarse:
                try:
                    self._precondition = two_level(A, self._precondition.__self__, np.asarray(points, float), keep)
                except RuntimeError as exc:
                    raise PcgError(str(exc)) from exc
        self.maxiter = maxiter or (1000 if self.amg or coarse else 20000)
        self.iterations: list[int] = []
        self.residuals: list[float] = []

    def _check_held(self, modes):
        """A mode of ``modes`` that the held DOFs do not resist (no energy) makes the system singular."""
        q, r = np.linalg.qr(modes)
        d = np.abs(np.diag(r))
        q = q[:, d > 1e-12 * d.max()] if d.size and d.max() > 0 else q[:, :0]
        if not q.shape[1]:
            return
        diag = self.A.diagonal()[~self.held]
        energy = sla.eigvalsh(q.T @ (self.A @ q))[0] / (diag.max() if diag.size else 1.0)
        if not energy > _SINGULAR_RTOL:
            raise PcgError(f"stiffness matrix is singular to working precision (a rigid-body mode with energy "
                           f"{energy:.3g} x its largest diagonal entry); is the model held against rigid motion?")

    def _amg(self, modes, block):
        A = self.A.tobsr(blocksize=(block, block)) if block > 1 else self.A
        ml = pyamg.smoothed_aggregation_solver(A, B=modes, symmetry="hermitian", max_coarse=500,
                                               coarse_solver="splu")
        self.hierarchy = ml
        return ml.aspreconditioner(cycle="V").matvec

    def memory_bytes(self) -> int:
        """Bytes of the operator and the preconditioner (the AMG hierarchy's matrices)."""
        return int(sum(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes for m in self.matrices()))

    def matrices(self) -> list:
        """The sparse matrices CG and its preconditioner keep (operator, hierarchy or factor)."""
        mats = [self.A]
        if self.amg:
            for lvl in self.hierarchy.levels:
                mats += [getattr(lvl, k) for k in ("A", "P", "R") if getattr(lvl, k, None) is not None]
        elif hasattr(self._precondition, "matrices"):
            mats += [*self._precondition.matrices, self._precondition.factor.L, self._precondition.factor.U]
        else:
            mats.append(self._precondition.__self__)
        return mats

    def solve(self, b: np.ndarray, pinned=None) -> np.ndarray:
        """Solutions (n,) or (n, k) for right-hand sides ``b``, zero at the held DOFs and at the DOF indices
        ``pinned`` (whose entries of b are ignored); one CG per column.  Raises :class:`PcgError`."""
        b = np.asarray(b, dtype=float)
        cols = b.reshape(self.n, -1)
        mask = self.held.copy()
        if pinned is not None:
            mask[np.asarray(pinned, np.int64)] = True
        out = np.zeros_like(cols)
        self.iterations, self.residuals = [], []
        for j in range(cols.shape[1]):
            out[:, j] = self._cg(np.where(mask, 0.0, cols[:, j]), mask)
        return out.reshape(b.shape)

    def _cg(self, b, mask):
        bnorm = np.linalg.norm(b)
        x = np.zeros_like(b)
        if bnorm == 0:
            self.iterations.append(0)
            self.residuals.append(0.0)
            return x
        r = b.copy()
        z = self._z(r, mask)
        p, rz = z.copy(), r @ z
        for it in range(1, self.maxiter + 1):
            q = self.A @ p
            q[mask] = 0.0
            pq = p @ q
            if not pq > 0:
                raise PcgError(f"stiffness matrix is not positive definite (p^T K p = {pq:.3g} at CG iteration "
                               f"{it}); is the model held against rigid motion?")
            alpha = rz / pq
            x += alpha * p
            r -= alpha * q
            if np.linalg.norm(r) <= self.rtol * bnorm:
                r = b - self.A @ x                  # the recurrence drifts: stop on the true residual
                r[mask] = 0.0
                if np.linalg.norm(r) <= self.rtol * bnorm:
                    self.iterations.append(it)
                    self.residuals.append(float(np.linalg.norm(r) / bnorm))
                    return x
            z = self._z(r, mask)
            rz_new = r @ z
            if not rz_new > 0:
                raise PcgError(f"preconditioner is not positive definite (r^T M r = {rz_new:.3g} at CG "
                               f"iteration {it}); is the stiffness matrix positive definite?")
            p = z + (rz_new / rz) * p
            rz = rz_new
        raise PcgError(f"conjugate gradients did not reach relative residual {self.rtol:g} in {self.maxiter} "
                       f"iterations ({self.method}; reached {np.linalg.norm(r) / bnorm:.3g})")

    def _z(self, r, mask):
        z = np.asarray(self._precondition(r), dtype=float).ravel()
        z[mask] = 0.0
        return z


def _block_jacobi(A: sp.csr_matrix, block: int):
    """``apply(r)``: the inverses of the (block x block) diagonal blocks of A times r."""
    n = A.shape[0]
    blocks = np.zeros((n // block, block, block))
    for a in range(block):
        for c in range(block):
            diag = A.diagonal(c - a)                    # entry (i, i + c - a) at index min(i, i + c - a)
            blocks[:, a, c] = diag[min(a, c)::block][: n // block]
    try:
        inv = np.linalg.inv(blocks)
    except np.linalg.LinAlgError as exc:
        raise PcgError("a nodal diagonal block of the stiffness matrix is singular") from exc
    if not np.all(np.isfinite(inv)):
        raise PcgError("a nodal diagonal block of the stiffness matrix is singular")
    return sp.bsr_matrix((inv, np.arange(n // block), np.arange(n // block + 1)), shape=(n, n)).dot
