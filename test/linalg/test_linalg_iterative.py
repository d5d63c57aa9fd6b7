"""LinearSolver above its direct-solve size: preconditioned CG (AMG; without pyamg two-level or block Jacobi) agrees
with the factorisation, handles prescribed and per-solve pinned DOFs and many loads, and fails loudly
(SolveError) on singular or indefinite systems and when CG does not converge.  The size threshold is
forced small here; the node-pair assembly is checked against the entry-wise one."""
import numpy as np
import pytest
import scipy.sparse as sp

from cbc_ros.core.fem.assembly import assemble, element_dofs, element_stiffness, scatter_blocks, stiffness
from cbc_ros.core.fem.mesh import box_mesh
from cbc_ros.core.linalg import iterative, solve as solve_mod
from cbc_ros.core.linalg.iterative import PcgError, PcgSolver, near_null_space
from cbc_ros.core.linalg.solve import LinearSolver, SolveError, node_dofs
from test_fem_helpers import rigid_modes

AMG = pytest.param("amg", marks=pytest.mark.skipif(not iterative.amg_available(), reason="pyamg not installed"))
# A CG stopped at relative residual 1e-10 leaves a displacement error orders of magnitude below 1e-6.
AGREE = 1e-6


METHODS = {"amg": "amg-pcg", "two-level": "two-level-pcg", "block-jacobi": "block-jacobi-pcg"}


@pytest.fixture(params=[AMG, "two-level", "block-jacobi"])
def preconditioner(request, monkeypatch):
    if request.param != "amg":
        monkeypatch.setattr(iterative, "pyamg", None)
    return request.param


def coords(mesh, preconditioner):
    """Node coordinates as the solver gets them: none for plain block Jacobi (the fallback without them)."""
    return None if preconditioner == "block-jacobi" else mesh.points


@pytest.fixture(scope="module", params=[(3, 0.45), (3, 0.49), (2, 0.45)], ids=["3d-0.45", "3d-0.49", "2d"])
def box(request):
    dim, nu = request.param
    mesh = box_mesh((0.1,) * dim, (40, 30) if dim == 2 else (9, 8, 10), perturb=0.2, seed=1)
    mesh.labels[::4] = 2
    K = stiffness(mesh, {1: (1.0e4, nu), 2: (3.0e4, 0.3)})
    return mesh, K, node_dofs(mesh.node_sets[f"min{dim - 1}"], dim)


def load(mesh, k=1, seed=0):
    return np.random.default_rng(seed).standard_normal((mesh.n_dofs, k))


def rel(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def test_cg_agrees_with_the_direct_solve(box, preconditioner):
    mesh, K, fixed = box
    direct = LinearSolver(K, fixed)
    cg = LinearSolver(K, fixed, points=coords(mesh, preconditioner), direct_max_dofs=0)
    assert direct.method == "direct"
    assert cg.method == METHODS[preconditioner]
    F = load(mesh)[:, 0]
    (u, r), (u0, r0) = cg.solve(F), direct.solve(F)
    assert rel(u, u0) <= AGREE and rel(r, r0) <= AGREE
    assert np.array_equal(u[fixed], np.zeros(fixed.size))
    assert np.linalg.norm((K @ u - F)[cg.free]) <= 1e-9 * np.linalg.norm(F[cg.free])
    assert rel(cg.displacements(F[:, None])[:, 0], u0) <= AGREE


def test_cg_handles_prescribed_and_pinned_dofs_and_many_loads(box, preconditioner):
    mesh, K, fixed = box
    dim, k = mesh.dim, 3
    rng = np.random.default_rng(2)
    F, G = load(mesh, k, seed=3), rng.standard_normal((fixed.size, k)) * 1e-3
    probe = node_dofs(mesh.node_sets[f"max{dim - 1}"][[0, 5]], dim)          # a palpation: pinned per solve
    vals = rng.standard_normal((probe.size, k)) * 1e-3
    cg = LinearSolver(K, fixed, points=coords(mesh, preconditioner), direct_max_dofs=0)
    assert cg.method == METHODS[preconditioner]
    U, R = cg.solve(F, prescribed=G, extra_dofs=probe, extra_values=vals)
    U0, R0 = LinearSolver(K, fixed).solve(F, prescribed=G, extra_dofs=probe, extra_values=vals)
    assert U.shape == R.shape == (mesh.n_dofs, k) and len(cg.iterations) == k
    assert rel(U, U0) <= AGREE and rel(R, R0) <= AGREE
    assert np.array_equal(U[fixed], G) and np.array_equal(U[probe], vals)
    # Equilibrium: loads plus reactions (on the held and pinned DOFs) do no work on a rigid motion.
    total = rigid_modes(mesh.points).T @ (F + R)
    assert np.abs(total).max() <= 1e-8 * np.abs(rigid_modes(mesh.points).T @ F).max()
    for j in range(k):                                                      # one CG per column
        u, _ = cg.solve(F[:, j], prescribed=G[:, j], extra_dofs=probe, extra_values=vals[:, j])
        assert rel(u, U[:, j]) <= 1e-12


def test_without_points_the_translations_still_converge(box):
    mesh, K, fixed = box
    modes, block = near_null_space(K)
    assert block == mesh.dim and modes.shape == (mesh.n_dofs, mesh.dim)
    assert np.abs(K @ modes).max() <= 1e-8 * abs(K).sum(axis=1).max()
    F = load(mesh)[:, 0]
    u = LinearSolver(K, fixed, direct_max_dofs=0).solve(F)[0]
    assert rel(u, LinearSolver(K, fixed).solve(F)[0]) <= AGREE
    assert near_null_space(sp.identity(12, format="csr")) == (None, 1)    # resists translation: no modes


def test_threshold_dispatch(box, monkeypatch):
    mesh, K, fixed = box
    n_free = mesh.n_dofs - fixed.size
    assert LinearSolver(K, fixed, direct_max_dofs=n_free).method == "direct"
    assert LinearSolver(K, fixed, direct_max_dofs=n_free - 1).method.endswith("pcg")
    monkeypatch.setattr(solve_mod, "DIRECT_MAX_DOFS", n_free - 1)
    assert LinearSolver(K, fixed).method.endswith("pcg")
    assert LinearSolver(K, fixed).iterations == []                          # none yet
    monkeypatch.setattr(solve_mod, "DIRECT_MAX_DOFS", n_free)
    assert LinearSolver(K, fixed).method == "direct"
    # Springs to ground (an ROI's compliance): no near-null space, so the default threshold factorises it.
    springs = K + sp.diags(np.full(K.shape[0], 1e-3 * K.diagonal().max()))
    monkeypatch.setattr(solve_mod, "DIRECT_MAX_DOFS", 10)
    assert LinearSolver(springs, ()).method == "direct"
    assert LinearSolver(springs, (), direct_max_dofs=10).method.endswith("pcg")
    assert LinearSolver(springs, (), points=mesh.points).method.endswith("pcg")


def test_unheld_model_is_singular(preconditioner):
    mesh = box_mesh((0.1,) * 3, (4, 4, 4))
    K = stiffness(mesh, {1: (1.0e4, 0.45)})
    with pytest.raises(SolveError, match="rigid motion"):
        LinearSolver(K, (), points=mesh.points, direct_max_dofs=0)
    # Held on a line of nodes only: the rotation about that line is left free.
    line = np.flatnonzero((np.abs(mesh.points[:, 0]) < 1e-12) & (np.abs(mesh.points[:, 1]) < 1e-12))
    with pytest.raises(SolveError, match="singular"):
        LinearSolver(K, node_dofs(line, 3), points=mesh.points, direct_max_dofs=0)


def test_indefinite_system_and_non_convergence_raise(box, preconditioner):
    mesh, K, fixed = box
    shift = 2.0 * sp.linalg.eigsh(K, k=1, which="LA", return_eigenvectors=False, tol=1e-3)[0]
    indefinite = K - 0.5 * shift * sp.identity(K.shape[0])                  # eigenvalues of both signs
    with pytest.raises(SolveError, match="positive definite|did not reach"):
        LinearSolver(indefinite, fixed, direct_max_dofs=0).solve(load(mesh)[:, 0])
    with pytest.raises(SolveError, match="did not reach relative residual"):
        LinearSolver(K, fixed, points=mesh.points, direct_max_dofs=0, rtol=1e-30).solve(load(mesh)[:, 0])
    modes, block = near_null_space(K, mesh.points)
    held = np.zeros(mesh.n_dofs, bool)
    held[fixed] = True
    cg = PcgSolver(K, held, modes, block, rtol=1e-12, maxiter=2)
    with pytest.raises(PcgError, match="in 2 iterations"):
        cg.solve(load(mesh)[:, 0])
    assert np.array_equal(cg.solve(np.zeros(mesh.n_dofs)), np.zeros(mesh.n_dofs))


def test_bad_arguments_are_named(box):
    mesh, K, fixed = box
    with pytest.raises(ValueError, match="points must have shape"):
        LinearSolver(K, fixed, points=mesh.points[:-1], direct_max_dofs=0)
    with pytest.raises(ValueError, match="rtol"):
        LinearSolver(K, fixed, direct_max_dofs=0, rtol=0.0)
    cg = LinearSolver(K, fixed, points=mesh.points, direct_max_dofs=0)
    with pytest.raises(ValueError, match="already fixed"):
        cg.solve(extra_dofs=fixed[:1])
    with pytest.raises(ValueError, match="not finite"):
        cg.solve(extra_dofs=[int(cg.free[0])], extra_values=[np.nan])


@pytest.mark.parametrize("dim", [2, 3])
def test_node_pair_assembly_equals_entrywise_scatter(dim):
    mesh = box_mesh((1.0,) * dim, (7, 6) if dim == 2 else (4, 3, 5), perturb=0.25, seed=dim)
    mesh.labels[::3] = 2
    blocks = element_stiffness(mesh, {1: (1.0e4, 0.3), 2: (5.0e4, 0.45)})
    K = assemble(mesh, blocks)
    K0 = scatter_blocks(element_dofs(mesh.cells, dim), blocks, mesh.n_dofs)
    K0.sort_indices()
    assert K.has_sorted_indices
    assert np.array_equal(K.indptr, K0.indptr) and np.array_equal(K.indices, K0.indices)
    assert np.abs(K.data - K0.data).max() <= 1e-14 * np.abs(K0.data).max()


def test_aggregates_are_compact_groups_of_neighbouring_nodes():
    from cbc_ros.core.linalg.twolevel import aggregates
    mesh = box_mesh((0.1, 0.2, 0.1), (8, 17, 8))                           # 9 x 18 x 9 nodes
    agg = aggregates(mesh.points, width=3.0)
    counts = np.bincount(agg)
    assert agg.shape == (mesh.n_nodes,) and counts.min() > 0                # every index used
    assert counts.size == 3 * 6 * 3 and np.all(counts == 27)                # 3 x 3 x 3 nodes each
    size = np.array([np.ptp(mesh.points[agg == a], axis=0) for a in range(counts.size)])
    assert np.all(size <= 2 * np.array([0.1 / 8, 0.2 / 17, 0.1 / 8]) + 1e-12)
