"""Vectorised assembly of the linear-elastic stiffness matrix for linear triangles and tetrahedra.

For a simplex with vertices x_0..x_d, the edge matrix J has rows x_i - x_0; the barycentric gradients
are grad(l_i) = J^-1[:, i - 1] for i >= 1 and grad(l_0) = -sum of the others.  The element stiffness is
K_e = t |T| B^T D B with the constant strain-displacement matrix B (engineering shear strains) and t the
thickness (2D) or 1 (3D).  Element blocks are collected as COO triplets; ``tocsr`` sums duplicates.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

from .materials import as_materials, elasticity_matrix
from .mesh import Mesh, MeshError, check_materials, signed_volumes

log = logging.getLogger(__name__)

# (strain row, displacement component, gradient axis) entries of B for one node.
_B_PATTERN = {
    2: [(0, 0, 0), (1, 1, 1), (2, 0, 1), (2, 1, 0)],
    3: [(0, 0, 0), (1, 1, 1), (2, 2, 2), (3, 1, 2), (3, 2, 1), (4, 0, 2), (4, 2, 0), (5, 0, 1), (5, 1, 0)],
}


# Same relative threshold as validate_mesh: below it an element's gradients are dominated by round-off.
_DEGENERATE_RTOL = 1e-12
# Above this Poisson's ratio linear elements no longer converge at feasible mesh sizes (volumetric locking).
_LOCKING_NU = 0.49


def shape_gradients(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Barycentric shape-function gradients, shape (m, dim + 1, dim)."""
    x = points[cells]
    jac = x[:, 1:, :] - x[:, :1, :]
    inv = np.linalg.inv(jac)                       # (m, d, d); column i is grad(l_{i+1})
    g = np.swapaxes(inv, 1, 2)                     # row i is grad(l_{i+1})
    return np.concatenate([-g.sum(axis=1, keepdims=True), g], axis=1)


def strain_displacement(grads: np.ndarray) -> np.ndarray:
    """Constant B matrices, shape (m, n_strain, (dim + 1) * dim), DOFs node-major."""
    m, k, dim = grads.shape
    ns = 3 if dim == 2 else 6
    B = np.zeros((m, ns, k * dim))
    for row, comp, axis in _B_PATTERN[dim]:
        B[:, row, comp::dim] = grads[:, :, axis]
    return B


def element_dofs(cells: np.ndarray, dim: int) -> np.ndarray:
    """Global DOF indices of every element, shape (m, (dim + 1) * dim)."""
    return (cells[:, :, None] * dim + np.arange(dim)).reshape(len(cells), cells.shape[1] * dim)


def element_elasticity(mesh: Mesh, materials, plane: str = "strain") -> np.ndarray:
    """Per-element elasticity matrices D, shape (m, n_strain, n_strain), from the cell labels."""
    mats = as_materials(materials)
    check_materials(mesh, mats)
    uniq, inv = np.unique(mesh.labels, return_inverse=True)
    locked = sorted(int(u) for u in uniq if mats[int(u)].nu > _LOCKING_NU)
    if locked:
        log.warning("label(s) %s have nu > %g: linear elements lock volumetrically there and under-predict "
                    "displacement (see test/test_stability.py)", locked, _LOCKING_NU)
    table = np.stack([elasticity_matrix(mats[int(u)].E, mats[int(u)].nu, mesh.dim, plane) for u in uniq])
    return table[inv.ravel()]


def element_stiffness(mesh: Mesh, materials, plane: str = "strain", thickness: float = 1.0) -> np.ndarray:
    """Element stiffness matrices, shape (m, (dim + 1) * dim, (dim + 1) * dim)."""
    nan = np.flatnonzero(~np.isfinite(mesh.points).all(axis=1))
    if nan.size:
        raise MeshError(f"node {nan[0]} has non-finite coordinates {mesh.points[nan[0]].tolist()}")
    vol = signed_volumes(mesh.points, mesh.cells)
    bad = np.flatnonzero(vol <= 0)
    if bad.size:
        raise MeshError(f"element {bad[0]} has non-positive signed volume {vol[bad[0]]:.6g}")
    tiny = _DEGENERATE_RTOL * np.ptp(mesh.points[mesh.cells.ravel()], axis=0).max() ** mesh.dim
    bad = np.flatnonzero(vol <= tiny)
    if bad.size:                                   # as validate_mesh: its stiffness would be round-off
        raise MeshError(f"element {bad[0]} is degenerate: signed volume {vol[bad[0]]:.6g} "
                        f"({bad.size} degenerate elements)")
    if mesh.dim == 2:
        if not np.isfinite(thickness) or thickness <= 0:
            raise ValueError(f"thickness must be > 0 m, got {thickness}")
        vol = vol * thickness
    B = strain_displacement(shape_gradients(mesh.points, mesh.cells))
    D = element_elasticity(mesh, materials, plane)
    DB = np.matmul(D, B)
    return np.matmul(np.swapaxes(B, 1, 2), DB) * vol[:, None, None]


def scatter_blocks(dofs: np.ndarray, blocks: np.ndarray, n: int) -> sp.csr_matrix:
    """Sum dense blocks ``blocks[e]`` (m, k, k) at DOFs ``dofs[e]`` (m, k) into a sparse (n, n) CSR matrix."""
    k = dofs.shape[1]
    rows = np.repeat(dofs, k, axis=1).ravel()
    cols = np.tile(dofs, (1, k)).ravel()
    K = sp.coo_matrix((np.asarray(blocks).ravel(), (rows, cols)), shape=(n, n)).tocsr()
    K.sum_duplicates()
    return K


def assemble(mesh: Mesh, blocks: np.ndarray) -> sp.csr_matrix:
    """Sum element matrices ``blocks`` (m, k, k) into a sparse (n_dofs, n_dofs) CSR matrix.

    Sums node-pair blocks (dim x dim) rather than single entries: one sort of the (dim + 1)^2 node
    pairs per element instead of the (dim (dim + 1))^2 DOF pairs, then one weighted count per block
    entry.  Same matrix as :func:`scatter_blocks` (pattern: every DOF pair of a node pair that shares
    an element, explicit zeros kept; values equal up to the order of summation).
    """
    cells, dim, n = mesh.cells, mesh.dim, mesh.n_nodes
    m, k = cells.shape
    if m == 0:
        return sp.csr_matrix((mesh.n_dofs, mesh.n_dofs))
    pairs, where = np.unique((cells[:, :, None] * n + cells[:, None, :]).ravel(), return_inverse=True)
    local = np.ascontiguousarray(np.asarray(blocks, dtype=float).reshape(m, k, dim, k, dim).transpose(2, 4, 0, 1, 3))
    local = local.reshape(dim * dim, m * k * k)   # row c: entry c of every node-pair block, contiguous
    data = np.empty((pairs.size, dim * dim))
    for c in range(dim * dim):
        data[:, c] = np.bincount(where, weights=local[c], minlength=pairs.size)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(pairs // n, minlength=n))])
    K = sp.bsr_matrix((data.reshape(-1, dim, dim), pairs % n, indptr), shape=(mesh.n_dofs, mesh.n_dofs))
    return K.tocsr()


def stiffness(mesh: Mesh, materials, plane: str = "strain", thickness: float = 1.0) -> sp.csr_matrix:
    """Global stiffness matrix (N/m), sparse symmetric PSD, DOFs node-major.

    materials: ``{label: Material | (E, nu)}`` covering every cell label; plane: 'strain' or 'stress'
    (2D only); thickness: out-of-plane thickness in metres (2D only).
    """
    return assemble(mesh, element_stiffness(mesh, materials, plane, thickness))
