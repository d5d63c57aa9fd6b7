"""The series floating base: a padding whose far side rests on a rigid base held by a PSD spring.

A padding (:mod:`.padding`) is held by the ground at its far side, so a padding soft enough to let the
whole interface move is soft everywhere.  On slender bodies the exterior is stiff locally and very soft
against the interface's rigid motions (the body bends far away).  Hold the padding's far side instead by a
rigid base ``q`` (d_r = 3 rigid modes in 2D, 6 in 3D) on a d_r x d_r spring ``K_b``:
``min_q (u - R q)^T C_pad (u - R q) + q^T K_b q``, condensed onto the compliance's c DOFs, is the rank-d_r
update

    C = C_pad - C_pad R M^-1 R^T C_pad,     M = R^T C_pad R + K_b,

R (c x d_r) the orthonormalised rigid modes of the compliance DOFs (:func:`rigid_basis`, in the ROI frame,
so every end that builds the same ROI builds the same R).  ``K_b -> inf`` is the padding, ``K_b -> 0`` the
padding without its rigid-mode stiffness; C is PSD by construction.  Its rigid-mode stiffness is
``R^T C R = (A^-1 + K_b^-1)^-1`` with ``A = R^T C_pad R``: springs in series.

The fit parameterises ``K_b = kappa (L L^T + eps I)`` with a log-Cholesky L (:class:`SeriesBase`: row i of
a unit lower triangle scaled by ``exp(l_ii)``; 6 + 15 = 21 unknowns in 3D), kappa the padding dictionary's
mean rigid-mode stiffness per Pa times the ROI's modulus.  Derivatives (``N = M^-1 R^T C_pad``,
``Pi = I - R N``): ``dC = Pi^T dC_pad Pi + N^T dK_b N``.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..fem.mesh import rigid_modes
from ..linalg.solve import node_dofs
from .compliance import CoupledCompliance

EPS = 1e-6          # K_b = kappa (L L^T + EPS I): the base is never free (a held ROI: RoiSolver needs its rigid
                    # modes resisted), 1e-6 of the padding's mean rigid-mode stiffness at least


def n_rigid(dim: int) -> int:
    """Rigid modes of a body in ``dim`` dimensions: 3 in 2D, 6 in 3D."""
    return 3 if dim == 2 else 6


def rigid_basis(points: np.ndarray, P, frame: np.ndarray | None = None) -> np.ndarray:
    """Orthonormal columns spanning the rigid modes of the compliance DOFs (``P`` the compliance's
    restriction or selection from the ROI's DOFs, ``points`` the ROI's nodes): translations along the ROI
    frame's axes and rotations about them (``frame`` d x d, columns the axes; None: the coordinate axes),
    orthonormalised through the Cholesky factor of their Gram matrix.  Every step commutes with a rigid
    rotation of the scene (the frame rotates with it), so a base ``K_b`` means the same in any pose."""
    n, d = points.shape
    F = np.eye(d) if frame is None else np.asarray(frame, float)
    local = rigid_modes((points - points.mean(axis=0)) @ F).reshape(n, d, -1)
    A = np.asarray(P @ np.einsum("ij,njk->nik", F, local).reshape(n * d, -1))
    L = np.linalg.cholesky(A.T @ A)
    return np.linalg.solve(L, A.T).T


def series_matrix(Cp: np.ndarray, R: np.ndarray, Kb: np.ndarray):
    """``(C, N)``: the series compliance of padding ``Cp`` (c x c) on base ``Kb`` (d_r x d_r) through the
    rigid modes ``R`` (module docstring), and ``N = M^-1 R^T C_pad`` (the base's response to a field)."""
    CR = Cp @ R
    M = R.T @ CR + Kb
    N = np.linalg.solve(0.5 * (M + M.T), CR.T)
    C = Cp - CR @ N
    return 0.5 * (C + C.T), N


class SeriesBase:
    """The log-Cholesky parameterisation of ``K_b`` (module docstring) on rigid modes ``R`` (c x d_r),
    ``kappa`` N/m its scale."""

    def __init__(self, R: np.ndarray, kappa: float):
        self.R, self.kappa = R, float(kappa)
        self.nr = R.shape[1]
        self.tril = np.tril_indices(self.nr)
        self.size = len(self.tril[0])
        self.diagonal = self.tril[0] == self.tril[1]

    def factor(self, l: np.ndarray) -> np.ndarray:
        """L of parameters ``l``: a unit lower triangle with the off-diagonal ``l``, row i scaled by
        ``exp(l_ii)``."""
        L = np.zeros((self.nr, self.nr))
        L[self.tril] = l
        scale = np.exp(np.diag(L))
        L[np.diag_indices(self.nr)] = 1.0
        return scale[:, None] * L

    def stiffness(self, l: np.ndarray):
        """``(L, K_b)`` of parameters ``l``."""
        L = self.factor(l)
        return L, self.kappa * (L @ L.T + EPS * np.eye(self.nr))

    def factor_derivatives(self, L: np.ndarray) -> np.ndarray:
        """``dL / dl_p`` for every parameter p: (size, d_r, d_r)."""
        out = np.zeros((self.size, self.nr, self.nr))
        for p, (i, j) in enumerate(zip(*self.tril)):
            if i == j:
                out[p, i] = L[i]
            else:
                out[p, i, j] = L[i, i]
        return out

    def params_of(self, Kb: np.ndarray) -> np.ndarray:
        """The parameters whose ``K_b`` is ``Kb`` (the inverse of :meth:`stiffness`; LinAlgError unless
        ``Kb / kappa - EPS I`` is positive definite)."""
        L = np.linalg.cholesky(0.5 * (Kb + Kb.T) / self.kappa - EPS * np.eye(self.nr))
        dg = np.diag(L).copy()
        L = L / dg[:, None]
        L[np.diag_indices(self.nr)] = np.log(dg)
        return L[self.tril]

    def dK_times(self, L: np.ndarray, NY: np.ndarray) -> np.ndarray:
        """``(size, d_r, r)``: ``dK_b / dl_p @ NY`` for every parameter p."""
        LtNY = L.T @ NY
        return np.stack([self.kappa * (dL @ LtNY + L @ (dL.T @ NY)) for dL in self.factor_derivatives(L)])


def base_of(meta: dict, nr: int) -> np.ndarray | None:
    """The base stiffness ``K_b`` (d_r x d_r, N/m) an estimate's ``meta['series_base_N_per_m']`` holds, or
    None (a plain padding); ValueError unless it is a finite symmetric PSD d_r x d_r matrix."""
    Kb = meta.get("series_base_N_per_m")
    if Kb is None:
        return None
    Kb = np.asarray(Kb, float)
    if Kb.shape != (nr, nr) or not np.isfinite(Kb).all():
        raise ValueError(f"series base must be a finite {nr} x {nr} matrix, got shape {Kb.shape}")
    scale = max(np.abs(Kb).max(), 1e-300)
    if np.abs(Kb - Kb.T).max() > 1e-9 * scale or np.linalg.eigvalsh(0.5 * (Kb + Kb.T)).min() < -1e-9 * scale:
        raise ValueError("series base must be symmetric positive semi-definite")
    return 0.5 * (Kb + Kb.T)


def compliance_map(basis, n_dofs: int, dim: int):
    """The compliance's DOFs from the ROI's (c x n_dofs, sparse): the basis' restriction, or the selection
    of its nodes' DOFs."""
    if basis.restriction is not None:
        return basis.restriction
    dofs = node_dofs(basis.nodes, dim)
    return sp.csr_matrix((np.ones(dofs.size), (np.arange(dofs.size), dofs)), shape=(dofs.size, n_dofs))


def series_compliance(basis, points: np.ndarray, weights, Kb, dim: int, meta=None,
                      frame: np.ndarray | None = None) -> CoupledCompliance:
    """The coupled compliance of padding moduli ``weights`` (Pa) of ``basis`` on the base ``Kb`` (None: the
    plain padding), for the ROI whose nodes are ``points`` in its ``frame`` (:func:`rigid_basis`)."""
    if Kb is None:
        return basis.compliance(weights, dim, meta)
    R = rigid_basis(points, compliance_map(basis, points.size, dim), frame)
    C, _ = series_matrix(basis.matrix(weights), R, np.asarray(Kb, float))
    return CoupledCompliance(basis.nodes, C, dim, meta, basis.restriction)
