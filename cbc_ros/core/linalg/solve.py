"""Static solves K u = f with prescribed DOFs, factorising once and reusing the factorisation.

With the constrained DOFs c (prescribed values g) and the free DOFs f, the solve is the condensation
``K_ff u_f = f_f - K_fc g``; the reactions are ``r_c = K_cf u_f + K_cc g - f_c``.  Extra prescribed DOFs p
that vary from query to query reuse the same factorisation through a small Schur complement:
``u = A^-1 (f + E lam)`` with ``E^T A^-1 E lam = g_p - E^T A^-1 f`` (A = K_ff, E selects p).
:class:`ResponseCache` keeps such columns per DOF set for hot query loops (see :mod:`cbc_ros.core.cbc.roi`).

Above :data:`DIRECT_MAX_DOFS` free DOFs, :class:`LinearSolver` solves by preconditioned conjugate
gradients instead (:mod:`.iterative`: smoothed-aggregation AMG when pyamg is installed, else a two-level
cycle of :mod:`.twolevel` or block Jacobi); extra prescribed DOFs are then held inside CG (lifted right-hand side).
"""
from __future__ import annotations

import logging
import threading
from collections import OrderedDict

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .cholesky import NotPositiveDefinite, SupernodalCholesky
from .iterative import RTOL, PcgError, PcgSolver, near_null_space

log = logging.getLogger(__name__)


class SolveError(RuntimeError):
    """A system that cannot be solved (singular, not positive definite, non-finite result)."""


def factorize(A: sp.spmatrix, ordering: str = "MMD_AT_PLUS_A", coords=None):
    """Sparse Cholesky-like factorisation of a symmetric positive definite matrix; returns ``solve(b)``.

    ``solve`` takes b (n,) or (n, k).  From :data:`SUPERNODAL_MIN_DOFS` unknowns up, on a 3D mesh (3D
    ``coords``, or without them at least :data:`SUPERNODAL_MIN_ROW_NNZ` entries per row), a supernodal
    Cholesky with dense blocks over a nested-dissection tree (:mod:`.cholesky`; ``coords`` (n, dim), the
    unknowns' positions, give a geometric dissection, else it bisects the matrix graph); otherwise SciPy's
    SuperLU in symmetric mode with no pivoting and the column ``ordering`` given (a Cholesky-like fill).  A pivot
    block that is not positive definite, a zero or non-finite pivot, or a free rigid mode (energy of
    round-off size) raises :class:`SolveError`.
    """
    if A.shape[0] == 0:
        return lambda b: np.zeros_like(b, dtype=float)
    if use_supernodal(A, coords):
        try:
            solve = SupernodalCholesky(A, None if coords is None else np.asarray(coords, float)).solve
        except NotPositiveDefinite as exc:
            raise SolveError(f"stiffness matrix is not positive definite ({exc}); "
                             "is the model held against rigid motion?") from exc
    else:
        solve = _superlu(A, ordering)
    energy = _lowest_energy(A, solve)
    if not energy > _SINGULAR_RTOL:
        raise SolveError(f"stiffness matrix is singular to working precision (a deformation mode with energy "
                         f"{energy:.3g} x its largest diagonal entry); is the model held against rigid motion?")
    return solve


#: Unknowns from which :func:`factorize` uses the supernodal Cholesky on 3D meshes: there it factorises
#: faster from about 1.2k unknowns and solves one right-hand side as fast at 3.6k, faster above (795 at
#: once: 3-6 times faster from 1.2k).  On 2D meshes SuperLU factorises and solves one right-hand side
#: faster at every size measured (to 8k unknowns), so they keep it (docs/bench/cholesky.md).
SUPERNODAL_MIN_DOFS = 3000
#: Without coordinates, a matrix with at least this many entries per row on average counts as a 3D mesh
#: (linear tetrahedra, 3 DOFs per node: 30 to 45; triangles, 2 DOFs per node: 14 to 18).
SUPERNODAL_MIN_ROW_NNZ = 24


def use_supernodal(A: sp.spmatrix, coords=None) -> bool:
    """Whether :func:`factorize` takes the supernodal Cholesky for ``A`` (see :data:`SUPERNODAL_MIN_DOFS`)."""
    if A.shape[0] < SUPERNODAL_MIN_DOFS:
        return False
    if coords is not None:
        return np.ndim(coords) == 2 and np.shape(coords)[1] == 3
    return A.nnz >= SUPERNODAL_MIN_ROW_NNZ * A.shape[0]


def _superlu(A, ordering):
    try:
        lu = spla.splu(sp.csc_matrix(A), permc_spec=ordering, diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})
    except RuntimeError as exc:                  # "Factor is exactly singular"
        raise SolveError(f"stiffness matrix is singular ({exc}); is the model held against rigid motion?") from exc
    d = lu.U.diagonal()
    if not np.all(np.isfinite(d)) or np.any(d <= 0):
        raise SolveError("stiffness matrix is not positive definite (a non-positive pivot); "
                         "is the model held against rigid motion?")
    return lu.solve


# Rigid modes left free give a Rayleigh quotient of about 1e-18 (round-off); legitimate but badly conditioned
# models (1000:1 cantilevers, 1e8 stiffness contrasts) stay above about 1e-12.  Pivot signs or sizes alone do
# not tell them apart: round-off pivots of a free rotation reach 1e-7 of the largest on 100k-DOF meshes.
_SINGULAR_RTOL = 1e-14


def _lowest_energy(A, solve) -> float:
    """Rayleigh quotient, relative to max(diag A), after two inverse iterations from a fixed random start."""
    x = np.random.default_rng(0).standard_normal(A.shape[0])
    for _ in range(2):
        x = solve(x)
        x /= np.linalg.norm(x)
    return float(x @ (A @ x)) / float(A.diagonal().max())


#: Free DOFs above which :class:`LinearSolver` uses conjugate gradients rather than a factorisation; set when
#: that was SuperLU (fill and time about DOFs^1.6 and DOFs^2 on 3D meshes: 9 s at 32k DOFs, minutes at 80k;
#: docs/bench/scaling.md).  The supernodal Cholesky factorises a 60k-DOF box in about 5 s.
DIRECT_MAX_DOFS = 40_000


class LinearSolver:
    """Factorise K once with a fixed set of constrained DOFs and solve for many loads.

    K: (n, n) sparse stiffness; fixed_dofs: DOF indices whose displacement is prescribed in every
    solve (value 0 unless given to :meth:`solve`).  Models of more than ``direct_max_dofs`` free DOFs
    (default :data:`DIRECT_MAX_DOFS`) are solved by preconditioned CG to the relative residual ``rtol``
    (:mod:`.iterative`); ``points`` (n_nodes, dim), the node coordinates, give its AMG the rigid-body
    modes (without them it uses the nodal translations only, and converges more slowly).  Under the
    default threshold a matrix with neither (one that resists nodal translations, e.g. with springs, or
    whose DOFs are not node-major) is factorised at any size; an explicit ``direct_max_dofs`` forces CG.
    Without pyamg, ``points`` also give a two-level preconditioner (else block Jacobi, many more iterations).
    ``method``: 'direct', 'amg-pcg', 'two-level-pcg', 'block-jacobi-pcg' or 'jacobi-pcg'.  ``coords``
    (n, dim), each DOF's position, order the factorisation (:func:`factorize`; default: from ``points``
    when K's DOFs are node-major) and play no part in the choice of method.
    """

    # Class defaults, so that subclasses that set up their own direct solve (LowRankSolver) need not call __init__.
    _pcg = None
    method = "direct"

    def __init__(self, K: sp.spmatrix, fixed_dofs=(), *, points=None, direct_max_dofs: int | None = None,
                 rtol: float = RTOL, coords=None):
        K = sp.csr_matrix(K)
        n = K.shape[0]
        self.K = K
        self.fixed = np.unique(np.asarray(fixed_dofs, dtype=np.int64))
        if self.fixed.size and (self.fixed[0] < 0 or self.fixed[-1] >= n):
            raise ValueError(f"fixed DOFs must lie in [0, {n})")
        mask = np.ones(n, bool)
        mask[self.fixed] = False
        self.free = np.flatnonzero(mask)
        self._free_pos = np.full(n, -1)
        self._free_pos[self.free] = np.arange(self.free.size)
        self._extra_cache = self._pcg = None
        modes, block = near_null_space(K, points) if self.free.size > (
            DIRECT_MAX_DOFS if direct_max_dofs is None else direct_max_dofs) else (None, 0)
        # The default threshold switches to CG only with a near-null space for its preconditioner (points, or
        # a stiffness that does not resist nodal translations); other matrices are factorised at any size.
        if block and (modes is not None or direct_max_dofs is not None):
            try:
                self._pcg = PcgSolver(K, ~mask, modes, block, rtol, points=points)
            except PcgError as exc:
                raise SolveError(str(exc)) from exc
            self.method = self._pcg.method
            return
        K_f = K[self.free]
        self._Kff = K_f[:, self.free]
        self._Kfc = K_f[:, self.fixed]
        if coords is None and points is not None and len(points) and n % len(points) == 0:
            coords = np.repeat(np.asarray(points, float), n // len(points), axis=0)
        self._solve = factorize(self._Kff, coords=None if coords is None else np.asarray(coords, float)[self.free])

    @property
    def n(self) -> int:
        """Number of DOFs."""
        return self.K.shape[0]

    def _full(self, f, k):
        if f is None:
            return np.zeros((self.n, k))
        f = _columns(f, self.n, k, "force")
        _check_finite(f, "force")
        return f

    def solve(self, f=None, prescribed=None, extra_dofs=None, extra_values=None):
        """Displacements and reactions for nodal forces ``f`` (n,) or (n, k).

        prescribed: values of the fixed DOFs ((n_fixed,) or (n_fixed, k); default 0).
        extra_dofs / extra_values: further DOFs prescribed for this solve only (Schur complement on the
        stored factorisation).  Returns ``(u, r)`` with r the reaction forces on all constrained DOFs
        (zero elsewhere), both shaped like the load.
        """
        shapes = [np.shape(a) for a in (f, prescribed, extra_values) if a is not None]
        k = max([s[1] if len(s) == 2 else 1 for s in shapes], default=1)
        vec = all(len(s) < 2 for s in shapes)
        F = np.array(self._full(f, k))
        g = np.zeros((self.fixed.size, k)) if prescribed is None else \
            _columns(prescribed, self.fixed.size, k, "prescribed")
        _check_finite(g, "prescribed displacement", self.fixed)
        extra = np.asarray(extra_dofs, np.int64) if extra_dofs is not None and len(extra_dofs) else None
        if self._pcg is not None:
            u = self._iterative(F, g, extra, extra_values, k)
        else:
            rhs = F[self.free] - self._Kfc @ g
            uf = self._solve(rhs)
            if extra is not None:
                uf = self._extra(uf, extra, extra_values, k)
            u = np.zeros((self.n, k))
            u[self.free] = uf
            u[self.fixed] = g
        r = self.K @ u - F
        r[self.free if extra is None else np.setdiff1d(self.free, extra)] = 0.0
        if not np.all(np.isfinite(u)):
            raise SolveError("solve produced non-finite displacements")
        return (u[:, 0], r[:, 0]) if vec else (u, r)

    def displacements(self, F: np.ndarray) -> np.ndarray:
        """Fast path: displacements (n, k) for finite loads ``F`` (n, k) with every fixed DOF at zero.

        No reactions and no input checks beyond finiteness of the result: for hot query loops whose loads
        were validated upstream.
        """
        if self._pcg is not None:
            u = self._cg(F)
        else:
            u = np.zeros((self.n, F.shape[1]))
            u[self.free] = self._solve(F[self.free])
        if not np.all(np.isfinite(u)):
            raise SolveError("solve produced non-finite displacements")
        return u

    @property
    def iterations(self) -> list[int]:
        """CG iterations per right-hand side of the last solve (empty for the direct method)."""
        return list(self._pcg.iterations) if self._pcg is not None else []

    def _cg(self, b, pinned=None):
        try:
            return self._pcg.solve(b, pinned)
        except PcgError as exc:
            raise SolveError(str(exc)) from exc

    def _iterative(self, F, g, extra, values, k):
        """Displacements (n, k) by CG: every prescribed value lifted to the right-hand side."""
        u = np.zeros((self.n, k))
        u[self.fixed] = g
        if extra is not None:
            u[extra] = self._check_extra(extra, values, k)[1]
        return u + self._cg(F - self.K @ u, extra)

    def _extra(self, uf, dofs, values, k):
        pos, vals = self._check_extra(dofs, values, k)
        AE, S = self._extra_operators(pos)
        lam = np.linalg.solve(S, vals - uf[pos])
        return uf + AE @ lam

    def _check_extra(self, dofs, values, k):
        """Free positions and (len(dofs), k) values of extra prescribed DOFs; ValueError naming a bad one."""
        if np.any((dofs < 0) | (dofs >= self.n)):
            raise ValueError(f"extra prescribed DOF(s) {dofs[(dofs < 0) | (dofs >= self.n)].tolist()} "
                             f"outside [0, {self.n})")
        pos = self._free_pos[dofs]
        if np.any(pos < 0):
            raise ValueError(f"extra prescribed DOF(s) {dofs[pos < 0].tolist()} are already fixed")
        if len(np.unique(pos)) != len(pos):
            raise ValueError("extra prescribed DOFs repeat")
        vals = np.zeros((len(dofs), k)) if values is None else _columns(values, len(dofs), k, "extra_values")
        _check_finite(vals, "prescribed displacement", dofs)
        return pos, vals

    def _extra_operators(self, pos):
        """``A^-1 E`` and ``S = E^T A^-1 E`` for the extra DOFs at free positions ``pos``; the last set is
        kept, so repeated queries at the same DOFs (a held palpation) cost one solve each."""
        key = pos.tobytes()
        cached = self._extra_cache                # one read: another thread may replace it meanwhile
        if cached is None or cached[0] != key:
            E = np.zeros((self.free.size, len(pos)))
            E[pos, np.arange(len(pos))] = 1.0
            AE = self._solve(E)                   # A^-1 E, one column per extra DOF
            cached = self._extra_cache = (key, AE, AE[pos])   # AE[pos] = E^T A^-1 E, SPD
        return cached[1], cached[2]


class ResponseCache:
    """Response columns per loaded DOF set, least recently used out first, within ``budget`` bytes.

    A set is admitted on its second request (the first is answered by a plain solve: ``get`` returns
    None); sets of more than ``max_dofs`` DOFs are never cached.  Safe to share between threads.
    """

    def __init__(self, budget: int = 32 * 2**20, max_dofs: int = 24, max_seen: int = 4096):
        self.budget, self.max_dofs, self.max_seen = budget, max_dofs, max_seen
        self._items, self._seen, self._bytes = OrderedDict(), set(), 0
        self._lock = threading.Lock()

    def get(self, loaded: np.ndarray, build):
        """The cached ``build(loaded)`` for this set, building and keeping it on its second request; or None."""
        if not 0 < loaded.size <= self.max_dofs:
            return None
        key = loaded.tobytes()
        with self._lock:
            item = self._items.get(key)
            if item is not None:
                self._items.move_to_end(key)
                return item
            if key not in self._seen:
                if len(self._seen) >= self.max_seen:
                    self._seen.clear()
                self._seen.add(key)
                return None
        item = build(loaded)
        with self._lock:
            self._keep(key, item)
        return item

    def _keep(self, key, item):
        if item.nbytes > self.budget // 4 or key in self._items:
            return
        self._items[key] = item
        self._bytes += item.nbytes
        while self._bytes > self.budget:
            _, old = self._items.popitem(last=False)
            self._bytes -= old.nbytes

    def __len__(self) -> int:
        return len(self._items)


def _columns(a, rows: int, k: int, name: str) -> np.ndarray:
    """``a`` as a (rows, k) float array; (rows,) and (rows, 1) broadcast over the k load cases."""
    a = np.asarray(a, dtype=float)
    if a.ndim not in (1, 2) or a.shape[0] != rows or (a.ndim == 2 and a.shape[1] not in (1, k)):
        raise ValueError(f"{name} must have shape ({rows},) or ({rows}, {k}), got {a.shape}")
    return np.broadcast_to(a.reshape(rows, -1), (rows, k))


def _check_finite(a, name, dofs=None):
    bad = np.flatnonzero(~np.isfinite(np.asarray(a)).all(axis=-1) if np.ndim(a) > 1 else ~np.isfinite(a))
    if bad.size:
        dof = bad[0] if dofs is None else dofs[bad[0]]
        raise ValueError(f"{name} is not finite at DOF {dof} (of {bad.size} such entries)")


def node_dofs(nodes, dim: int, components=None) -> np.ndarray:
    """DOF indices of ``nodes`` (all components, or the given component indices), node-major."""
    nodes = np.asarray(nodes, dtype=np.int64).ravel()
    comps = np.arange(dim) if components is None else np.asarray(components, dtype=np.int64)
    return (nodes[:, None] * dim + comps[None, :]).ravel()
