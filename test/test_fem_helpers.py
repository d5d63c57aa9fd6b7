"""Independent FEM tools for the core tests, and tests of the tools themselves.

Written from the textbook formulas, not from ``cbc_ros.core``, so that the core is checked against
something else: simplex quadrature (Stroud conical product of Gauss-Jacobi rules), boundary facets with
outward normals, consistent nodal loads for tractions and body forces, rigid-body modes, a statically
determinate set of supports, and an unstructured Delaunay mesh of random points.
The other ``test_fem_*`` modules import this one (pytest puts ``test/`` on ``sys.path``).
"""
from math import factorial

import numpy as np
import pytest
from scipy.spatial import Delaunay
from scipy.special import roots_jacobi

from cbc_ros.core.fem.mesh import Mesh, orient_cells, rigid_modes


# --- quadrature -------------------------------------------------------------------------------------

def simplex_quadrature(dim, n=4):
    """Barycentric points (q, dim + 1) and weights (q,) summing to 1, exact to degree 2 n - 1."""
    rules = []
    for a in range(dim):                      # weight (1 - t)^(dim - 1 - a) on [0, 1]
        alpha = dim - 1 - a
        x, w = roots_jacobi(n, alpha, 0.0)
        rules.append(((1 + x) / 2, w / 2 ** (alpha + 1)))
    grids = np.meshgrid(*[r[0] for r in rules], indexing="ij")
    wgrid = np.meshgrid(*[r[1] for r in rules], indexing="ij")
    t = [g.ravel() for g in grids]            # t[0] is the outermost (collapsed) direction
    w = np.prod([g.ravel() for g in wgrid], axis=0)
    # Collapsed coordinates: x_0 = t_0, x_1 = t_1 (1 - t_0), x_2 = t_2 (1 - t_0)(1 - t_1).
    lam = np.zeros((w.size, dim + 1))
    rest = np.ones(w.size)
    for a in range(dim):
        lam[:, a + 1] = t[a] * rest
        rest = rest * (1 - t[a])
    lam[:, 0] = 1 - lam[:, 1:].sum(axis=1)
    return lam, w / w.sum()


def quad_points(mesh, lam):
    """Physical quadrature points, shape (m, q, dim), and element measures (m,)."""
    x = mesh.points[mesh.cells]                                   # (m, k, dim)
    jac = x[:, 1:] - x[:, :1]
    meas = np.abs(np.linalg.det(jac)) / factorial(mesh.dim)
    return np.einsum("qk,mkd->mqd", lam, x), meas


def body_force_load(mesh, body, thickness=1.0, n=4):
    """Consistent nodal loads  f_i = int b(x) N_i dx  for a body force density ``body(x) -> (..., dim)``."""
    lam, w = simplex_quadrature(mesh.dim, n)
    xq, meas = quad_points(mesh, lam)
    b = body(xq)                                                  # (m, q, dim)
    fe = np.einsum("q,qk,mqd,m->mkd", w, lam, b, meas * thickness)
    f = np.zeros((mesh.n_nodes, mesh.dim))
    np.add.at(f, mesh.cells, fe)
    return f.ravel()


def l2_error(mesh, u_h, exact, n=4):
    """|| u - u_h ||_L2 with u_h the piecewise-linear field of nodal values (n_nodes, dim)."""
    lam, w = simplex_quadrature(mesh.dim, n)
    xq, meas = quad_points(mesh, lam)
    uh_q = np.einsum("qk,mkd->mqd", lam, u_h.reshape(mesh.n_nodes, -1)[mesh.cells])
    err = ((exact(xq) - uh_q) ** 2).sum(axis=2)
    return np.sqrt(np.einsum("q,mq,m->", w, err, meas))


def gradients(mesh):
    """Shape-function gradients (m, dim + 1, dim) from the inverse transposed Jacobian."""
    x = mesh.points[mesh.cells]
    jac = np.swapaxes(x[:, 1:] - x[:, :1], 1, 2)                 # columns are edge vectors
    ref = np.vstack([-np.ones(mesh.dim), np.eye(mesh.dim)])       # reference gradients (k, dim)
    return ref @ np.linalg.inv(jac)


def element_displacement_gradients(mesh, u):
    """Constant grad u_h per element, (m, dim, dim) with [e, i, j] = d u_i / d x_j."""
    g = gradients(mesh)
    ue = u.reshape(mesh.n_nodes, -1)[mesh.cells]                  # (m, k, dim)
    return np.einsum("mki,mkj->mij", ue, g)


# --- boundary and loads ----------------------------------------------------------------------------

def boundary_facets_outward(mesh):
    """Boundary facets (f, dim) and outward normals scaled by the facet measure (f, dim)."""
    k = mesh.dim + 1
    faces, opposite = [], []
    for j in range(k):
        faces.append(np.delete(mesh.cells, j, axis=1))
        opposite.append(mesh.cells[:, j])
    faces, opposite = np.concatenate(faces), np.concatenate(opposite)
    _, inv, cnt = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
    keep = cnt[inv.ravel()] == 1
    faces, opposite = faces[keep], opposite[keep]
    x = mesh.points[faces]
    if mesh.dim == 2:
        e = x[:, 1] - x[:, 0]
        normal = np.stack([e[:, 1], -e[:, 0]], axis=1)            # length = edge length
    else:
        normal = 0.5 * np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    inward = ((mesh.points[opposite] - x[:, 0]) * normal).sum(axis=1) > 0
    normal[inward] *= -1
    return faces, normal


def traction_load(mesh, stress, facet_filter=None, thickness=1.0):
    """Consistent nodal forces of the traction ``sigma n`` of a constant stress tensor on boundary facets.

    stress: (dim, dim) symmetric tensor; facet_filter(facet_nodes) -> bool mask selects facets.
    """
    faces, normal = boundary_facets_outward(mesh)
    if facet_filter is not None:
        keep = facet_filter(faces)
        faces, normal = faces[keep], normal[keep]
    t = normal @ np.asarray(stress).T * thickness                  # sigma n * measure
    f = np.zeros((mesh.n_nodes, mesh.dim))
    np.add.at(f, faces, np.repeat(t[:, None, :] / mesh.dim, mesh.dim, axis=1))
    return f.ravel()


def on_plane(mesh, axis, value, tol=1e-12):
    """facet_filter for facets whose nodes all lie on the plane x[axis] = value."""
    near = np.abs(mesh.points[:, axis] - value) <= tol * max(1.0, abs(value))
    return lambda faces: near[faces].all(axis=1)


# --- rigid modes and supports ----------------------------------------------------------------------


def minimal_supports(points):
    """3 (2D) or 6 (3D) DOFs that hold the rigid modes and nothing else (statically determinate)."""
    dim = points.shape[1]
    R = rigid_modes(points)
    c = points.mean(axis=0)
    a = int(np.argmin(((points - points.min(axis=0)) ** 2).sum(axis=1)))
    b = int(np.argmax(((points - points[a]) ** 2).sum(axis=1)))
    rel = points - points[a]
    ab = rel[b] / np.linalg.norm(rel[b])
    off = np.linalg.norm(rel - np.outer(rel @ ab, ab), axis=1)          # distance from the line a-b
    cands = [a, b, int(np.argmax(off)), int(np.argmax(((points - c) ** 2).sum(axis=1)))]
    dofs = []
    for node in cands:
        for comp in range(dim):
            trial = dofs + [node * dim + comp]
            if np.linalg.matrix_rank(R[trial]) == len(trial):
                dofs = trial
    if len(dofs) != R.shape[1]:
        raise RuntimeError("could not find statically determinate supports")
    return np.array(dofs)


# --- meshes ----------------------------------------------------------------------------------------

def delaunay_mesh(dim, n_points, seed=0):
    """Unstructured mesh: Delaunay triangulation of random points in the unit square / cube.

    The box corners are added so the domain is the box; near-flat hull simplices (coplanar box
    corners) are dropped, which leaves a valid conforming mesh.
    """
    rng = np.random.default_rng(seed)
    corners = np.stack(np.meshgrid(*[[0.0, 1.0]] * dim, indexing="ij"), -1).reshape(-1, dim)
    pts = np.vstack([corners, rng.uniform(0.02, 0.98, (n_points, dim))])
    cells = Delaunay(pts).simplices.astype(np.int64)
    x = pts[cells]
    vol = np.linalg.det(x[:, 1:] - x[:, :1]) / factorial(dim)
    cells = cells[np.abs(vol) > 1e-6 / n_points]
    used = np.unique(cells)
    remap = np.full(len(pts), -1)
    remap[used] = np.arange(used.size)
    pts = pts[used]
    return Mesh(pts, orient_cells(pts, remap[cells]))


def random_linear_field(dim, seed):
    """u(x) = A x + c with a random general (non-symmetric) A."""
    rng = np.random.default_rng(seed)
    A, c = rng.standard_normal((dim, dim)) * 1e-2, rng.standard_normal(dim) * 1e-3
    return A, c, (lambda x: x @ A.T + c)


# --- tests of the tools ----------------------------------------------------------------------------

@pytest.mark.parametrize("dim", [2, 3])
def test_quadrature_integrates_monomials_exactly(dim):
    # int over the unit simplex of x^a y^b (z^c) = a! b! c! / (a + b + c + dim)!
    lam, w = simplex_quadrature(dim, n=4)
    vol = 1.0 / factorial(dim)
    x = lam[:, 1:]
    for powers in np.ndindex(*(8,) * dim):
        if sum(powers) > 7:
            continue
        exact = np.prod([factorial(p) for p in powers]) / factorial(sum(powers) + dim)
        got = vol * (w * np.prod(x ** np.array(powers), axis=1)).sum()
        assert got == pytest.approx(exact, rel=1e-12), powers


@pytest.mark.parametrize("dim", [2, 3])
def test_outward_normals_close_and_point_out(dim):
    mesh = delaunay_mesh(dim, 40, seed=3)
    faces, normal = boundary_facets_outward(mesh)
    # A closed surface: sum of n dA = 0; and for the unit box, int x . n dA = dim * volume = dim.
    assert np.abs(normal.sum(axis=0)).max() < 1e-12
    centroids = mesh.points[faces].mean(axis=1)
    volume = quad_points(mesh, simplex_quadrature(dim, 1)[0])[1].sum()
    assert (centroids * normal).sum() == pytest.approx(dim * volume, rel=1e-12)
    assert np.array_equal(np.unique(np.sort(faces, 1), axis=0),
                          np.unique(np.sort(mesh.boundary_facets(), 1), axis=0))


@pytest.mark.parametrize("dim", [2, 3])
def test_supports_hold_exactly_the_rigid_modes(dim):
    mesh = delaunay_mesh(dim, 30, seed=1)
    dofs = minimal_supports(mesh.points)
    R = rigid_modes(mesh.points)
    assert len(dofs) == R.shape[1] and np.linalg.matrix_rank(R[dofs]) == R.shape[1]


def test_body_force_load_sums_to_total_force():
    mesh = delaunay_mesh(2, 50, seed=2)
    f = body_force_load(mesh, lambda x: np.stack([x[..., 0] * x[..., 1], np.ones_like(x[..., 0])], -1))
    # int_[0,1]^2 x y = 1/4; int 1 = 1.
    assert f.reshape(-1, 2).sum(axis=0) == pytest.approx([0.25, 1.0], rel=1e-12)
