"""The ROI solver under compliance and conventional boundary conditions, checked against dense
constrained solves (KKT systems) built here with numpy, and the paper's error measure by hand."""
import numpy as np
import pytest

from cbc_ros.core.cbc.compliance import Compliance
from cbc_ros.core.cbc.condensation import exact_compliance_matrix
from cbc_ros.core.cbc.roi import RoiSolver, delta
from cbc_ros.core.fem.mesh import Mesh, rigid_modes
from cbc_ros.core.linalg.solve import SolveError
from cbc_ros.core.scene.model import RoiModel
from test_cbc_helpers import MATS, rel_err, scene, spring_roi, spring_scale, top_nodes

CASES = [(2, "top"), (2, "bottom"), (3, "top"), (3, "bottom")]
IDS = ["2d-floating", "2d-column", "3d-floating", "3d-column"]


def kkt_solve(A, constraints, f, g):
    """Dense reference: minimise u^T A u / 2 - f^T u subject to G u = g (rows of ``constraints``)."""
    G = np.asarray(constraints, float)
    m = G.shape[0]
    KKT = np.block([[A, G.T], [G, np.zeros((m, m))]])
    sol = np.linalg.solve(KKT, np.concatenate([f, g]))
    return sol[:A.shape[0]]


def unit_rows(dofs, ndof):
    rows = np.zeros((len(dofs), ndof))
    rows[np.arange(len(dofs)), dofs] = 1.0
    return rows


def node_rows(nodes, normals, d, ndof):
    rows = np.zeros((len(nodes), ndof))
    for r, (i, nv) in enumerate(zip(nodes, normals)):
        rows[r, i * d:(i + 1) * d] = nv
    return rows


def setting(case):
    """The ROI of a scene and its exact compliance (sparse, all ROI DOFs)."""
    sc = scene(*case)
    return sc.roi, exact_compliance_matrix(sc)


def loads(roi, rng, q=2):
    F = rng.standard_normal((q, roi.mesh.n_nodes, roi.dim))
    F[:, roi.fixed] = 0.0
    return F


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_zero_displacement_node_set_matches_constrained_solve(case):
    roi, C = setting(case)
    d, n = roi.dim, roi.mesh.n_nodes
    rng = np.random.default_rng(0)
    held = roi.classes["interface"][::3]
    probe = roi.classes["surface"][:1]
    S = RoiSolver(roi, C, fixed=[held])
    F = loads(roi, rng)
    g = 1e-3 * rng.standard_normal((1, d))
    u = S.solve(forces=F[0], nodes=probe, values=g)
    assert np.all(u[held] == 0.0) and np.all(u[roi.fixed] == 0.0)
    A = (roi.K + C).toarray()
    dofs = lambda nodes: (np.asarray(nodes)[:, None] * d + np.arange(d)).ravel()
    G = unit_rows(np.concatenate([dofs(roi.fixed), dofs(held), dofs(probe)]), n * d)
    ref = kkt_solve(A, G, F[0].ravel(), np.concatenate([np.zeros((roi.fixed.size + held.size) * d), g.ravel()]))
    assert rel_err(u.ravel(), ref) <= 1e-10


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_zero_normal_displacement_along_an_axis(case):
    roi, C = setting(case)
    d, n = roi.dim, roi.mesh.n_nodes
    rng = np.random.default_rng(1)
    sides = roi.classes["interface"]
    axis = 0
    S = RoiSolver(roi, C, normal=[(sides, axis)])
    F = loads(roi, rng)
    u = S.solve(forces=F)
    assert np.all(u[:, sides, axis] == 0.0)
    assert np.abs(u[:, sides, 1:]).max() > 1e-3 * np.abs(u).max()       # the tangential motion is free
    A = (roi.K + C).toarray()
    G = unit_rows(np.concatenate([(roi.fixed[:, None] * d + np.arange(d)).ravel(), sides * d + axis]), n * d)
    for k in range(len(F)):
        ref = kkt_solve(A, G, F[k].ravel(), np.zeros(G.shape[0]))
        assert rel_err(u[k].ravel(), ref) <= 1e-10


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_zero_normal_displacement_with_per_node_normals(case):
    roi, C = setting(case)
    d, n = roi.dim, roi.mesh.n_nodes
    rng = np.random.default_rng(2)
    nodes = roi.classes["interface"][1::2]
    normals = rng.standard_normal((nodes.size, d))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    sets = [(nodes, normals)]
    rows = [node_rows(nodes, normals, d, n * d)]
    if d == 3:                                       # one node on two planes: it may only slide along a line
        extra = rng.standard_normal(3)
        sets.append((nodes[:1], extra / np.linalg.norm(extra)))
        rows.append(node_rows(nodes[:1], [extra / np.linalg.norm(extra)], d, n * d))
    S = RoiSolver(roi, C, normal=sets)
    F = loads(roi, rng, q=1)[0]
    probe = roi.classes["surface"][-1:]
    g = 1e-3 * rng.standard_normal((1, d))
    u = S.solve(forces=F, nodes=probe, values=g)
    scale = np.abs(u).max()
    assert np.abs(np.einsum("na,na->n", u[nodes], normals)).max() <= 1e-13 * scale
    for r in rows:
        assert np.abs(r @ u.ravel()).max() <= 1e-13 * scale
    A = (roi.K + C).toarray()
    fixed_rows = unit_rows((roi.fixed[:, None] * d + np.arange(d)).ravel(), n * d)
    probe_rows = unit_rows((probe[:, None] * d + np.arange(d)).ravel(), n * d)
    G = np.vstack([fixed_rows, *rows, probe_rows])
    gv = np.concatenate([np.zeros(G.shape[0] - d), g.ravel()])
    ref = kkt_solve(A, G, F.ravel(), gv).reshape(n, d)
    assert rel_err(u, ref) <= 1e-10
    tangential = u[nodes] - np.einsum("na,na->n", u[nodes], normals)[:, None] * normals
    assert np.abs(tangential).max() > 1e-3 * scale


def test_floating_roi_is_held_by_interface_springs_alone():
    roi, truth, solver, rng = spring_roi(3, "top", "diag")
    assert roi.fixed.size == 0
    F = loads(roi, rng, q=1)[0]
    u = solver.solve(forces=F)
    A = (roi.K + truth.matrix(roi.mesh.n_nodes)).toarray()
    assert rel_err(u.ravel(), np.linalg.solve(A, F.ravel())) <= 1e-10
    # equilibrium: the springs carry the whole load, sum of spring forces = sum of applied forces
    spring_forces = -(truth.matrix(roi.mesh.n_nodes) @ u.ravel()).reshape(u.shape)
    assert rel_err(spring_forces.sum(axis=0), -F.sum(axis=0)) <= 1e-9


@pytest.mark.parametrize("dim", [2, 3])
def test_unheld_roi_raises_a_clear_solve_error(dim):
    sc = scene(dim, "top")
    roi = sc.roi
    iface = roi.interface
    candidates = {
        "none": None,
        "zero springs": Compliance(iface, np.zeros((iface.size, dim, dim))),
        "one node": Compliance(iface[:1], np.eye(dim)[None] * 1e5),       # a pivot: rotations stay free
        "x only": Compliance(iface, np.einsum("n,ab->nab", np.full(iface.size, 1e5),
                                              np.diag([1.0] + [0.0] * (dim - 1)))),
    }
    for comp in candidates.values():
        with pytest.raises(SolveError, match="held|singular"):
            RoiSolver(roi, comp)
    bottom = np.flatnonzero(np.isclose(roi.mesh.points[:, -1], roi.mesh.points[:, -1].min()))
    with pytest.raises(SolveError, match="held|singular"):
        RoiSolver(roi, None, normal=[(bottom, dim - 1)])                   # it can still slide sideways


@pytest.mark.parametrize("size", [1.0, 1e-2, 1e-3])
def test_held_check_does_not_depend_on_the_rois_size(size):
    """Weak springs (1e-6 of the nodal stiffness) hold a 1 m, 1 cm or 1 mm ROI alike; a pivot holds none."""
    base = scene(3, "top").roi
    mesh = Mesh(base.mesh.points * size, base.mesh.cells, base.mesh.labels, base.mesh.node_sets)
    roi = RoiModel(mesh, MATS, base.fixed, base.interface)
    k = 1e-6 * spring_scale(roi)
    weak = Compliance(roi.interface, np.repeat(k * np.eye(3)[None], roi.interface.size, axis=0))
    probe = top_nodes(roi)[:1]
    u = RoiSolver(roi, weak).solve(nodes=probe, values=np.full((1, 3), 1e-3 * size))
    A = (roi.K + weak.matrix(roi.mesh.n_nodes)).toarray()
    free = np.setdiff1d(np.arange(roi.mesh.n_dofs), probe[0] * 3 + np.arange(3))
    rhs = -A[np.ix_(free, probe[0] * 3 + np.arange(3))] @ np.full(3, 1e-3 * size)
    assert rel_err(u.ravel()[free], np.linalg.solve(A[np.ix_(free, free)], rhs)) <= 1e-6
    pivot = Compliance(roi.interface[:1], 1e3 * k * np.eye(3)[None])
    with pytest.raises(SolveError, match="held|singular"):
        RoiSolver(roi, pivot)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_batched_queries_and_superposition(case):
    roi, C = setting(case)
    d = roi.dim
    rng = np.random.default_rng(3)
    S = RoiSolver(roi, C)
    F = loads(roi, rng, q=3)
    nodes = top_nodes(roi)[[0, 2]]
    V = 1e-3 * rng.standard_normal((3, 2, d))
    both = S.solve(forces=F, nodes=nodes, values=V)
    for k in range(3):
        single = S.solve(forces=F[k], nodes=nodes, values=V[k])
        assert rel_err(both[k], single) <= 1e-12
        # linearity: a load and a palpation superpose
        parts = S.solve(forces=F[k], nodes=nodes, values=np.zeros((2, d))) + S.solve(nodes=nodes, values=V[k])
        assert rel_err(single, parts) <= 1e-10
    # one palpation with several loads, and several palpations with one load
    many_loads = S.solve(forces=F, nodes=nodes, values=V[0])
    assert rel_err(many_loads[1], S.solve(forces=F[1], nodes=nodes, values=V[0])) <= 1e-12
    many_moves = S.solve(forces=F[0], nodes=nodes, values=V)
    assert rel_err(many_moves[2], S.solve(forces=F[0], nodes=nodes, values=V[2])) <= 1e-12
    with pytest.raises(ValueError, match="values"):
        S.solve(nodes=nodes, values=np.zeros((4, d)))       # values for 4 nodes, 2 nodes given
    with pytest.raises(ValueError, match="forces"):
        S.solve(forces=np.zeros((2 * roi.mesh.n_nodes, d)))
    if roi.fixed.size:
        with pytest.raises(ValueError, match="held"):
            S.solve(nodes=roi.fixed[:1], values=np.zeros((1, d)))


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_reactions_vanish_away_from_the_probe(case):
    roi, C = setting(case)
    S = RoiSolver(roi, C)
    probe = top_nodes(roi)[[1]]
    u = S.solve(nodes=probe, values=np.full((1, roi.dim), 1e-3))
    r = S.reactions(u)
    held = np.concatenate([probe, roi.fixed])
    free = np.setdiff1d(np.arange(roi.mesh.n_nodes), held)
    assert np.abs(r[free]).max() <= 1e-10 * np.abs(r[probe]).max()
    # the ROI's internal forces sum to zero (K annihilates translations), so with no fixed nodes the
    # exterior's spring forces alone balance the probe
    internal = (roi.K @ u.ravel()).reshape(u.shape)
    assert np.abs(internal.sum(axis=0)).max() <= 1e-12 * np.abs(internal).max()
    if roi.fixed.size == 0:
        spring = -(C @ u.ravel()).reshape(u.shape)
        assert rel_err(spring.sum(axis=0), -r[probe].sum(axis=0)) <= 1e-9


@pytest.mark.parametrize("dim", [2, 3])
def test_rigid_modes_span_the_null_space_of_the_free_stiffness(dim):
    roi = scene(dim, "top").roi
    R = rigid_modes(roi.mesh.points)
    assert R.shape == (roi.mesh.n_dofs, 3 if dim == 2 else 6)
    assert np.linalg.matrix_rank(R) == R.shape[1]
    KR = roi.K @ R
    assert np.abs(KR).max() <= 1e-12 * abs(roi.K).max() * np.abs(R).max()


def test_delta_is_the_papers_mean_euclidean_error_over_d0():
    rng = np.random.default_rng(4)
    for shape in ((30, 2), (64, 3)):
        u, dd = rng.standard_normal(shape), rng.standard_normal(shape)
        d0 = 0.48e-3
        N = shape[0]
        by_hand = sum(np.sqrt(sum((u[i, a] - dd[i, a]) ** 2 for a in range(shape[1]))) for i in range(N)) / (N * d0)
        assert delta(u, dd, d0) == pytest.approx(by_hand, rel=1e-13)
    assert delta(u, u, 1.0) == 0.0


def test_bad_boundary_conditions_and_compliance_are_rejected_by_name():
    sc = scene(2, "bottom")
    roi, C = sc.roi, exact_compliance_matrix(sc)
    n, iface = roi.mesh.n_nodes, roi.interface
    eye = np.repeat(np.eye(2)[None], iface.size, axis=0)
    bad = [
        (dict(fixed=[np.array([n])]), f"fixed nodes must be integers in \\[0, {n}\\)"),
        (dict(fixed=[np.array([-1])]), "fixed nodes"),
        (dict(normal=[(np.array([n + 3]), 0)]), "normal nodes"),
        (dict(normal=[(iface[:2], 2)]), "normal axis"),
        (dict(normal=[(iface[:2], 0.5)]), "normal axis"),
        (dict(normal=[(iface[:2], np.zeros(2))]), f"normal of node {iface[0]} is zero"),
        (dict(normal=[(iface[:2], np.array([[1.0, 0.0], [np.nan, 1.0]]))]), f"normal of node {iface[1]}"),
        (dict(normal=[(iface[:2], np.ones((3, 2)))]), "normals must have shape"),
        (dict(compliance=Compliance(np.array([n]), np.eye(2)[None])), "outside the ROI"),
        (dict(compliance=Compliance(iface, np.repeat(np.eye(3)[None], iface.size, axis=0))), "3D blocks"),
        (dict(compliance=C[:-2, :-2]), "compliance matrix must be"),
    ]
    for kw, pattern in bad:
        kw.setdefault("compliance", C)
        with pytest.raises(ValueError, match=pattern):
            RoiSolver(roi, **kw)
    with pytest.raises(ValueError, match="not symmetric"):
        Compliance(iface, eye + np.array([[0.0, 1.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="distinct"):
        Compliance(np.r_[iface[:2], iface[:1]], eye[:3])
    with pytest.raises(ValueError, match="model"):
        Compliance(iface, eye, "full")
