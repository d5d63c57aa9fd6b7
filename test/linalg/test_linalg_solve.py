"""LinearSolver: condensed solves with prescribed values, many loads at once, reactions in equilibrium,
per-solve extra constraints on the stored factorisation, and clear errors for singular or bad input."""
import numpy as np
import pytest
import scipy.sparse as sp

from cbc_ros.core.fem.assembly import stiffness
from cbc_ros.core.fem.mesh import box_mesh
from cbc_ros.core.linalg.solve import LinearSolver, SolveError, factorize, node_dofs
from test_fem_helpers import rigid_modes


@pytest.fixture(scope="module", params=[2, 3])
def model(request):
    dim = request.param
    mesh = box_mesh((1.0,) * dim, (6, 5) if dim == 2 else (3, 3, 4), perturb=0.2, seed=dim)
    mesh.labels[::3] = 2
    K = stiffness(mesh, {1: (1.0e4, 0.3), 2: (3.0e4, 0.4)})
    fixed = node_dofs(mesh.node_sets["min1"], dim)
    return mesh, K, fixed


def dense_reference(K, fixed, f, g):
    """u from the dense condensation K_ff u_f = f_f - K_fc g, written out with numpy."""
    K = K.toarray()
    free = np.setdiff1d(np.arange(K.shape[0]), fixed)
    u = np.zeros_like(f)
    u[fixed] = g
    u[free] = np.linalg.solve(K[np.ix_(free, free)], f[free] - K[np.ix_(free, fixed)] @ g)
    return u


def loads(mesh, fixed, k, seed=0):
    rng = np.random.default_rng(seed)
    return rng.standard_normal((mesh.n_dofs, k)), rng.standard_normal((fixed.size, k)) * 1e-3


def test_prescribed_values_match_dense_condensation(model):
    mesh, K, fixed = model
    F, G = loads(mesh, fixed, 1)
    u, r = LinearSolver(K, fixed).solve(F[:, 0], prescribed=G[:, 0])
    ref = dense_reference(K, fixed, F[:, 0], G[:, 0])
    assert u.shape == r.shape == (mesh.n_dofs,)
    assert np.abs(u - ref).max() <= 1e-10 * np.abs(ref).max()
    assert np.array_equal(u[fixed], G[:, 0])


def test_many_right_hand_sides_equal_one_by_one(model):
    mesh, K, fixed = model
    F, G = loads(mesh, fixed, 5, seed=1)
    solver = LinearSolver(K, fixed)
    U, R = solver.solve(F, prescribed=G)
    assert U.shape == R.shape == (mesh.n_dofs, 5)
    for j in range(5):
        u, r = solver.solve(F[:, j], prescribed=G[:, j])
        assert np.abs(U[:, j] - u).max() <= 1e-12 * np.abs(u).max()
        assert np.abs(R[:, j] - r).max() <= 1e-12 * np.abs(r).max()
    # A single load or a single prescribed vector broadcasts over the other's columns.
    U2, _ = solver.solve(F[:, :1], prescribed=G)
    U3, _ = solver.solve(F[:, 0], prescribed=G)
    assert np.allclose(U2, U3, rtol=0, atol=0)
    assert np.abs(U2[:, 2] - solver.solve(F[:, 0], prescribed=G[:, 2])[0]).max() <= 1e-12 * np.abs(U2).max()


def test_reactions_balance_the_applied_load(model):
    mesh, K, fixed = model
    F, G = loads(mesh, fixed, 3, seed=2)
    U, R = LinearSolver(K, fixed).solve(F, prescribed=G)
    free = np.setdiff1d(np.arange(mesh.n_dofs), fixed)
    assert np.all(R[free] == 0)
    assert np.abs(K @ U - F - R).max() <= 1e-10 * np.abs(F).max()        # K u = f + r everywhere
    # Force and moment equilibrium of the whole body: rigid modes are orthogonal to f + r.
    total = rigid_modes(mesh.points).T @ (F + R)
    assert np.abs(total).max() <= 1e-10 * np.abs(F).sum(axis=0).max()
    per_component = (F + R).reshape(mesh.n_nodes, mesh.dim, 3).sum(axis=0)
    assert np.abs(per_component).max() <= 1e-10 * np.abs(F).sum(axis=0).max()


def test_extra_dofs_equal_a_new_solver_with_those_dofs_fixed(model):
    mesh, K, fixed = model
    top = node_dofs(mesh.node_sets["max1"][:3], mesh.dim)
    F, G = loads(mesh, fixed, 2, seed=3)
    vals = np.random.default_rng(4).standard_normal((top.size, 2)) * 1e-3
    u_extra, r_extra = LinearSolver(K, fixed).solve(F, prescribed=G, extra_dofs=top, extra_values=vals)
    both = np.concatenate([fixed, top])
    order = np.argsort(both)                                # LinearSolver takes values in sorted-DOF order
    u_new, r_new = LinearSolver(K, both).solve(F, prescribed=np.vstack([G, vals])[order])
    assert np.abs(u_extra - u_new).max() <= 1e-10 * np.abs(u_new).max()
    assert np.abs(r_extra - r_new).max() <= 1e-8 * np.abs(r_new).max()
    assert np.abs(u_extra[top] - vals).max() <= 1e-12 * np.abs(vals).max()
    # Zero extra values by default, and one vector broadcast over many loads.
    u0, _ = LinearSolver(K, fixed).solve(F[:, 0], extra_dofs=top)
    assert np.abs(u0[top]).max() <= 1e-14 * np.abs(u0).max()


def test_extra_dofs_errors(model):
    mesh, K, fixed = model
    solver = LinearSolver(K, fixed)
    with pytest.raises(ValueError, match=rf"extra prescribed DOF\(s\) \[{fixed[0]}\] are already fixed"):
        solver.solve(extra_dofs=[fixed[0]])
    with pytest.raises(ValueError, match="extra prescribed DOFs repeat"):
        solver.solve(extra_dofs=[mesh.n_dofs - 1, mesh.n_dofs - 1])
    for bad in (-1, mesh.n_dofs):
        with pytest.raises(ValueError, match=rf"extra prescribed DOF\(s\) \[{bad}\] outside \[0, {mesh.n_dofs}\)"):
            solver.solve(extra_dofs=[bad])
    with pytest.raises(ValueError, match=r"extra_values must have shape \(2,\) or \(2, 1\), got \(3,\)"):
        solver.solve(extra_dofs=[mesh.n_dofs - 1, mesh.n_dofs - 2], extra_values=[1.0, 2.0, 3.0])


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("held", ["none", "one node"])
def test_unsupported_model_raises_solve_error(dim, held):
    mesh = box_mesh((1.0,) * dim, (8,) * dim if dim == 2 else (4,) * dim, perturb=0.2)
    K = stiffness(mesh, {1: (1.0e4, 0.3)})
    fixed = [] if held == "none" else node_dofs([0], dim)          # one pinned node: rotation still free
    with pytest.raises(SolveError, match="is the model held against rigid motion"):
        LinearSolver(K, fixed)


def test_singular_detection_accepts_ill_conditioned_but_held_models():
    # A 200:1 cantilever clamped at one end is held, however soft in bending.
    mesh = box_mesh((200.0, 1.0), (200, 1))
    K = stiffness(mesh, {1: (1.0e4, 0.3)})
    solver = LinearSolver(K, node_dofs(mesh.node_sets["min0"], 2))
    f = np.zeros(mesh.n_dofs)
    f[node_dofs(mesh.node_sets["max0"], 2, [1])] = -0.5
    u, _ = solver.solve(f)
    # Euler-Bernoulli tip deflection F L^3 / (3 E' I), plane strain E' = E / (1 - nu^2), I = h^3 / 12;
    # linear triangles lock in bending, so the FE beam is stiffer (smaller deflection), never softer.
    tip = -u[node_dofs(mesh.node_sets["max0"], 2, [1])].mean()
    beam = 1.0 * 200.0 ** 3 / (3 * 1.0e4 / (1 - 0.09) / 12.0)
    assert 0.05 * beam < tip < 1.01 * beam


def test_non_finite_input_is_rejected_and_the_solver_still_works(model):
    mesh, K, fixed = model
    solver = LinearSolver(K, fixed)
    free = np.setdiff1d(np.arange(mesh.n_dofs), fixed)
    f = np.ones(mesh.n_dofs)
    f[free[4]] = np.nan
    with pytest.raises(ValueError, match=rf"force is not finite at DOF {free[4]} \(of 1 such"):
        solver.solve(f)
    g = np.zeros(fixed.size)
    g[2] = np.inf
    with pytest.raises(ValueError, match=rf"prescribed displacement is not finite at DOF {fixed[2]}"):
        solver.solve(prescribed=g)
    F = np.ones((mesh.n_dofs, 2))
    F[7, 1] = -np.inf
    with pytest.raises(ValueError, match="force is not finite at DOF 7"):
        solver.solve(F)
    u, _ = solver.solve(np.ones(mesh.n_dofs))
    assert np.all(np.isfinite(u))


def test_bad_shapes_and_fixed_dofs(model):
    mesh, K, fixed = model
    solver = LinearSolver(K, fixed)
    n = mesh.n_dofs
    with pytest.raises(ValueError, match=rf"force must have shape \({n},\) or \({n}, 1\), got \({2 * n},\)"):
        solver.solve(np.ones(2 * n))                              # a flattened (n, 2) load is not reinterpreted
    with pytest.raises(ValueError, match=rf"prescribed must have shape \({fixed.size},\)"):
        solver.solve(prescribed=np.zeros(fixed.size + 1))
    with pytest.raises(ValueError, match=r"prescribed must have shape \(\d+,\) or \(\d+, 3\), got \(\d+, 2\)"):
        solver.solve(np.ones((n, 3)), prescribed=np.zeros((fixed.size, 2)))
    with pytest.raises(ValueError, match=rf"fixed DOFs must lie in \[0, {n}\)"):
        LinearSolver(K, [n])


def test_fully_fixed_and_factorize_edge_cases():
    K = sp.identity(4, format="csr") * 2.0
    u, r = LinearSolver(K, [0, 1, 2, 3]).solve(np.ones(4), prescribed=[1.0, 2.0, 3.0, 4.0])
    assert np.array_equal(u, [1.0, 2.0, 3.0, 4.0]) and np.allclose(r, 2 * u - 1)
    with pytest.raises(SolveError, match="not positive definite"):
        factorize(sp.csr_matrix(np.array([[1.0, 2.0], [2.0, 1.0]])))
    assert np.allclose(factorize(sp.csr_matrix(np.array([[4.0, 1.0], [1.0, 3.0]])))(np.array([1.0, 2.0])),
                       np.linalg.solve([[4.0, 1.0], [1.0, 3.0]], [1.0, 2.0]))


def test_node_dofs_is_node_major():
    assert node_dofs([2, 0], 3).tolist() == [6, 7, 8, 0, 1, 2]
    assert node_dofs([2, 0], 2, [1]).tolist() == [5, 1]
