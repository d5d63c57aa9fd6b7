"""Precomputed responses on a loadable set (core.cbc.responses) answer force, contact-only and displacement
queries, single and batched, as the sparse solve does (1e-9 relative in float64, 1e-6 in float32), with
reactions in equilibrium, within their memory budget, falling back to the solve off the set (counted), and
rotating with the scene."""
from functools import lru_cache

import numpy as np
import pytest

from cbc_ros.core.cbc.compliance import Compliance
from cbc_ros.core.cbc.padding import padding_basis
from cbc_ros.core.cbc.registry import make_estimator
from cbc_ros.core.cbc.responses import BudgetError, Responses, loadable_nodes
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.fem.mesh import Mesh
from cbc_ros.core.scene.config import conventional_boundary
from cbc_ros.core.scene.model import RoiModel
from test_cbc_helpers import MATS, fitted, palpations, rel_err, scene, spring_roi

EXACT, SINGLE = 1e-9, 1e-6


@lru_cache(maxsize=None)
def setting(case: str):
    """(roi, RoiSolver keyword arguments) of each kind of boundary."""
    if case == "node-wise":
        roi, truth, _, _ = spring_roi(3, "top", "block")
        return roi, {"compliance": truth}
    if case == "padding":                                  # the default estimator, fitted on palpations
        roi, _, solver, rng = spring_roi(3, "top", "block")
        est = make_estimator("oe_padding", roi, thicknesses=(0.5, 1.0))
        return roi, {"compliance": fitted(est, palpations(rng, solver, loadable_nodes(roi, "skin")[:2], 3))}
    if case == "low-rank":                                 # P^T C_c P through Woodbury
        roi = scene(3, "top").roi
        basis = padding_basis(roi, (0.5, 1.0), max_nodes=12)
        w = np.random.default_rng(0).uniform(0.5, 2.0, len(basis.labels)) * 1e3
        return roi, {"compliance": basis.compliance(w, 3)}
    roi = scene(3, "top").roi                              # conventional: bottom fixed, sides normal-held
    return roi, conventional_boundary(roi, "all_fix")


CASES = ["node-wise", "padding", "low-rank", "all_fix"]
BUDGETS = {"dense response": None, "sparse factor": 0}


@lru_cache(maxsize=None)
def solvers(case: str, budget):
    roi, kw = setting(case)
    fast = RoiSolver(roi, **kw) if budget is None else RoiSolver(roi, **kw, precompute_bytes=budget)
    return fast, RoiSolver(roi, **kw, precompute_bytes=0)


def skin_forces(rng, roi, q, k):
    skin = loadable_nodes(roi, "skin")
    nodes = np.stack([rng.choice(skin, size=k, replace=False) for _ in range(q)])
    return nodes, rng.standard_normal((q, k, roi.dim))


def dense(roi, nodes, f):
    F = np.zeros((roi.mesh.n_nodes, roi.dim))
    np.add.at(F, nodes, f)
    return F


@pytest.mark.parametrize("budget", BUDGETS.values(), ids=BUDGETS.keys())
@pytest.mark.parametrize("case", CASES)
def test_force_and_contact_queries_equal_the_sparse_solve(case, budget):
    fast, ref = solvers(case, budget)
    roi, rng = fast.roi, np.random.default_rng(1)
    R = Responses(fast)
    if case == "low-rank" and budget == 0:
        assert fast.response is None and type(fast._solver).__name__ == "LowRankSolver"
    nodes, f = skin_forces(rng, roi, 6, 3)
    truth = np.stack([ref.solve(forces=dense(roi, n, fi)) for n, fi in zip(nodes, f)])
    assert rel_err(R.forces(nodes[0, :1], f[0, :1]), ref.solve(forces=dense(roi, nodes[0, :1], f[0, :1]))) <= EXACT
    assert rel_err(R.forces(nodes[0], f[0]), truth[0]) <= EXACT
    assert rel_err(R.forces(nodes, f), truth) <= EXACT                       # nodes per case
    same = np.stack([ref.solve(forces=dense(roi, nodes[0], fi)) for fi in f])
    assert rel_err(R.forces(nodes[0], f), same) <= EXACT                     # shared nodes
    assert rel_err(R.solve(np.stack([dense(roi, n, fi) for n, fi in zip(nodes, f)])), truth) <= EXACT
    assert rel_err(R.solve(dense(roi, nodes[1], f[1])), truth[1]) <= EXACT
    at = truth[np.arange(6)[:, None], nodes]
    assert rel_err(R.contact(nodes, f), at) <= EXACT
    assert rel_err(R.contact(nodes[2], f[2]), at[2]) <= EXACT
    assert rel_err(R.contact(nodes[0], f), same[:, nodes[0]]) <= EXACT
    assert R.counts == {"columns": 1 + 1 + 6 + 6 + 6 + 1 + 6 + 1 + 6, "solve": 0}


@pytest.mark.parametrize("budget", BUDGETS.values(), ids=BUDGETS.keys())
@pytest.mark.parametrize("case", CASES)
def test_displacement_queries_equal_the_sparse_solve_with_reactions_in_equilibrium(case, budget):
    fast, ref = solvers(case, budget)
    roi, rng = fast.roi, np.random.default_rng(2)
    R = Responses(fast)
    nodes, _ = skin_forces(rng, roi, 4, 2)
    g = 1e-3 * rng.standard_normal((4, 2, 3))
    truth = np.stack([ref.solve(nodes=n, values=gi) for n, gi in zip(nodes, g)])
    u, lam = R.displace(nodes, g)
    assert rel_err(u, truth) <= EXACT
    u1, lam1 = R.displace(nodes[0, :1], g[0, :1])
    assert rel_err(u1, ref.solve(nodes=nodes[0, :1], values=g[0, :1])) <= EXACT and lam1.shape == (1, 3)
    shared, lam_s = R.displace(nodes[0], g)
    assert rel_err(shared, np.stack([ref.solve(nodes=nodes[0], values=gi) for gi in g])) <= EXACT
    none, lam_c = R.displace(nodes, g, field=False)
    assert none is None and rel_err(lam_c, lam) <= EXACT
    free = np.setdiff1d(np.arange(roi.mesh.n_nodes), np.concatenate([roi.fixed, *kw_held(case)]))
    for n, ui, li in zip(nodes, u, lam):
        r = ref.reactions(ui)                       # (K + C) u: the probe's forces, zero at other free nodes
        assert rel_err(r[n], li) <= EXACT
        assert np.abs(np.delete(r, np.union1d(n, np.setdiff1d(np.arange(len(r)), free)), axis=0)).max() \
            <= EXACT * np.abs(li).max()
        if case == "all_fix":                       # no compliance: the ROI's supports balance the probe
            assert np.abs(r.sum(axis=0)).max() <= EXACT * np.abs(li).max()


def kw_held(case):
    """Node arrays held or normal-constrained by the case's conventional boundary (reactions there)."""
    kw = setting(case)[1]
    return [np.asarray(a).ravel() for a in kw.get("fixed", [])] + \
        [np.asarray(n).ravel() for n, _ in kw.get("normal", [])]


@pytest.mark.parametrize("case", ["node-wise", "low-rank"])
def test_float32_columns_stay_within_the_stated_bound(case):
    fast, ref = solvers(case, 0)
    rng = np.random.default_rng(3)
    R64, R32 = Responses(fast), Responses(fast, dtype="float32")
    assert R32.columns.dtype == np.float32 and R32.nbytes < R64.nbytes
    nodes, f = skin_forces(rng, fast.roi, 5, 4)
    g = 1e-3 * rng.standard_normal((5, 4, 3))
    assert rel_err(R32.forces(nodes, f), R64.forces(nodes, f)) <= SINGLE
    assert rel_err(R32.forces(nodes[0], f), R64.forces(nodes[0], f)) <= SINGLE
    assert rel_err(R32.contact(nodes, f), R64.contact(nodes, f)) <= EXACT          # the block stays float64
    (u32, l32), (u64, l64) = R32.displace(nodes, g), R64.displace(nodes, g)
    assert rel_err(u32, u64) <= SINGLE and rel_err(l32, l64) <= EXACT


def test_the_budget_is_checked_and_named():
    fast, _ = solvers("node-wise", None)
    need = Responses(fast).nbytes
    assert Responses(fast, budget=need).nbytes == need
    with pytest.raises(BudgetError, match=rf"budget of .* \(budget={need - 1}\)") as exc:
        Responses(fast, budget=need - 1)
    assert f"{need / 2**20:.1f} MiB" in str(exc.value)
    small = Responses(fast, chunk_bytes=1, min_chunk=1)       # one unit load per chunk: the same columns
    assert rel_err(small.columns, Responses(fast).columns) <= 1e-12
    with pytest.raises(ValueError, match="dtype"):
        Responses(fast, dtype="float16")


@pytest.mark.parametrize("case", CASES)
def test_one_point_contact_in_plain_python_equals_the_contact_query(case):
    fast, ref = solvers(case, None)
    roi, rng = fast.roi, np.random.default_rng(7)
    R = Responses(fast)
    skin = loadable_nodes(roi, "skin")[:8]
    for node in skin:
        f = rng.standard_normal(roi.dim)
        u = R.contact_one(int(node), tuple(f.tolist()))
        assert isinstance(u, tuple) and len(u) == roi.dim
        assert rel_err(np.array(u), ref.solve(forces=dense(roi, [node], [f]))[node]) <= EXACT
        np.testing.assert_allclose(u, R.contact([node], [f])[0], rtol=1e-13, atol=1e-13 * np.abs(u).max())
    assert R.counts == {"columns": 2 * skin.size, "solve": 0}
    inner = int(roi.classes["interior"][0])
    assert R.contact_one(inner, (1.0,) * roi.dim) is None and R.contact_one(-1, (1.0,) * roi.dim) is None
    assert R.contact_one(roi.mesh.n_nodes, (1.0,) * roi.dim) is None and R.counts["columns"] == 2 * skin.size


def test_loads_off_the_set_fall_back_to_the_solve_and_are_counted():
    fast, ref = solvers("node-wise", 0)
    roi, rng = fast.roi, np.random.default_rng(4)
    inner = roi.classes["interior"]
    path = inner[:3]                                          # a declared needle path
    R = Responses(fast, np.concatenate([loadable_nodes(roi, "skin"), path]))
    f = rng.standard_normal((2, 3))
    assert rel_err(R.forces(path[:2], f), ref.solve(forces=dense(roi, path[:2], f))) <= EXACT
    assert R.counts == {"columns": 1, "solve": 0}
    off = inner[3:5]
    assert rel_err(R.forces(off, f), ref.solve(forces=dense(roi, off, f))) <= EXACT
    assert rel_err(R.contact(off, f), ref.solve(forces=dense(roi, off, f))[off]) <= EXACT
    assert rel_err(R.solve(np.stack([dense(roi, off, f)] * 3)), ref.solve(forces=dense(roi, off, f))[None]) <= EXACT
    u, lam = R.displace(off, 1e-3 * f)
    assert rel_err(u, ref.solve(nodes=off, values=1e-3 * f)) <= EXACT and rel_err(lam, ref.reactions(u)[off]) <= EXACT
    assert R.counts == {"columns": 1, "solve": 1 + 1 + 3 + 1}
    every = Responses(fast, "all")
    assert rel_err(every.solve(dense(roi, off, f)), ref.solve(forces=dense(roi, off, f))) <= EXACT
    assert every.counts == {"columns": 1, "solve": 0}


def test_bad_queries_are_refused_with_the_field_named():
    fast, _ = solvers("all_fix", None)
    R = Responses(fast)
    skin = loadable_nodes(fast.roi, "skin")
    with pytest.raises(ValueError, match="forces must have shape"):
        R.forces(skin[:2], np.zeros((3, 3)))
    with pytest.raises(ValueError, match="nodes must be"):
        R.contact([-1], np.zeros((1, 3)))
    with pytest.raises(ValueError, match="repeated"):
        R.displace([skin[0], skin[0]], np.zeros((2, 3)))
    held = np.asarray(fast.roi.fixed.tolist() + kw_held("all_fix")[0].tolist())[:1]
    with pytest.raises(ValueError, match="held"):
        Responses(fast, "all").displace(held, np.zeros((1, 3)))
    with pytest.raises(ValueError, match="loadable"):
        loadable_nodes(fast.roi, "bone")


def test_rotating_the_scene_rotates_the_answers():
    roi, truth, _, _ = spring_roi(3, "bottom", "block")
    a, c = np.radians(20), np.radians(30)
    Q = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]) @ \
        np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    m = roi.mesh
    turned = RoiModel(Mesh(m.points @ Q.T, m.cells, m.labels, m.node_sets), MATS, roi.fixed, roi.interface,
                      up=Q[:, 2])
    C = Compliance(truth.nodes, np.einsum("ij,njk,lk->nil", Q, truth.blocks, Q), "block")
    R0, R1 = Responses(RoiSolver(roi, truth)), Responses(RoiSolver(turned, C))
    assert np.array_equal(R0.nodes, R1.nodes)
    rng = np.random.default_rng(5)
    nodes, f = skin_forces(rng, roi, 3, 2)
    assert rel_err(R1.forces(nodes, f @ Q.T), R0.forces(nodes, f) @ Q.T) <= EXACT
    g = 1e-3 * f
    (u0, l0), (u1, l1) = R0.displace(nodes, g), R1.displace(nodes, g @ Q.T)
    assert rel_err(u1, u0 @ Q.T) <= EXACT and rel_err(l1, l0 @ Q.T) <= EXACT
