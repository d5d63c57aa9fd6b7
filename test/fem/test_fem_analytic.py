"""Analytic solutions: uniaxial bars (exact for linear elements), a manufactured smooth solution with
its measured convergence rates, and plane strain against a 3D slab held in z."""
import numpy as np
import pytest

from cbc_ros.core.fem.assembly import stiffness
from cbc_ros.core.fem.mesh import Mesh, box_mesh, orient_cells, validate_mesh
from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
from test_fem_helpers import (body_force_load, element_displacement_gradients, l2_error, minimal_supports, on_plane,
                              quad_points, simplex_quadrature, traction_load)

E, NU = 1.0e4, 0.3
LAME = (E * NU / ((1 + NU) * (1 - 2 * NU)), E / (2 * (1 + NU)))


# --- uniaxial bar ---------------------------------------------------------------------------------

@pytest.mark.parametrize("dim,plane", [(2, "stress"), (2, "strain"), (3, None)])
def test_uniaxial_bar_end_displacement_is_FL_over_EA(dim, plane):
    """End load F on a bar with lateral contraction free: u_x(L) = F L / (E' A) and the whole linear field.

    Plane stress (and 3D): E' = E, nu' = nu.  Plane strain: E' = E / (1 - nu^2), nu' = nu / (1 - nu).
    The end traction is uniform, so the exact field is linear and linear elements give it exactly.
    """
    L, H, W, t = 0.12, 0.03, 0.02, 0.01                          # m; t is the 2D thickness
    lengths = (L, H) if dim == 2 else (L, H, W)
    mesh = box_mesh(lengths, (8, 3) if dim == 2 else (6, 3, 2), perturb=0.2, seed=9)
    area = H * t if dim == 2 else H * W
    F = 2.5                                                      # N, total end force
    sigma = np.zeros((dim, dim))
    sigma[0, 0] = F / area
    thick = t if dim == 2 else 1.0
    f = traction_load(mesh, sigma, on_plane(mesh, 0, L), thickness=thick)
    assert f.reshape(-1, dim).sum(axis=0) == pytest.approx(np.eye(dim)[0] * F, rel=1e-12, abs=1e-12)
    origin = int(np.argmin(np.linalg.norm(mesh.points, axis=1)))
    fixed = [node_dofs(mesh.node_sets["min0"], dim, [0]), node_dofs([origin], dim, range(1, dim))]
    if dim == 3:                                                  # stop the rotation about x
        corner = int(np.argmin(np.linalg.norm(mesh.points - [0, H, 0], axis=1)))
        fixed.append(node_dofs([corner], dim, [2]))
    K = stiffness(mesh, {1: (E, NU)}, plane=plane or "strain", thickness=thick)
    u, r = LinearSolver(K, np.concatenate(fixed)).solve(f)
    Ep, nup = (E / (1 - NU ** 2), NU / (1 - NU)) if plane == "strain" else (E, NU)
    exact = -nup * sigma[0, 0] / Ep * mesh.points
    exact[:, 0] = sigma[0, 0] / Ep * mesh.points[:, 0]
    u = u.reshape(-1, dim)
    assert np.abs(u - exact).max() <= 1e-10 * np.abs(exact).max()
    end = mesh.node_sets["max0"]
    assert u[end, 0] == pytest.approx(F * L / (Ep * area), rel=1e-10)
    assert r.reshape(-1, dim).sum(axis=0) == pytest.approx(-np.eye(dim)[0] * F, rel=1e-10, abs=1e-10 * F)


# --- manufactured solution ------------------------------------------------------------------------

class Manufactured:
    """u = sum_t c_t prod_j sin(w_tj x_j + p_tj), body force b = -div sigma = -(lam + mu) grad div u - mu lap u.

    Plane strain in 2D (the 3D Lame constants, eps_zz = 0), constant material.
    """

    def __init__(self, dim, seed=11):
        rng = np.random.default_rng(seed)
        self.dim = dim
        self.terms = [(rng.uniform(-1, 1, dim) * 1e-2, np.pi * rng.uniform(0.4, 1.0, dim), rng.uniform(0, 1, dim))
                      for _ in range(2)]

    def u(self, x):
        return sum(np.prod(np.sin(x * w + p), axis=-1)[..., None] * c for c, w, p in self.terms)

    def grad(self, x):
        """[..., i, j] = d u_i / d x_j."""
        out = 0.0
        for c, w, p in self.terms:
            s, co = np.sin(x * w + p), np.cos(x * w + p)
            g = np.stack([w[k] * co[..., k] * np.prod(np.delete(s, k, axis=-1), axis=-1) for k in range(self.dim)], -1)
            out = out + c[:, None] * g[..., None, :]
        return out

    def _hessian(self, x, w, p):
        s, co = np.sin(x * w + p), np.cos(x * w + p)
        H = np.empty(x.shape + (self.dim,))
        for k in range(self.dim):
            for m in range(self.dim):
                if k == m:
                    H[..., k, m] = -w[k] ** 2 * np.prod(s, axis=-1)
                else:
                    rest = np.prod(np.delete(s, [k, m], axis=-1), axis=-1)
                    H[..., k, m] = w[k] * w[m] * co[..., k] * co[..., m] * rest
        return H

    def body(self, x):
        lam, mu = LAME
        out = 0.0
        for c, w, p in self.terms:
            H = self._hessian(x, w, p)
            out = out - (lam + mu) * (H @ c) - mu * np.trace(H, axis1=-2, axis2=-1)[..., None] * c
        return out


def energy_error(mesh, u, ms, n=4):
    """Energy norm of u - u_h: sqrt(int lam tr(e)^2 + 2 mu e : e), e the strain error."""
    lam_q, w = simplex_quadrature(mesh.dim, n)
    xq, meas = quad_points(mesh, lam_q)
    d = ms.grad(xq) - element_displacement_gradients(mesh, u)[:, None]
    e = 0.5 * (d + np.swapaxes(d, -1, -2))
    lam, mu = LAME
    dens = lam * np.trace(e, axis1=-2, axis2=-1) ** 2 + 2 * mu * (e * e).sum(axis=(-1, -2))
    return np.sqrt(np.einsum("q,mq,m->", w, dens, meas))


def solve_manufactured(mesh, ms):
    bnd = mesh.boundary_nodes()
    K = stiffness(mesh, {1: (E, NU)})
    f = body_force_load(mesh, ms.body)
    u, _ = LinearSolver(K, node_dofs(bnd, mesh.dim)).solve(f, prescribed=ms.u(mesh.points[bnd]).ravel())
    return u


@pytest.mark.parametrize("dim", [2, 3])
def test_manufactured_solution_derivatives_are_consistent(dim):
    """The hand-derived gradient and body force agree with central differences of u and of sigma."""
    ms = Manufactured(dim)
    x = np.random.default_rng(0).uniform(0, 1, (5, dim))
    h = 1e-5
    fd = np.stack([(ms.u(x + h * e) - ms.u(x - h * e)) / (2 * h) for e in np.eye(dim)], axis=-1)
    assert np.allclose(ms.grad(x), fd, rtol=0, atol=1e-8 * np.abs(fd).max())
    lam, mu = LAME

    def stress(y):
        g = ms.grad(y)
        eps = 0.5 * (g + np.swapaxes(g, -1, -2))
        return lam * np.trace(eps, axis1=-2, axis2=-1)[..., None, None] * np.eye(dim) + 2 * mu * eps

    div = sum((stress(x + h * e)[..., :, j] - stress(x - h * e)[..., :, j]) / (2 * h)
              for j, e in enumerate(np.eye(dim)))
    assert np.allclose(ms.body(x), -div, rtol=0, atol=1e-6 * np.abs(div).max())


@pytest.mark.parametrize("dim,divisions", [(2, (8, 16, 32, 64)), (3, (6, 8, 10, 12))])
def test_manufactured_solution_converges_at_the_theoretical_rates(dim, divisions):
    """Perturbed meshes, exact u on the boundary, consistent body forces: L2 ~ h^2, energy ~ h."""
    ms = Manufactured(dim)
    l2, en = [], []
    for n in divisions:
        mesh = box_mesh((1.0,) * dim, (n,) * dim, perturb=0.2, seed=n)
        u = solve_manufactured(mesh, ms)
        l2.append(l2_error(mesh, u, ms.u))
        en.append(energy_error(mesh, u, ms))
    logh = np.log(1.0 / np.asarray(divisions))
    slope_l2, slope_en = np.polyfit(logh, np.log(l2), 1)[0], np.polyfit(logh, np.log(en), 1)[0]
    print(f"{dim}D slopes: L2 {slope_l2:.3f}, energy {slope_en:.3f}")
    assert slope_l2 == pytest.approx(2.0, abs=0.15)
    assert slope_en == pytest.approx(1.0, abs=0.15)
    assert np.all(np.diff(l2) < 0) and np.all(np.diff(en) < 0)


# --- plane strain against a 3D slab ---------------------------------------------------------------

def slab(mesh2d, depth):
    """The 2D mesh extruded one layer in z (Kuhn tetrahedra); 3D node 2 i + k sits over 2D node i at z = k depth.

    Returns the 3D mesh, and the 3D nodes over the 2D nodes at z = 0 and z = depth.
    """
    n_div = [len(np.unique(mesh2d.points[mesh2d.node_sets[f"min{1 - a}"], a])) - 1 for a in range(2)]
    flat = box_mesh((1.0, 1.0, depth), (*n_div, 1))
    pts = flat.points.copy()
    pts[:, :2] = np.repeat(mesh2d.points, 2, axis=0)                 # node-major grid: 3D node = 2 i + k
    assert np.allclose(flat.points[::2, :2], box_mesh((1.0, 1.0), n_div).points)
    mesh3d = Mesh(pts, orient_cells(pts, flat.cells), None, flat.node_sets)
    validate_mesh(mesh3d)
    return mesh3d, np.arange(0, 2 * mesh2d.n_nodes, 2), np.arange(1, 2 * mesh2d.n_nodes, 2)


def solve_slab(mesh3d, f, fixed_inplane=(), prescribed_inplane=None):
    """3D solve with u_z = 0 at every node (both z faces) and the given in-plane DOFs prescribed."""
    uz = node_dofs(np.arange(mesh3d.n_nodes), 3, [2])
    fixed = np.concatenate([uz, np.asarray(fixed_inplane, np.int64)])
    g = np.zeros(fixed.size) if prescribed_inplane is None else np.concatenate([np.zeros(uz.size), prescribed_inplane])
    order = np.argsort(fixed)
    u, _ = LinearSolver(stiffness(mesh3d, {1: (E, NU)}), fixed).solve(f, prescribed=g[order])
    return u.reshape(-1, 3)


def test_plane_strain_equals_slab_for_constant_stress():
    """Both element types reproduce linear fields, and a constant in-plane stress has a linear exact
    solution, so plane strain and the 3D slab (sigma_zz = nu (sigma_xx + sigma_yy) carried by the
    z supports) agree to round-off at matching nodes, on the same perturbed in-plane mesh."""
    depth = 0.05
    mesh2d = box_mesh((1.0, 1.0), (6, 5), perturb=0.2, seed=4)
    mesh3d, bottom, top = slab(mesh2d, depth)
    sigma = np.array([[30.0, -12.0], [-12.0, 7.0]])
    sup2 = minimal_supports(mesh2d.points)
    f2 = traction_load(mesh2d, sigma, thickness=depth)
    u2, _ = LinearSolver(stiffness(mesh2d, {1: (E, NU)}, plane="strain", thickness=depth), sup2).solve(f2)
    s3 = np.zeros((3, 3))
    s3[:2, :2] = sigma
    z = mesh3d.points[:, 2]
    lateral = lambda faces: np.ptp(z[faces], axis=1) > 0          # noqa: E731  (not on a z face)
    f3 = traction_load(mesh3d, s3, lateral)
    sup3 = bottom[sup2 // 2] * 3 + sup2 % 2                        # same in-plane supports, bottom layer
    u3 = solve_slab(mesh3d, f3, sup3)
    u2 = u2.reshape(-1, 2)
    scale = np.abs(u2).max()
    assert np.abs(u3[bottom, :2] - u2).max() <= 1e-10 * scale
    assert np.abs(u3[top, :2] - u2).max() <= 1e-10 * scale


def test_plane_strain_and_slab_converge_together_for_a_curved_solution():
    """For a curved (manufactured) solution the triangles and the Kuhn tetrahedra differ by their
    discretisation errors, O(h^2) each in L2: the L2 distance of the two in-plane fields, and the
    z-dependence of the slab's (asymmetric tetrahedra) field, fall at least like h^2."""
    ms = Manufactured(2)
    dist, zdep, err = [], [], []
    for n in (6, 12, 24):
        mesh2d = box_mesh((1.0, 1.0), (n, n), perturb=0.2, seed=n)
        u2 = solve_manufactured(mesh2d, ms).reshape(-1, 2)
        mesh3d, bottom, top = slab(mesh2d, 1.0 / n)
        body3 = lambda x: np.concatenate([ms.body(x[..., :2]), np.zeros(x.shape[:-1] + (1,))], axis=-1)  # noqa: E731
        bnd = mesh2d.boundary_nodes()
        lateral = np.concatenate([bottom[bnd], top[bnd]])
        dofs = node_dofs(lateral, 3, [0, 1])
        vals = np.tile(ms.u(mesh2d.points[bnd]), (2, 1)).ravel()
        u3 = solve_slab(mesh3d, body_force_load(mesh3d, body3), dofs, vals)
        dist.append(l2_error(mesh2d, u3[bottom, :2] - u2, np.zeros_like))
        zdep.append(l2_error(mesh2d, u3[bottom, :2] - u3[top, :2], np.zeros_like))
        err.append(l2_error(mesh2d, u2, ms.u))
    logn = np.log([6, 12, 24])
    slope, slope_z = np.polyfit(logn, -np.log(dist), 1)[0], np.polyfit(logn, -np.log(zdep), 1)[0]
    print(f"plane strain vs slab: L2 distance {np.array(dist)} (slope {slope:.3f}), plane strain error "
          f"{np.array(err)}, slab z-dependence slope {slope_z:.3f}")
    assert slope > 1.85 and slope_z > 1.85
    assert np.all(np.diff(dist) < 0) and dist[-1] < err[-1]       # within the discretisation error
