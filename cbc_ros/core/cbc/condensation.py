"""Exact static condensation of a full model onto its ROI: the ground-truth compliance.

With ROI nodes o and the rest u, ``K~_oo = K_oo - K_ou K_uu^-1 K_uo`` reproduces the full model's ROI
response exactly when nothing loads u.  Since only exterior cells couple to u, ``C = K~_oo - K`` (K: the
ROI's own elements) is the Schur complement of the exterior's own stiffness onto the interface nodes I:
``C_II = E_II - E_Iu E_uu^-1 E_uI`` (E: exterior stiffness, fixed DOFs removed) and zero elsewhere.  It
is computed with one partial sparse factorisation (``E_uu`` eliminated), never a dense inverse.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..fem.assembly import scatter_blocks, stiffness
from ..linalg.cholesky import SupernodalCholesky
from ..linalg.solve import factorize, node_dofs, use_supernodal
from ..scene.model import Scene

log = logging.getLogger(__name__)


def exact_compliance(scene: Scene, check: bool = True) -> np.ndarray:
    """Dense symmetric PSD C on the interface DOFs (|I| d x |I| d), ordered as ``node_dofs(interface)``.

    check: verify symmetry and PSD (to round-off relative to the largest entry) and raise if not.
    """
    ext = scene.exterior
    d = scene.dim
    E = stiffness(ext.mesh, scene.materials, scene.plane, scene.thickness)
    iface_full = scene.sub.node_map[scene.roi.interface]
    i_dofs = node_dofs(ext.to_sub(iface_full), d)
    roi_in_ext = ext.full_to_sub[scene.sub.node_map]
    fixed_in_ext = ext.full_to_sub[scene.fixed]
    drop = np.zeros(ext.mesh.n_nodes, bool)
    drop[roi_in_ext[roi_in_ext >= 0]] = True
    drop[fixed_in_ext[fixed_in_ext >= 0]] = True
    u_dofs = node_dofs(np.flatnonzero(~drop), d)
    C = schur_complement(sp.csr_matrix(E), i_dofs, u_dofs)
    C = 0.5 * (C + C.T)
    if check:
        _check_psd(C)
    return C


def schur_complement(E: sp.csr_matrix, keep, elim) -> np.ndarray:
    """Dense ``E_kk - E_ke E_ee^-1 E_ek`` for SPD ``E_ee``, from one partial factorisation.

    The eliminated DOFs are put in a fill-reducing order and the kept DOFs last; eliminating the former
    leaves the Schur complement in the trailing block, so no solve with many right-hand sides is needed.
    Where :func:`~cbc_ros.core.linalg.solve.factorize` would use it (:func:`~cbc_ros.core.linalg.solve.use_supernodal`)
    that is the supernodal Cholesky's root front (:mod:`cbc_ros.core.linalg.cholesky`, nested dissection of ``E_ee``'s
    graph), elsewhere a sparse LU (minimum degree on ``E_ee``, ``L_kk U_kk``).  ``E_ee`` not positive definite:
    :class:`~cbc_ros.core.linalg.cholesky.NotPositiveDefinite`.
    """
    keep, elim = np.asarray(keep, np.int64), np.asarray(elim, np.int64)
    E_kk = E[keep][:, keep].toarray()
    if elim.size == 0:
        return E_kk
    idx = np.concatenate([keep, elim])
    sub = E[idx][:, idx]
    if use_supernodal(sub):
        return SupernodalCholesky(sub, keep=np.arange(keep.size)).schur
    E_e = E[elim]
    E_ee = sp.csc_matrix(E_e[:, elim])
    order = spla.splu(E_ee, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                      options={"SymmetricMode": True}).perm_c
    perm = np.concatenate([elim[np.argsort(order)], keep])
    lu = spla.splu(sp.csc_matrix(E[perm][:, perm]), permc_spec="NATURAL", diag_pivot_thresh=0.0,
                   options={"SymmetricMode": True})
    n, m = len(perm), len(keep)
    tail = np.arange(n - m, n)
    if np.array_equal(lu.perm_c[-m:], tail) and np.array_equal(lu.perm_r[-m:], tail):
        L = lu.L.tocsr()[-m:, -m:].toarray()
        U = lu.U.tocsr()[-m:, -m:].toarray()
        return L @ U
    log.info("SuperLU reordered the kept DOFs; falling back to %d solves", m)
    E_ek = E_e[:, keep].toarray()
    return E_kk - E_ek.T @ factorize(E_ee)(E_ek)


def _check_psd(C: np.ndarray) -> None:
    scale = np.abs(C).max() if C.size else 0.0
    w = np.linalg.eigvalsh(C) if C.size else np.zeros(1)
    if w.min() < -1e-9 * max(scale, 1e-300):
        raise ArithmeticError(f"condensed compliance is not PSD: smallest eigenvalue {w.min():.3e} "
                              f"(largest entry {scale:.3e})")


def exact_compliance_matrix(scene: Scene) -> sp.csr_matrix:
    """The exact C as a sparse matrix over all ROI DOFs (zero outside the interface)."""
    C = exact_compliance(scene)
    dofs = node_dofs(scene.roi.interface, scene.dim)
    return scatter_blocks(dofs[None, :], C[None], scene.roi.mesh.n_dofs)


def condensed_stiffness(scene: Scene) -> sp.csr_matrix:
    """``K~_oo = K + C`` over all ROI DOFs (fixed DOFs included; the solver removes them)."""
    return (scene.roi.K + exact_compliance_matrix(scene)).tocsr()
