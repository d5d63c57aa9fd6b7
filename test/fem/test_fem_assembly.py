"""Stiffness assembly: symmetry, positive semi-definiteness, rigid-body null space and patch tests.

Linear simplices reproduce any linear displacement field exactly (constant strain), so on any mesh,
however irregular, a linear field prescribed on the boundary must come back in the interior to
round-off, and the tractions of a constant stress applied as nodal forces must give back its strain.
"""
import numpy as np
import pytest
import scipy.linalg as la

from cbc_ros.core.fem.assembly import element_stiffness, stiffness
from cbc_ros.core.fem.materials import elasticity_matrix
from cbc_ros.core.fem.mesh import Mesh, box_mesh
from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
from test_fem_helpers import (delaunay_mesh, element_displacement_gradients, minimal_supports, random_linear_field,
                              rigid_modes, traction_load)

MATS = {1: (3.0e3, 0.3), 2: (4.0e4, 0.45)}


def two_material(mesh):
    """Label cells with centroid x < 0.5 as 2 (stiffer, nearly incompressible)."""
    mesh.labels = np.where(mesh.points[mesh.cells].mean(axis=1)[:, 0] < 0.5, 2, 1)
    return mesh


def homogeneous(mesh):
    """The same mesh with every cell labelled 1."""
    return Mesh(mesh.points, mesh.cells, np.ones(len(mesh.cells), np.int64), mesh.node_sets)


MESHES = {
    "box2d": lambda: two_material(box_mesh((1.0, 1.0), (7, 6), perturb=0.22, seed=1)),
    "box3d": lambda: two_material(box_mesh((1.0, 1.0, 1.0), (4, 3, 5), perturb=0.22, seed=2)),
    "delaunay2d": lambda: two_material(delaunay_mesh(2, 120, seed=5)),
    "delaunay3d": lambda: two_material(delaunay_mesh(3, 120, seed=6)),
}


@pytest.fixture(params=sorted(MESHES), scope="module")
def mesh(request):
    return MESHES[request.param]()


def dense_K(mesh, plane="strain"):
    return stiffness(mesh, MATS, plane=plane).toarray()


def test_stiffness_is_symmetric_and_psd_with_rigid_null_space(mesh):
    K = dense_K(mesh)
    assert np.abs(K - K.T).max() <= 1e-13 * np.abs(K).max()
    w = la.eigvalsh(K)
    n_rigid = 3 if mesh.dim == 2 else 6
    assert w.min() >= -1e-12 * w.max()                           # PSD to round-off
    assert np.all(np.abs(w[:n_rigid]) <= 1e-11 * w.max())         # exactly n_rigid zero modes ...
    assert w[n_rigid] > 1e-8 * w.max()                            # ... and no mechanism besides them
    R = rigid_modes(mesh.points)
    assert np.abs(K @ R).max() <= 1e-12 * np.abs(K).max() * np.abs(R).max()


def test_stiffness_is_sparse_with_node_block_pattern(mesh):
    K = stiffness(mesh, MATS)
    d = mesh.dim
    assert K.shape == (mesh.n_dofs, mesh.n_dofs) and K.format == "csr"
    # Nonzero blocks exactly at node pairs sharing a cell (vertices of a common element).
    pairs = np.unique(np.stack([np.repeat(mesh.cells, d + 1, 1).ravel(), np.tile(mesh.cells, (1, d + 1)).ravel()],
                               1), axis=0)
    assert K.nnz == len(pairs) * d * d


def test_element_stiffness_is_the_textbook_integral():
    # One right triangle, legs a and b: B from the shape functions 1 - x/a - y/b, x/a, y/b; K = t A B^T D B.
    a, b, t = 2.0, 0.5, 0.01
    tri = Mesh(np.array([[0.0, 0.0], [a, 0.0], [0.0, b]]), np.array([[0, 1, 2]]))
    gx, gy = np.array([-1 / a, 1 / a, 0.0]), np.array([-1 / b, 0.0, 1 / b])
    B = np.zeros((3, 6))
    B[0, 0::2], B[1, 1::2], B[2, 0::2], B[2, 1::2] = gx, gy, gy, gx
    D = elasticity_matrix(5.0e3, 0.25, 2, "stress")
    Ke = element_stiffness(tri, {1: (5.0e3, 0.25)}, plane="stress", thickness=t)[0]
    assert np.allclose(Ke, t * (a * b / 2) * B.T @ D @ B, rtol=1e-13, atol=0)


def test_thickness_scales_2d_stiffness_linearly():
    mesh = box_mesh((1.0, 0.5), (4, 2), perturb=0.2)
    K1, K3 = stiffness(mesh, {1: (1.0, 0.3)}, thickness=1.0), stiffness(mesh, {1: (1.0, 0.3)}, thickness=3.0e-3)
    assert abs(K3 - 3.0e-3 * K1).max() <= 1e-15 * abs(K1).max()
    with pytest.raises(ValueError, match="thickness must be > 0 m, got -1"):
        stiffness(mesh, {1: (1.0, 0.3)}, thickness=-1.0)


def test_stiffness_is_linear_in_young_modulus_per_material(mesh):
    # K(E1, E2) = K(E1, 0-ish) + K(0-ish, E2): each label contributes its own cells only.
    K = stiffness(mesh, MATS)
    parts = []
    for label in MATS:
        sub = Mesh(mesh.points, mesh.cells[mesh.labels == label], mesh.labels[mesh.labels == label])
        parts.append(stiffness(sub, MATS))
    assert abs(K - parts[0] - parts[1]).max() <= 1e-13 * abs(K).max()
    scaled = stiffness(mesh, {k: (10.0 * E, nu) for k, (E, nu) in MATS.items()})
    assert abs(scaled - 10.0 * K).max() <= 1e-13 * abs(scaled).max()


@pytest.mark.parametrize("seed", [0, 1])
def test_displacement_patch_test(mesh, seed):
    """Linear u = A x + c prescribed on the boundary nodes: interior nodes reproduce it to round-off."""
    A, c, u_exact = random_linear_field(mesh.dim, seed)
    K = stiffness(homogeneous(mesh), {1: MATS[2]})    # a linear field is not in equilibrium across a material jump
    bnd = mesh.boundary_nodes()
    interior = np.setdiff1d(np.arange(mesh.n_nodes), bnd)
    assert interior.size > 10
    solver = LinearSolver(K, node_dofs(bnd, mesh.dim))
    exact = u_exact(mesh.points)
    u, r = solver.solve(prescribed=exact[bnd].ravel())
    err = np.abs(u.reshape(-1, mesh.dim)[interior] - exact[interior]).max()
    assert err <= 1e-10 * np.abs(exact).max()
    # The reactions are the boundary tractions of the constant stress: they balance (no body force).
    assert np.abs(r.reshape(-1, mesh.dim).sum(axis=0)).max() <= 1e-10 * np.abs(r).max()


def test_force_patch_test(mesh):
    """Tractions sigma n of a constant stress as nodal forces, only rigid modes held: constant strain back."""
    for plane in (["strain", "stress"] if mesh.dim == 2 else ["strain"]):   # plane only matters in 2D
        check_force_patch(homogeneous(mesh), plane)


def check_force_patch(mesh, plane):
    E, nu = 2.0e3, 0.35
    rng = np.random.default_rng(7)
    S = rng.standard_normal((mesh.dim, mesh.dim))
    sigma = (S + S.T) * 50.0                                          # Pa
    f = traction_load(mesh, sigma)
    supports = minimal_supports(mesh.points)
    u, r = LinearSolver(stiffness(mesh, {1: (E, nu)}, plane=plane), supports).solve(f)
    # Expected strain from the compliance (engineering constants, written out here).
    if mesh.dim == 3:
        eps = ((1 + nu) * sigma - nu * np.trace(sigma) * np.eye(3)) / E
    elif plane == "stress":
        eps = ((1 + nu) * sigma - nu * np.trace(sigma) * np.eye(2)) / E
    else:                                                             # E' = E/(1-nu^2), nu' = nu/(1-nu)
        Ep, nup = E / (1 - nu ** 2), nu / (1 - nu)
        eps = ((1 + nup) * sigma - nup * np.trace(sigma) * np.eye(2)) / Ep
    grad = element_displacement_gradients(mesh, u)
    strain = 0.5 * (grad + np.swapaxes(grad, 1, 2))
    assert np.abs(strain - eps).max() <= 1e-10 * np.abs(eps).max()
    # Statically determinate supports carry nothing under a self-equilibrated load.
    assert np.abs(r).max() <= 1e-10 * np.abs(f).max()


@pytest.mark.parametrize("dim", [2, 3])
def test_two_material_layers_reproduce_the_piecewise_linear_solution(dim):
    """Layers x < 1/2 and x > 1/2 under confined tension plus shear: u is linear in each layer.

    u = (a_i x, g_i x[, 0]) with traction continuity across the interface (normal x):
    (lambda + 2 mu)_1 a_1 = (lambda + 2 mu)_2 a_2 and mu_1 g_1 = mu_2 g_2; the stress component
    sigma_yy = lambda_i a_i jumps, which is allowed.  Exact for linear elements whose faces follow the
    interface, so the interior comes back to round-off on a perturbed mesh.
    """
    div = (8, 6) if dim == 2 else (4, 3, 3)
    flat = box_mesh((1.0,) * dim, div)
    mesh = box_mesh((1.0,) * dim, div, perturb=0.2, seed=3)
    on_interface = flat.points[:, 0] == 0.5
    mesh.points[on_interface, 0] = 0.5
    mesh = two_material(mesh)
    lame = {k: (E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))) for k, (E, nu) in MATS.items()}
    a = {1: 1e-3}
    a[2] = a[1] * (lame[1][0] + 2 * lame[1][1]) / (lame[2][0] + 2 * lame[2][1])
    g = {1: 2e-3}
    g[2] = g[1] * lame[1][1] / lame[2][1]
    x = mesh.points[:, 0]
    exact = np.zeros_like(mesh.points)
    left = x < 0.5
    exact[:, 0] = np.where(left, a[2] * x, a[2] * 0.5 + a[1] * (x - 0.5))   # label 2 is the x < 1/2 layer
    exact[:, 1] = np.where(left, g[2] * x, g[2] * 0.5 + g[1] * (x - 0.5))
    bnd = mesh.boundary_nodes()
    u, _ = LinearSolver(stiffness(mesh, MATS), node_dofs(bnd, dim)).solve(prescribed=exact[bnd].ravel())
    assert np.abs(u.reshape(-1, dim) - exact).max() <= 1e-10 * np.abs(exact).max()
    assert not np.allclose(a[1], a[2])                                       # the layers really differ
