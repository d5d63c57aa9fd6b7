"""Force queries answered from the precomputed response matrix or from cached response columns
(RoiSolver) equal the sparse and dense solves to round-off, whatever the load, the constraints or the
order of queries; the cache's own rules."""
import numpy as np
import pytest

from cbc_ros.core.cbc.roi import PRECOMPUTE_BYTES, RoiSolver
from cbc_ros.core.linalg.solve import ResponseCache, SolveError
from test_cbc_helpers import rel_err, spring_roi
from test_cbc_roi import CASES, IDS, kkt_solve, node_rows, setting, unit_rows


# the two fast paths: the whole response matrix (default for these small ROIs) or columns per load set
PATHS = {"precomputed": PRECOMPUTE_BYTES, "columns": 0}
path = pytest.mark.parametrize("budget", PATHS.values(), ids=PATHS.keys())


def dense_reference(roi, C, F, constraint_rows=()):
    """u of (K + C) u = f with the ROI's fixed nodes held and any extra constraint rows, by a dense KKT."""
    d, n = roi.dim, roi.mesh.n_nodes
    fixed = unit_rows((roi.fixed[:, None] * d + np.arange(d)).ravel(), n * d)
    G = np.vstack([fixed, *constraint_rows])
    return kkt_solve((roi.K + C).toarray(), G, F.ravel(), np.zeros(G.shape[0])).reshape(n, d)


def cell_load(roi, rng, cell=3):
    """A point load inside one element, spread over its nodes with random positive weights."""
    nodes = roi.mesh.cells[cell]
    w = rng.uniform(0.1, 1.0, nodes.size)
    F = np.zeros((roi.mesh.n_nodes, roi.dim))
    F[nodes] = np.outer(w / w.sum(), rng.standard_normal(roi.dim))
    return F


@path
@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_repeated_local_loads_match_the_dense_solve(case, budget):
    roi, C = setting(case)
    rng = np.random.default_rng(11)
    S = RoiSolver(roi, C, precompute_bytes=budget)
    assert (S.response is None) == (budget == 0)
    free = np.setdiff1d(np.arange(roi.mesh.n_nodes), roi.fixed)
    for _ in range(4):                                  # the first query solves; later ones use the columns
        F = np.zeros((roi.mesh.n_nodes, roi.dim))
        F[free[-1]] = rng.standard_normal(roi.dim)
        assert rel_err(S.solve(forces=F), dense_reference(roi, C, F)) <= 1e-10
    for _ in range(3):
        F = cell_load(roi, rng)
        assert rel_err(S.solve(forces=F), dense_reference(roi, C, F)) <= 1e-10
    assert len(S._responses) == (0 if budget else 2)   # columns: one node's set and one element's set


@path
@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_cached_answers_equal_fresh_solver_answers_for_stacked_queries(case, budget):
    roi, C = setting(case)
    rng = np.random.default_rng(12)
    S = RoiSolver(roi, C, precompute_bytes=budget)
    base = cell_load(roi, rng)
    F = np.stack([base * s for s in (1.0, -0.5, 3.0)])
    F[1, roi.mesh.cells[3][0]] += rng.standard_normal(roi.dim)    # same loaded set, another shape
    for _ in range(3):
        stacked = S.solve(forces=F)
    for k in range(len(F)):
        fresh = RoiSolver(roi, C, precompute_bytes=0).solve(forces=F[k])   # first use of the set: sparse solve
        assert rel_err(stacked[k], fresh) <= 1e-12
        assert rel_err(S.solve(forces=F[k]), fresh) <= 1e-12


@path
@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_local_loads_under_normal_constraints(case, budget):
    roi, C = setting(case)
    d, n = roi.dim, roi.mesh.n_nodes
    rng = np.random.default_rng(13)
    nodes = roi.classes["interface"][::2]
    normals = rng.standard_normal((nodes.size, d))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    S = RoiSolver(roi, C, normal=[(nodes, normals)], precompute_bytes=budget)
    F = np.zeros((n, d))
    F[nodes[:2]] = rng.standard_normal((2, d))          # loads at constrained nodes: only tangential parts act
    ref = dense_reference(roi, C, F, [node_rows(nodes, normals, d, n * d)])
    for _ in range(3):
        assert rel_err(S.solve(forces=F), ref) <= 1e-10


@path
def test_loads_at_held_nodes_are_reactions_cached_or_not(budget):
    roi, C = setting((3, "bottom"))
    rng = np.random.default_rng(14)
    S = RoiSolver(roi, C, precompute_bytes=budget)
    free = np.setdiff1d(np.arange(roi.mesh.n_nodes), roi.fixed)
    F = np.zeros((roi.mesh.n_nodes, 3))
    F[free[-1]] = rng.standard_normal(3)
    G = F.copy()
    G[roi.fixed[0]] = rng.standard_normal(3)            # taken by the support
    for _ in range(3):
        assert rel_err(S.solve(forces=G), S.solve(forces=F)) <= 1e-12
        assert np.all(S.solve(forces=G)[roi.fixed] == 0.0)


def test_non_finite_load_raises_and_the_cache_keeps_working():
    roi, truth, S, rng = spring_roi(3, "top", "diag")
    F = np.zeros((roi.mesh.n_nodes, 3))
    F[0] = [0.0, 0.0, 1.0]
    good = [S.solve(forces=F) for _ in range(3)][-1]
    for bad in (np.nan, np.inf):
        G = F.copy()
        G[0, 1] = bad
        with pytest.raises(SolveError, match="non-finite"):
            S.solve(forces=G)
        with pytest.raises(SolveError, match="non-finite"):
            S.solve(forces=G)                           # its set is cached now: still refused
    assert rel_err(S.solve(forces=F), good) == 0.0
    A = (roi.K + truth.matrix(roi.mesh.n_nodes)).toarray()
    assert rel_err(good.ravel(), np.linalg.solve(A, F.ravel())) <= 1e-10


def test_cache_admits_on_second_use_and_evicts_least_recent_within_budget():
    built = []

    def build(loaded):
        built.append(loaded.tolist())
        return np.full((loaded.size, 100), float(loaded[0]))   # 800 bytes per DOF

    cache = ResponseCache(budget=4 * 1600, max_dofs=3)
    keys = [np.array([i, i + 1]) for i in range(4)]            # 1600 bytes each
    assert cache.get(keys[0], build) is None and built == []     # first use: not built
    assert cache.get(keys[0], build)[0, 0] == 0.0 and len(built) == 1
    assert cache.get(keys[0], build) is not None and len(built) == 1   # a hit builds nothing
    for k in keys[1:]:
        cache.get(k, build), cache.get(k, build)
    assert len(cache) == 4
    cache.get(keys[0], build)                                  # keys[0] is now the most recent
    k5 = np.array([9, 10])
    cache.get(k5, build), cache.get(k5, build)
    assert len(cache) == 4 and len(built) == 5
    assert cache.get(keys[0], build) is not None and len(built) == 5   # kept
    assert cache.get(keys[1], build) is not None and len(built) == 6   # evicted, rebuilt on return
    assert cache.get(np.arange(4), build) is None                       # more than max_dofs
    assert cache.get(np.arange(4), build) is None and cache.get(np.zeros(0, int), build) is None
    huge = ResponseCache(budget=1000)
    huge.get(keys[0], build), huge.get(keys[0], build)
    assert len(huge) == 0                                      # above a quarter of the budget: not kept


@path
def test_a_point_load_in_a_2d_scene_matches_the_dense_solve(budget):
    roi, C = setting((2, "bottom"))
    S = RoiSolver(roi, C, precompute_bytes=budget)
    rng = np.random.default_rng(15)
    for cell in (0, 5, 5, 5, 9):
        F = cell_load(roi, rng, cell)
        assert rel_err(S.solve(forces=F), dense_reference(roi, C, F)) <= 1e-10
    assert len(S._responses) == (0 if budget else 1)   # columns: only cell 5 came back


def test_the_response_matrix_is_symmetric_zero_at_held_dofs_and_only_built_within_its_budget():
    roi, C = setting((3, "bottom"))
    nd = roi.mesh.n_dofs
    S = RoiSolver(roi, C)
    R = S.response
    assert R.shape == (nd, nd) and np.array_equal(R, R.T)
    held = (roi.fixed[:, None] * roi.dim + np.arange(roi.dim)).ravel()
    assert np.all(R[held] == 0.0)
    A = (roi.K + C).toarray()
    free = np.setdiff1d(np.arange(nd), held)
    assert rel_err(R[np.ix_(free, free)] @ A[np.ix_(free, free)], np.eye(free.size)) <= 1e-10
    assert RoiSolver(roi, C, precompute_bytes=nd * nd * 8).response is not None
    assert RoiSolver(roi, C, precompute_bytes=nd * nd * 8 - 1).response is None
