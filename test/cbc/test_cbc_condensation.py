"""Exact condensation: C = K~_oo - K is what the exterior adds, and K + C reproduces the full model.

References are computed here independently: the condensed stiffness by a dense Schur complement of the
whole model's stiffness (paper eq. 3), node classes from grid indices and from the cell definition.
"""
import numpy as np
import pytest
import scipy.sparse as sp

from cbc_ros.core.cbc import condensation
from cbc_ros.core.cbc.condensation import (condensed_stiffness, exact_compliance, exact_compliance_matrix,
                                           schur_complement)
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
from cbc_ros.core.scene.model import Scene
from test_cbc_helpers import grid_classes, rel_err, scene

CASES = [(2, "top"), (2, "bottom"), (3, "top"), (3, "bottom")]
IDS = ["2d-top", "2d-column", "3d-top", "3d-column"]


def dense_condensed_c(sc):
    """C over the ROI's unfixed DOFs from paper eq. (3) with dense algebra: K~_oo - K, and those DOFs."""
    d = sc.dim
    K = sc.K_full.toarray()
    free = np.setdiff1d(np.arange(K.shape[0]), node_dofs(sc.fixed, d))
    roi_free_nodes = np.setdiff1d(np.arange(sc.roi.mesh.n_nodes), sc.roi.fixed)
    o = node_dofs(sc.sub.node_map[roi_free_nodes], d)
    u = np.setdiff1d(free, o)
    Kt = K[np.ix_(o, o)] - K[np.ix_(o, u)] @ np.linalg.solve(K[np.ix_(u, u)], K[np.ix_(u, o)])
    ro = node_dofs(roi_free_nodes, d)
    return Kt - sc.roi.K.toarray()[np.ix_(ro, ro)], ro


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_classes_follow_the_definition_and_partition_the_roi(case):
    sc = scene(*case)
    cls = sc.roi.classes
    # interface = ROI nodes used by exterior cells, minus fixed nodes (written from the cells directly)
    outside = np.ones(len(sc.full.cells), bool)
    outside[sc.sub.cell_map] = False
    shared_full = np.intersect1d(np.unique(sc.full.cells[outside]), sc.sub.node_map)
    shared_full = np.setdiff1d(shared_full, sc.fixed)
    assert np.array_equal(np.sort(sc.sub.node_map[cls["interface"]]), shared_full)
    # the same classes from the ROI box's grid indices
    ref = grid_classes(sc)
    for name in ("fixed", "interface", "surface", "interior"):
        assert np.array_equal(cls[name], ref[name]), name
    allnodes = np.concatenate([cls[k] for k in ("fixed", "interface", "surface", "interior")])
    assert np.array_equal(np.sort(allnodes), np.arange(sc.roi.mesh.n_nodes))   # disjoint and complete
    assert cls["interface"].size > 0 and cls["interior"].size > 0
    assert (cls["fixed"].size > 0) == (case[1] == "bottom")


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_exact_c_equals_dense_condensation_and_lives_on_the_interface(case):
    sc = scene(*case)
    d = sc.dim
    C_ref, ro = dense_condensed_c(sc)
    scale = np.abs(C_ref).max()
    # physics of the reference itself: symmetric, PSD, zero away from the interface
    assert np.abs(C_ref - C_ref.T).max() <= 1e-10 * scale
    assert np.linalg.eigvalsh(0.5 * (C_ref + C_ref.T)).min() >= -1e-10 * scale
    roi_free_nodes = ro[::d] // d
    off = ~np.isin(roi_free_nodes, sc.roi.interface)
    off_dofs = np.repeat(off, d)
    assert np.abs(C_ref[off_dofs]).max() <= 1e-10 * scale
    assert np.abs(C_ref[:, off_dofs]).max() <= 1e-10 * scale
    # the core's sparse C matches on the unfixed DOFs and is exactly zero elsewhere
    C = exact_compliance_matrix(sc).toarray()
    assert rel_err(C[np.ix_(ro, ro)], C_ref) <= 1e-10
    support = node_dofs(sc.roi.interface, d)
    outside = np.setdiff1d(np.arange(C.shape[0]), support)
    assert not C[outside].any() and not C[:, outside].any()
    assert np.array_equal(C, C.T)
    assert np.linalg.eigvalsh(C).min() >= -1e-12 * np.abs(C).max()
    assert np.all(np.diag(C)[support] > 0)              # every interface DOF is restrained by the exterior
    # the dense interface block and the condensed stiffness agree with the sparse matrix
    assert np.array_equal(exact_compliance(sc), C[np.ix_(support, support)])
    assert rel_err(condensed_stiffness(sc).toarray(), sc.roi.K.toarray() + C) <= 1e-15


def full_solver(sc):
    return LinearSolver(sc.K_full, node_dofs(sc.fixed, sc.dim))


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_roi_with_exact_c_reproduces_full_model_under_nodal_forces(case):
    sc = scene(*case)
    d, n = sc.dim, sc.roi.mesh.n_nodes
    rng = np.random.default_rng(1)
    q = 3
    F = rng.standard_normal((q, n, d))
    F[:, sc.roi.fixed] = 0.0                               # loads on free ROI nodes only
    F_full = np.zeros((sc.full.n_nodes * d, q))
    for k in range(q):
        F_full.reshape(sc.full.n_nodes, d, q)[sc.sub.node_map, :, k] = F[k]
    u_full, _ = full_solver(sc).solve(F_full)
    u_full = u_full.reshape(sc.full.n_nodes, d, q)[sc.sub.node_map].transpose(2, 0, 1)
    solver = RoiSolver(sc.roi, exact_compliance_matrix(sc))
    u = solver.solve(forces=F)
    assert u.shape == (q, n, d)
    assert rel_err(u, u_full) <= 1e-9
    assert np.all(u[:, sc.roi.fixed] == 0.0)
    # one load at a time gives the same as the stacked queries
    assert rel_err(solver.solve(forces=F[1]), u_full[1]) <= 1e-9


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_roi_with_exact_c_reproduces_full_model_under_palpation(case):
    sc = scene(*case)
    d, n = sc.dim, sc.roi.mesh.n_nodes
    cls = sc.roi.classes
    rng = np.random.default_rng(2)
    # a surface (skin) node, an interior node and an interface node, palpated together
    nodes = np.array([cls["surface"][0], cls["interior"][-1], cls["interface"][len(cls["interface"]) // 2]])
    q = 4
    values = 1e-3 * rng.standard_normal((q, nodes.size, d))
    extra = node_dofs(sc.sub.node_map[nodes], d)
    u_full, r_full = full_solver(sc).solve(extra_dofs=extra, extra_values=values.reshape(q, -1).T)
    u_full = u_full.reshape(sc.full.n_nodes, d, q)[sc.sub.node_map].transpose(2, 0, 1)
    solver = RoiSolver(sc.roi, exact_compliance_matrix(sc))
    u = solver.solve(nodes=nodes, values=values)
    assert rel_err(u, u_full) <= 1e-9
    assert rel_err(u[:, nodes], values) <= 1e-12        # the probe moves as prescribed
    # the probe forces on the ROI equal the full model's reactions there
    r_full = r_full.reshape(sc.full.n_nodes, d, q)[sc.sub.node_map].transpose(2, 0, 1)
    for k in range(q):
        r = solver.reactions(u[k])
        assert rel_err(r[nodes], r_full[k][nodes]) <= 1e-8
        free = np.setdiff1d(np.arange(n), np.concatenate([nodes, sc.roi.fixed]))
        assert np.abs(r[free]).max() <= 1e-9 * np.abs(r[nodes]).max()


@pytest.mark.parametrize("supernodal", [False, True])
def test_schur_complement_matches_dense_formula(supernodal, monkeypatch):
    """E_kk - E_ke E_ee^-1 E_ek for a random sparse SPD matrix and scattered kept indices (by the sparse LU
    and by the supernodal Cholesky's root front)."""
    monkeypatch.setattr(condensation, "use_supernodal", lambda A, coords=None: supernodal)
    rng = np.random.default_rng(3)
    n = 60
    B = sp.random(n, n, density=0.08, random_state=4) + sp.eye(n)
    E = (B @ B.T + sp.eye(n)).tocsr()
    keep = np.sort(rng.choice(n, 9, replace=False))
    elim = np.setdiff1d(np.arange(n), keep)
    Ed = E.toarray()
    ref = Ed[np.ix_(keep, keep)] - Ed[np.ix_(keep, elim)] @ np.linalg.solve(Ed[np.ix_(elim, elim)],
                                                                           Ed[np.ix_(elim, keep)])
    assert rel_err(schur_complement(E, keep, elim), ref) <= 1e-12
    assert np.array_equal(schur_complement(E, keep, np.array([], np.int64)), Ed[np.ix_(keep, keep)])


@pytest.mark.parametrize("dim", [2, 3])
def test_ragged_roi_is_reproduced_exactly(dim):
    """An irregular ROI (a ball of cells plus scattered cells, pinched at vertices, even disconnected):
    the definition-based classes and the exact reproduction do not depend on a box shape."""
    base = scene(dim, "top")
    mesh = base.full
    rng = np.random.default_rng(7)
    centroid = mesh.points[mesh.cells].mean(axis=1)
    centre = np.r_[np.full(dim - 1, 0.5), 0.8]
    roi_cells = (np.linalg.norm(centroid - centre, axis=1) < 0.3) | (rng.random(len(mesh.cells)) < 0.05)
    sc = Scene(mesh, base.materials, base.fixed, roi_cells)
    cls = sc.roi.classes
    outside = np.ones(len(mesh.cells), bool)
    outside[sc.sub.cell_map] = False
    shared = np.setdiff1d(np.intersect1d(np.unique(mesh.cells[outside]), sc.sub.node_map), sc.fixed)
    assert np.array_equal(np.sort(sc.sub.node_map[cls["interface"]]), shared)
    allnodes = np.concatenate([cls[k] for k in ("fixed", "interface", "surface", "interior")])
    assert np.array_equal(np.sort(allnodes), np.arange(sc.roi.mesh.n_nodes))
    C_ref, ro = dense_condensed_c(sc)
    C = exact_compliance_matrix(sc).toarray()
    assert rel_err(C[np.ix_(ro, ro)], C_ref) <= 1e-10
    d, n = dim, sc.roi.mesh.n_nodes
    F = rng.standard_normal((n, d))
    F[sc.roi.fixed] = 0.0
    F_full = np.zeros((mesh.n_nodes, d))
    F_full[sc.sub.node_map] = F
    u_full, _ = full_solver(sc).solve(F_full.ravel())
    u = RoiSolver(sc.roi, exact_compliance_matrix(sc)).solve(forces=F)
    assert rel_err(u, u_full.reshape(-1, d)[sc.sub.node_map]) <= 1e-9
