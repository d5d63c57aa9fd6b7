"""Load cases of one query (core.cbc.cases): cases of different sizes, on and off the loadable set, answered
as full fields or contact-only equal the solver's answer case by case (1e-9 relative), in query order, with
each case counted once on its path."""
import numpy as np
import pytest

from cbc_ros.core.cbc.cases import LoadCases, answer, groups
from cbc_ros.core.cbc.responses import Responses
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.scene.config import conventional_boundary
from test_cbc_helpers import scene

EXACT = 1e-9


@pytest.fixture(scope="module")
def model():
    roi = scene(3, "top").roi
    solver = RoiSolver(roi, **conventional_boundary(roi, "bottom"), precompute_bytes=0)
    inner = set(roi.classes["interior"].tolist())
    loadable = np.array(sorted(i for i in solver.node_cols if i not in inner))      # the free boundary nodes
    return roi, solver, loadable


def mixed(roi, skin, kind, rng):
    """Four cases: 1 loadable point, 2, 1 interior point (off the set), 2 again."""
    inner = roi.classes["interior"]
    node = np.array([skin[0], skin[3], skin[5], inner[0], skin[7], skin[2]])
    case = np.array([0, 1, 1, 2, 3, 3])
    scale = 0.02 if kind == "force" else 2e-4
    return LoadCases(kind, node, rng.normal(scale=scale, size=(6, roi.dim)), case, 4)


def reference(solver, cases, c):
    at = cases.case == c
    nodes, vals = cases.node[at], cases.values[at]
    if cases.kind == "force":
        F = np.zeros((solver.roi.mesh.n_nodes, solver.roi.dim))
        np.add.at(F, nodes, vals)
        return solver.solve(forces=F), nodes, None
    u = solver.solve(nodes=nodes, values=vals)
    return u, nodes, solver.reactions(u)[nodes]


def close(a, b):
    np.testing.assert_allclose(a, b, rtol=0, atol=EXACT * np.abs(b).max())


def test_groups_keep_query_order_per_size():
    parts = list(groups(np.array([1, 0, 1, 2, 2]), 3))
    assert [(s.tolist(), i.tolist()) for s, i in parts] == [([0], [[1]]), ([1, 2], [[0, 2], [3, 4]])]


@pytest.mark.parametrize("kind", ["force", "displacement"])
@pytest.mark.parametrize("with_columns", [True, False])
def test_mixed_cases_equal_the_solve_case_by_case(model, kind, with_columns):
    roi, solver, skin = model
    cases = mixed(roi, skin, kind, np.random.default_rng(3))
    counts = {"columns": 0, "solve": 0}
    responses = Responses(solver, skin, counts=counts) if with_columns else None
    full = answer(solver, responses, cases, contact=False, counts=counts)
    contact = answer(solver, responses, cases, contact=True, counts=counts)
    for c in range(4):
        u, nodes, lam = reference(solver, cases, c)
        close(full.u[c], u)
        close(contact.contact[cases.case == c], u[nodes])
        if lam is not None:
            close(contact.reactions[cases.case == c], lam)
    assert full.contact is None and contact.u is None
    assert (contact.reactions is None) == (kind == "force")
    assert counts == ({"columns": 6, "solve": 2} if with_columns else {"columns": 0, "solve": 8})


def test_the_same_nodes_in_every_case_are_one_product(model):
    roi, solver, skin = model
    q = 50
    f = np.random.default_rng(4).normal(scale=0.02, size=(q, 2, roi.dim))
    cases = LoadCases("force", np.tile(skin[[1, 4]], q), f.reshape(-1, roi.dim), np.repeat(np.arange(q), 2), q)
    responses = Responses(solver, skin)
    a = answer(solver, responses, cases, contact=False)
    F = np.zeros((q, roi.mesh.n_nodes, roi.dim))
    F[:, skin[[1, 4]]] = f
    close(a.u, solver.solve(forces=F))
    assert responses.counts == {"columns": q, "solve": 0}
