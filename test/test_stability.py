"""Stability at the extremes: every case gives an accurate answer or a clear error.

Accuracy is checked against exact answers: linear fields that linear simplices reproduce exactly (patch
tests), the St. Venant pure-bending field, series springs, exact linearity and unit scaling, and the exact
static condensation.  Every solve also gets a residual check.  Each test records a row (case, outcome,
error or message); with ``CBC_STABILITY_TABLE=path`` set the module writes them as a markdown table.
"""
import os

import numpy as np
import pytest

from cbc_ros.core.cbc.compliance import Compliance
from cbc_ros.core.cbc.condensation import exact_compliance_matrix
from cbc_ros.core.cbc.estimators import ObservationError
from cbc_ros.core.cbc.registry import DEFAULT, ESTIMATORS, make_estimator
from cbc_ros.core.cbc.roi import RoiSolver, delta
from cbc_ros.core.fem.assembly import stiffness
from cbc_ros.core.fem.mesh import Mesh, MeshError, box_mesh, signed_volumes, validate_mesh
from cbc_ros.core.fem.mesh_io import load_mesh
from cbc_ros.core.linalg.solve import LinearSolver, SolveError, node_dofs
from cbc_ros.core.scene.model import RoiModel, Scene

EPS = np.finfo(float).eps
ROWS = {}


def record(case, outcome, detail):
    """One row of the stability table (the last record of a case wins)."""
    ROWS[case] = (outcome, detail)


@pytest.fixture(scope="module", autouse=True)
def stability_table():
    yield
    path = os.environ.get("CBC_STABILITY_TABLE")
    if path and ROWS:
        lines = ["| case | outcome | error or message |", "|---|---|---|"]
        lines += [f"| {c} | {o} | {d} |" for c, (o, d) in ROWS.items()]
        with open(path, "w", encoding="utf-8") as fh:
            fh.write("\n".join(lines) + "\n")


def residual(K, u, f, free):
    """Normwise backward error of the free rows: ||K u - f||_inf / (||K||_inf ||u||_inf + ||f||_inf).

    A backward-stable solve gives a small multiple of eps whatever the conditioning."""
    r = (K @ u - f)[free]
    knorm = abs(K).sum(axis=1).max()
    return np.abs(r).max() / max(knorm * np.abs(u).max() + np.abs(f).max(), 1e-300)


def end_face_loads(mesh, axis, value, traction):
    """Consistent nodal forces (n_dofs,) of the normal traction ``traction(points)`` (linear) on the face
    ``x_axis = value``: for a linear triangle of area A, f_i = A / 12 (t_i + sum_j t_j)."""
    x = mesh.points
    fac = mesh.boundary_facets()
    face = fac[np.all(np.isclose(x[fac][:, :, axis], value), axis=1)]
    P = x[face]
    area = 0.5 * np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
    t = traction(x)[face]
    f = np.zeros(mesh.n_dofs)
    np.add.at(f, face * 3 + axis, area[:, None] / 12 * (t + t.sum(axis=1, keepdims=True)))
    return f


def uniaxial_supports(mesh):
    """DOFs of a statically determinate support of the x = min face: u_x = 0 on the face, the corner at
    the origin fully held, u_z at (0, Ly, 0) and u_y at (0, 0, Lz): uniaxial stress stays exact."""
    x = mesh.points - mesh.points.min(axis=0)
    top = x.max(axis=0)
    face = np.flatnonzero(np.isclose(x[:, 0], 0))
    corner = lambda p: int(np.flatnonzero(np.all(np.isclose(x, p), axis=1))[0])  # noqa: E731
    o, yn, zn = corner([0, 0, 0]), corner([0, top[1], 0]), corner([0, 0, top[2]])
    return np.unique(np.concatenate([face * 3, [3 * o + 1, 3 * o + 2, 3 * yn + 2, 3 * zn + 1]]))


# -- Poisson's ratio: volumetric locking ----------------------------------------------------------------
NUS = [0.0, 0.3, 0.45, 0.49, 0.499, 0.4999]
LOCK_MESHES = [(8, 2, 2), (16, 4, 4), (32, 8, 8)]


def pure_bending(nu, div, E=1e3, kappa=1e-3, L=(4.0, 1.0, 1.0)):
    """Cantilever in pure bending: the exact St. Venant field held on x = 0, the exact end traction
    sigma_xx = E kappa z on x = L.  Returns (relative nodal error, residual)."""
    mesh = box_mesh(L, div)
    x, y, z = (mesh.points - [0.0, 0.5, 0.5]).T
    exact = np.stack([kappa * x * z, -nu * kappa * y * z, -kappa / 2 * (x ** 2 + nu * (z ** 2 - y ** 2))], 1)
    K = stiffness(mesh, {1: (E, nu)})
    f = end_face_loads(mesh, 0, L[0], lambda p: E * kappa * (p[:, 2] - 0.5))
    held = node_dofs(mesh.node_sets["min0"], 3)
    solver = LinearSolver(K, held)
    u, _ = solver.solve(f, prescribed=exact.ravel()[held])
    assert np.all(np.isfinite(u))
    err = np.linalg.norm(u - exact.ravel()) / np.linalg.norm(exact)
    return err, residual(K, u, f, solver.free)


def test_poisson_ratio_locking_is_measured():
    errs = np.array([[pure_bending(nu, div)[0] for nu in NUS] for div in LOCK_MESHES])
    res = max(pure_bending(nu, LOCK_MESHES[1])[1] for nu in NUS)
    assert res < 1e-10, "every solve is finite with a small residual, locked or not"
    fine = errs[-1]
    assert np.all(np.diff(fine) > 0), f"error grows with nu on a fixed mesh: {fine}"
    rate = errs[-2] / errs[-1]                              # error reduction from one refinement
    assert fine[0] < 0.08 and rate[0] > 2.5 and rate[1] > 2.5, "compressible: converges at about O(h^1.5)"
    assert rate[2] > 2.0 and fine[2] < 3 * fine[0], "nu = 0.45 converges, a little slower"
    assert rate[3] > 1.4, "nu = 0.49 still converges, slowly"
    assert fine[-1] > 0.9 and rate[-1] < 1.1, "nu = 0.4999 is locked: 90 % error and no convergence"
    for nu, e, r in zip(NUS, fine, rate):
        verdict = "trustworthy: converges" if r > 2.0 else ("locking: converges slowly" if r > 1.4 else
                                                            "locked: wrong, no convergence")
        record(f"nu = {nu} (cantilever, 32x8x8 tets)", verdict,
               f"error {e:.3f} vs exact bending field; x{r:.2f} smaller per refinement; residual < 1e-10")


def test_nearly_incompressible_material_is_flagged(caplog):
    mesh = box_mesh((1.0, 1.0, 1.0), (1, 1, 1))
    with caplog.at_level("WARNING", logger="cbc_ros.core.fem.assembly"):
        stiffness(mesh, {1: (1e3, 0.49)})
    assert not caplog.records
    with caplog.at_level("WARNING", logger="cbc_ros.core.fem.assembly"):
        stiffness(mesh, {1: (1e3, 0.499)})
    assert "lock" in caplog.text
    record("nu > 0.49", "warning logged", caplog.records[0].getMessage().split(":")[1].strip())


# -- Young's modulus and material contrast ---------------------------------------------------------------
def uniaxial_bar(mesh, materials, sigma=1.0):
    """Solve the bar under end traction sigma with the determinate support; returns (u, residual)."""
    K = stiffness(mesh, materials)
    L = mesh.points[:, 0].max()
    f = end_face_loads(mesh, 0, L, lambda p: np.full(len(p), sigma))
    solver = LinearSolver(K, uniaxial_supports(mesh))
    u, _ = solver.solve(f)
    return u.reshape(-1, 3), residual(K, u, f, solver.free)


@pytest.mark.parametrize("E", [1.0, 1e3, 1e6, 1e9])
def test_youngs_modulus_from_1_pa_to_1_gpa(E):
    mesh = box_mesh((2.0, 1.0, 1.0), (4, 2, 2), perturb=0.2, seed=3)
    nu, sigma = 0.3, 10.0
    u, res = uniaxial_bar(mesh, {1: (E, nu)}, sigma)
    exact = sigma / E * mesh.points * [1.0, -nu, -nu]
    err = np.abs(u - exact).max() / np.abs(exact).max()
    assert err < 1e-11 and res < 1e-12
    u1, _ = uniaxial_bar(mesh, {1: (1.0, nu)}, sigma)
    scaling = np.abs(u * E - u1).max() / np.abs(u1).max()
    assert scaling < 1e-12, "displacement scales exactly as 1/E"
    record(f"E = {E:g} Pa (uniaxial bar)", "accurate", f"error {err:.1e}; E u constant to {scaling:.1e}")


@pytest.mark.parametrize("contrast", [1e3, 1e6, 1e-6])
def test_material_contrast_in_one_mesh(contrast):
    mesh = box_mesh((2.0, 1.0, 1.0), (8, 2, 2))
    centroid = mesh.points[mesh.cells].mean(axis=1)
    mesh.labels = np.where(centroid[:, 0] < 1.0, 1, 2)
    E1, sigma = 1e3, 1.0
    u, res = uniaxial_bar(mesh, {1: (E1, 0.0), 2: (E1 * contrast, 0.0)}, sigma)
    tip = u[np.isclose(mesh.points[:, 0], 2.0), 0]
    exact = sigma * (1.0 / E1 + 1.0 / (E1 * contrast))          # series springs, unit area and lengths
    err = np.abs(tip / exact - 1).max()
    assert err < 1e-12 * max(contrast, 1 / contrast) + 1e-12 and res < 1e-12
    record(f"contrast E2/E1 = {contrast:g} (two-layer bar)", "accurate", f"tip error {err:.1e} vs series springs")


@pytest.mark.parametrize("contrast, nu", [(1e6, 0.0), (1e-6, 0.0), (1.0, 0.4999)])
def test_precomputed_response_matrix_at_the_extremes(contrast, nu):
    """RoiSolver's dense response matrix (an explicit inverse, built by default for small ROIs) against
    its sparse solve and, for nu = 0, against series springs (a clamped end does not matter then)."""
    mesh = box_mesh((2.0, 1.0, 1.0), (8, 2, 2))
    centroid = mesh.points[mesh.cells].mean(axis=1)
    mesh.labels = np.where(centroid[:, 0] < 1.0, 1, 2)
    E1, sigma = 1e3, 1.0
    roi = RoiModel(mesh, {1: (E1, nu), 2: (E1 * contrast, nu)}, np.flatnonzero(mesh.points[:, 0] == 0.0), [])
    F = end_face_loads(mesh, 0, 2.0, lambda p: np.full(len(p), sigma)).reshape(-1, 3)
    dense, sparse = RoiSolver(roi), RoiSolver(roi, precompute_bytes=0)
    assert dense.response is not None and sparse.response is None
    u, v = dense.solve(forces=F), sparse.solve(forces=F)
    diff = np.abs(u - v).max() / np.abs(v).max()
    free = np.setdiff1d(np.arange(mesh.n_dofs), node_dofs(roi.fixed, 3))
    res = residual(roi.K, u.ravel(), F.ravel(), free)
    cond = max(contrast, 1 / contrast) * (1e4 if nu > 0.49 else 1.0)    # rough growth of kappa(K)
    assert diff < 1e-12 * cond + 1e-12 and res < 1e-12 * cond + 1e-13
    detail = f"vs sparse solve {diff:.1e}, residual {res:.1e}"
    if nu == 0.0:
        tip = u[np.isclose(mesh.points[:, 0], 2.0), 0]
        err = np.abs(tip / (sigma * (1.0 / E1 + 1.0 / (E1 * contrast))) - 1).max()
        assert err < 1e-12 * cond + 1e-12
        detail += f", tip error {err:.1e} vs series springs"
    record(f"precomputed ROI response, contrast {contrast:g}, nu = {nu:g}", "accurate", detail)


# -- load magnitude: exact linearity ------------------------------------------------------------------------
def test_prescribed_loads_from_1e9_to_0p1_m_scale_exactly():
    E, nu, L = 5e3, 0.3, 2.0
    bar = box_mesh((L, 1.0, 1.0), (4, 2, 2), perturb=0.2, seed=4)
    K = stiffness(bar, {1: (E, nu)})
    sup = uniaxial_supports(bar)
    end = node_dofs(np.flatnonzero(np.isclose(bar.points[:, 0], L)), 3, [0])
    solver = LinearSolver(K, np.union1d(sup, end))
    beam = box_mesh((1.0, 0.2, 0.2), (10, 2, 2), perturb=0.2, seed=5)  # a bending field, not a patch
    Kb = stiffness(beam, {1: (E, nu)})
    tip = int(np.flatnonzero(np.all(np.isclose(beam.points, [1.0, 0.2, 0.2]), axis=1))[0])
    beam_solver = LinearSolver(Kb, node_dofs(beam.node_sets["min0"], 3))
    ref = beam_solver.solve(extra_dofs=[3 * tip + 2], extra_values=[1.0])[0]
    worst = 0.0
    for s in [1e-9, 1e-6, 1e-3, 1e-1]:
        g = np.zeros(solver.fixed.size)
        g[np.isin(solver.fixed, end)] = s
        u, r = solver.solve(prescribed=g)
        exact = s / L * bar.points * [1.0, -nu, -nu]
        err = np.abs(u.reshape(-1, 3) - exact).max() / np.abs(exact).max()
        force = r[end].sum() / (E * 1.0 * s / L)                 # reaction against E A s / L
        ub = beam_solver.solve(extra_dofs=[3 * tip + 2], extra_values=[s])[0]
        lin = np.abs(ub / s - ref).max() / np.abs(ref).max()
        assert err < 1e-12 and abs(force - 1) < 1e-12 and lin < 1e-13
        assert residual(K, u, 0 * u, solver.free) < 1e-12
        worst = max(worst, err, abs(force - 1), lin)
    record("prescribed load 1e-9 .. 0.1 m", "accurate", f"worst of patch error, reaction, u/s deviation: {worst:.1e}")


# -- units and position -------------------------------------------------------------------------------------
def test_mm_and_m_coordinates_give_the_same_strains(tmp_path):
    import meshio

    m = box_mesh((40.0, 10.0, 10.0), (8, 2, 2), perturb=0.2, seed=6)      # numbers in mm
    path = tmp_path / "beam_mm.vtu"
    held = np.isin(np.arange(m.n_nodes), m.node_sets["min0"]).astype(np.int32)
    meshio.write(str(path), meshio.Mesh(m.points, [("tetra", m.cells)], point_data={"min0": held}))
    metres = load_mesh(str(path), scale=1e-3)
    assert np.allclose(metres.points, m.points * 1e-3, rtol=0, atol=1e-17)
    E, nu, s_m = 2e4, 0.4, 1e-3                            # Pa; tip displacement in m
    tip = int(np.flatnonzero(np.all(np.isclose(m.points, [40.0, 10.0, 10.0]), axis=1))[0])
    out = {}
    for name, mesh, modulus, s in (("m", metres, E, s_m), ("mm", m, E * 1e-6, s_m * 1e3)):  # mm: N/mm^2
        K = stiffness(mesh, {1: (modulus, nu)})
        solver = LinearSolver(K, node_dofs(mesh.node_sets["min0"], 3))
        u, r = solver.solve(extra_dofs=[3 * tip + 2, 3 * tip], extra_values=[s, 0.0])
        assert residual(K, u, r, np.arange(K.shape[0])) < 1e-12
        out[name] = (u, r)
    du = np.abs(out["mm"][0] * 1e-3 - out["m"][0]).max() / np.abs(out["m"][0]).max()
    dr = np.abs(out["mm"][1] - out["m"][1]).max() / np.abs(out["m"][1]).max()
    assert du < 1e-12 and dr < 1e-10, "u in mm = 1e3 u in m (equal strains); forces in N agree"
    record("coordinates in mm (load_mesh scale=1e-3) vs m", "accurate",
           f"displacements agree to {du:.1e}, reactions (N) to {dr:.1e}")


def test_far_from_origin_matches_the_origin():
    base = box_mesh((1.0, 0.25, 0.25), (8, 2, 2), perturb=0.2, seed=7)
    tip = int(np.flatnonzero(np.all(np.isclose(base.points, [1.0, 0.25, 0.25]), axis=1))[0])
    held = node_dofs(base.node_sets["min0"], 3)
    results = {}
    for offset in (0.0, 1e3):
        mesh = Mesh(base.points + offset, base.cells, None, base.node_sets)
        validate_mesh(mesh)
        K = stiffness(mesh, {1: (1e4, 0.3)})
        solver = LinearSolver(K, held)
        u, r = solver.solve(extra_dofs=[3 * tip + 2], extra_values=[1e-2])
        assert residual(K, u, r, np.arange(K.shape[0])) < 1e-11
        results[offset] = (u, K)
    (u0, K0), (u1, _) = results[0.0], results[1e3]
    # Coordinates 1e3 carry an absolute round-off of eps 1e3; relative to the smallest edge (h) that perturbs
    # K by about eps 1e3 / h, and the solution by at most cond(K_ff) times that.
    free = np.setdiff1d(np.arange(K0.shape[0]), held)
    cond = np.linalg.cond(K0[free][:, free].toarray())
    h = 0.125 * 0.8
    bound = cond * EPS * 1e3 / h
    err = np.abs(u1 - u0).max() / np.abs(u0).max()
    assert err < bound
    record("offset 1e3 m from the origin", "accurate",
           f"differs from the origin by {err:.1e} (bound cond * eps * 1e3 / h = {bound:.1e})")


# -- slivers and degenerate elements -------------------------------------------------------------------------
def flattened(t):
    """A perturbed 3 x 3 x 3 box mesh with one interior node moved to height fraction t above the opposite
    face of one of its tetrahedra; returns (mesh, element index)."""
    m = box_mesh((1.0, 1.0, 1.0), (3, 3, 3), perturb=0.1, seed=1)
    c = np.setdiff1d(np.arange(m.n_nodes), m.boundary_nodes())[0]
    for e in np.flatnonzero((m.cells == c).any(axis=1)):
        g = m.points[m.cells[e][m.cells[e] != c]].mean(axis=0)
        p = m.points.copy()
        p[c] = g + t * (m.points[c] - g)
        if np.all(np.delete(signed_volumes(p, m.cells), e) > 1e-6):
            return Mesh(p, m.cells, None, m.node_sets), int(e)
    raise AssertionError("no element can be flattened without inverting another")


@pytest.mark.parametrize("t", [1e-3, 1e-6, 1e-9])
def test_valid_sliver_passes_the_patch_test(t):
    mesh, e = flattened(t)
    validate_mesh(mesh)
    vol = signed_volumes(mesh.points, mesh.cells)
    K = stiffness(mesh, {1: (1e3, 0.3)})
    A = np.array([[1e-3, 2e-3, 0.0], [0.0, -1e-3, 5e-4], [3e-4, 0.0, 2e-3]])
    exact = mesh.points @ A.T + [1e-4, 0.0, -2e-4]
    held = node_dofs(mesh.boundary_nodes(), 3)
    solver = LinearSolver(K, held)
    u, r = solver.solve(prescribed=exact.ravel()[held])
    err = np.abs(u - exact.ravel()).max() / np.abs(exact).max()
    # The sliver's stiffness grows as 1 / its volume: round-off is amplified by about v_max / v_sliver.
    bound = 10 * EPS * vol.max() / vol[e]
    assert err < bound and residual(K, u, r, np.arange(K.shape[0])) < 1e-12
    record(f"sliver, volume {vol[e] / vol.max():.0e} of the largest", "accurate",
           f"patch-test error {err:.1e} (bound 10 eps v_max/v_sliver = {bound:.0e})")


@pytest.mark.parametrize("t", [1e-13, 0.0])
def test_degenerate_element_raises_mesh_error_naming_it(t):
    mesh, e = flattened(t)
    for call in (validate_mesh, lambda m: stiffness(m, {1: (1e3, 0.3)}),
                 lambda m: RoiModel(m, {1: (1e3, 0.3)}, m.node_sets["min2"], [])):
        with pytest.raises(MeshError, match=rf"element {e} is (degenerate|inverted)") as info:
            call(mesh)
    record(f"degenerate element (height fraction {t:g})", "MeshError", str(info.value))


# -- singular observation sets for the estimators ----------------------------------------------------------
G = np.array([[0.01, -0.02]])                              # probe displacement (m)
D0 = float(np.linalg.norm(G))


def make_scene(top: bool) -> Scene:
    """8 x 8 perturbed unit square, bottom fixed, two materials; ROI x in (0.25, 0.75), either the full
    height (stands on the fixed bottom) or y > 0.375 (no fixed nodes: held only by its compliance)."""
    grid = box_mesh((1.0, 1.0), (8, 8))
    pert = box_mesh((1.0, 1.0), (8, 8), perturb=0.15, seed=2)
    c = grid.points[grid.cells].mean(axis=1)
    labels = np.where(c[:, 0] + 0.3 * c[:, 1] < 0.62, 1, 2)
    mesh = Mesh(pert.points, pert.cells, labels, pert.node_sets)
    roi = (c[:, 0] > 0.25) & (c[:, 0] < 0.75) & (c[:, 1] > (0.375 if top else 0.0))
    return Scene(mesh, {1: (3e3, 0.3), 2: (2.5e4, 0.45)}, pert.node_sets["min1"], roi)


SCENES = {}


def scene(top=False) -> Scene:
    if top not in SCENES:
        SCENES[top] = make_scene(top)
    return SCENES[top]


def top_nodes(sc):
    return np.flatnonzero(np.isclose(sc.roi.mesh.points[:, 1], 1.0))


def observe(sc, probe, g):
    """ROI displacement (n, 2) of the full model with ``probe`` (ROI nodes) prescribed to ``g``."""
    full = LinearSolver(sc.K_full, node_dofs(sc.fixed, 2))
    u, _ = full.solve(extra_dofs=node_dofs(sc.sub.node_map[probe], 2), extra_values=np.ravel(g))
    return u.reshape(-1, 2)[sc.sub.node_map]


def checked_solve(roi, compliance, probe, g):
    """Build the ROI solver, palpate, and check: finite, and (K + C) u = 0 away from the probe and fixed
    nodes (normwise backward error).  Returns u (n, 2)."""
    solver = RoiSolver(roi, compliance)
    u = solver.solve(nodes=probe, values=g)
    assert np.all(np.isfinite(u))
    r = solver.reactions(u)
    free = np.setdiff1d(np.arange(roi.mesh.n_nodes), np.union1d(probe, roi.fixed))
    back = np.abs(r[free]).max() / (abs(solver.A).sum(axis=1).max() * np.abs(u).max())
    assert back < 1e-12, f"ROI residual {back:.1e}"
    return u


def check_estimate(c: Compliance):
    """Finite and PSD (to round-off) blocks on the interface."""
    assert np.all(np.isfinite(c.blocks))
    assert c.min_eigenvalue() >= -1e-12 * max(np.abs(c.blocks).max(), 1e-300)


# Error bars relative to a free interface: (node-wise estimators, the padding model).  Node-wise springs
# have a parameter per interface DOF and fit one observation almost exactly; the dozen padding moduli
# cannot follow this small scene's two-material exterior as closely (measured: 0.32 and 0.49 of free),
# which is the price of a model that transfers to unobserved probes (docs/results.md, "Choosing an estimator").
FIT_BAR = (0.1, 0.5)
HELD_OUT_BAR = (0.3, 0.6)


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_single_observation(name):
    sc = scene()
    probe = top_nodes(sc)[[2]]
    u = observe(sc, probe, G)
    est = make_estimator(name, sc.roi)
    est.update(u, probe)
    c = est.estimate()
    check_estimate(c)
    err = delta(checked_solve(sc.roi, c, probe, G), u, D0)
    free = delta(checked_solve(sc.roi, None, probe, G), u, D0)
    assert err < FIT_BAR[name.startswith("oe_padding")] * free, "one observation already beats a free interface on it"
    record(f"{name}: a single observation", "PSD, solves",
           f"delta {100 * err:.2f} % on it (free interface {100 * free:.1f} %); "
           f"{len(c.meta['rank_deficient_nodes'])} rank-deficient nodes reported")


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_collinear_observations(name):
    sc = scene()
    probe = top_nodes(sc)[[2]]
    u = observe(sc, probe, G)
    one, many = make_estimator(name, sc.roi), make_estimator(name, sc.roi)
    one.update(u, probe)
    for s in (0.5, 1.0, -2.0):                           # the same field scaled: rank one per node
        many.update(s * u, probe)
    c1, c = one.estimate(), many.estimate()
    check_estimate(c)
    if name.endswith("block"):
        moved = sc.roi.interface[np.abs(u[sc.roi.interface]).max(axis=1) > 0]
        assert set(moved.tolist()) <= set(c.meta["rank_deficient_nodes"])
    diff = np.abs(c.blocks - c1.blocks).max() / np.abs(c1.blocks).max()
    err = delta(checked_solve(sc.roi, c, probe, G), u, D0)
    err1 = delta(checked_solve(sc.roi, c1, probe, G), u, D0)
    if name.startswith("paper"):
        assert diff < 1e-10, "scaled copies carry no new information: same minimum-norm estimate"
    else:
        assert err < 1.5 * err1 + 1e-4, "the normalised output-error objective is unchanged by scaled copies"
    record(f"{name}: collinear observations", "PSD, solves",
           f"delta {100 * err:.2f} % (single: {100 * err1:.2f} %); blocks differ by {diff:.1e}; "
           f"{len(c.meta['rank_deficient_nodes'])} rank-deficient nodes")


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_zero_displacement_at_interface_nodes(name):
    sc = scene()
    probe = top_nodes(sc)[[2]]
    u = observe(sc, probe, G)
    blind = u.copy()
    blind[sc.roi.interface] = 0.0
    est, ref = make_estimator(name, sc.roi), make_estimator(name, sc.roi)
    est.update(u, probe)
    ref.update(u, probe)
    est.update(blind, probe)
    c = est.estimate()
    check_estimate(c)
    err = delta(checked_solve(sc.roi, c, probe, G), u, D0)
    if name.startswith("paper"):                         # u_i = 0 adds nothing to M_i and Q_i
        assert np.allclose(c.blocks, ref.estimate().blocks, rtol=1e-12, atol=0)
    only = make_estimator(name, sc.roi)
    only.update(blind, probe)
    c0 = only.estimate()
    check_estimate(c0)
    err0 = delta(checked_solve(sc.roi, c0, probe, G), u, D0)
    if name.startswith("paper"):
        assert np.all(c0.blocks == 0) and set(c0.meta["rank_deficient_nodes"]) == set(sc.roi.interface.tolist())
    kdiag = np.median(sc.roi.K.diagonal())
    alone = "exactly 0 (every node rank-deficient)" if not c0.blocks.any() else \
        f"springs up to {np.abs(c0.blocks).max() / kdiag:.1f} x median diag(K) (zero motion read as stiff support)"
    record(f"{name}: zero displacement at the interface", "PSD, solves",
           f"with a real observation: delta {100 * err:.2f} %; that observation alone: {alone}, "
           f"delta {100 * err0:.1f} %")


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_every_node_manipulated_is_rejected(name):
    sc = scene()
    probe = top_nodes(sc)[[2]]
    u = observe(sc, probe, G)
    est = make_estimator(name, sc.roi)
    est.update(u, probe)
    before, n_obs = est.estimate().blocks, est.n_observations
    with pytest.raises(ObservationError, match="every node is manipulated") as info:
        est.update(u, np.arange(sc.roi.mesh.n_nodes))
    assert est.n_observations == n_obs and np.array_equal(est.estimate().blocks, before), "state unchanged"
    record(f"{name}: every node manipulated", "ObservationError", f"{info.value}; estimate unchanged")


SNRS = [np.inf, 100.0, 10.0, 1.0]


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_noise_down_to_snr_1(name):
    sc = scene()
    tops = top_nodes(sc)
    rng = np.random.default_rng(11)
    train = [(tops[[i]], s * np.array([[a, b]])) for i in (1, 3) for (a, b), s in
             (((0.0, -1.0), 0.02), ((1.0, 0.0), 0.01))]
    fields = [(p, g, observe(sc, p, g)) for p, g in train]
    query = (tops[[2]], np.array([[0.005, -0.015]]))     # between the training probes
    truth = observe(sc, *query)
    errs = []
    for snr in SNRS:
        est = make_estimator(name, sc.roi)
        for p, g, u in fields:
            free = np.setdiff1d(np.arange(len(u)), p)
            noisy = u.copy()
            sigma = np.sqrt(np.mean(u[free] ** 2)) / snr
            noisy[free] += sigma * rng.standard_normal(noisy[free].shape)
            est.update(noisy, p)
        c = est.estimate()
        check_estimate(c)
        errs.append(delta(checked_solve(sc.roi, c, *query), truth, np.linalg.norm(query[1])))
    free = delta(checked_solve(sc.roi, None, *query), truth, np.linalg.norm(query[1]))
    assert errs[0] < HELD_OUT_BAR[name.startswith("oe_padding")] * free, \
        "noise-free: the estimate beats a free interface on a held-out probe"
    record(f"{name}: noise, SNR inf / 100 / 10 / 1", "PSD, solves",
           "held-out delta " + " / ".join(f"{100 * e:.1f}" for e in errs) + f" % (free interface {100 * free:.1f} %)")


# -- an ROI held only by its compliance, and one with a zero estimate ---------------------------------------
def test_roi_held_only_by_its_compliance():
    sc = scene(top=True)
    assert sc.roi.fixed.size == 0
    probe = top_nodes(sc)[[2]]
    truth = observe(sc, probe, G)
    u = checked_solve(sc.roi, exact_compliance_matrix(sc), probe, G)
    err = np.abs(u - truth).max() / np.abs(truth).max()
    assert err < 1e-10, "exact condensation reproduces the full model"
    record("ROI with no fixed nodes, exact compliance", "accurate", f"max error {err:.1e} vs the full model")
    for name in ("oe_diag", DEFAULT):
        est = make_estimator(name, sc.roi)
        for i in (1, 3):
            p = top_nodes(sc)[[i]]
            est.update(observe(sc, p, G), p)
        c = est.estimate()
        check_estimate(c)
        d = delta(checked_solve(sc.roi, c, probe, G), truth, D0)
        record(f"ROI with no fixed nodes, {name} estimate (2 probes)", "solves",
               f"held-out delta {100 * d:.1f} %; residual < 1e-12")


def test_roi_with_zero_estimate_is_a_clear_error():
    sc = scene(top=True)
    probe = top_nodes(sc)[[2]]
    est = make_estimator("paper_diag", sc.roi)
    est.update(np.zeros((sc.roi.mesh.n_nodes, 2)), probe)     # nothing moved: the estimate is zero
    c = est.estimate()
    assert not c.blocks.any()
    for comp in (c, Compliance(sc.roi.interface, np.zeros((sc.roi.interface.size, 2, 2)), "diag")):
        with pytest.raises(SolveError, match="not held") as info:
            RoiSolver(sc.roi, comp)
    record("ROI with no fixed nodes, zero estimate", "SolveError", str(info.value))
