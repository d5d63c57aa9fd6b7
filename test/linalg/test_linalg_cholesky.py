"""Supernodal Cholesky: the factor reproduces A, solves agree with dense ones to round-off whatever the
ordering, shape or leaf size, and matrices that are not positive definite or have a free rigid mode are
refused through factorize as SuperLU's are."""
import numpy as np
import pytest
import scipy.sparse as sp

from cbc_ros.core.fem.assembly import stiffness
from cbc_ros.core.fem.mesh import box_mesh
from cbc_ros.core.linalg.cholesky import NotPositiveDefinite, SupernodalCholesky
from cbc_ros.core.linalg.ordering import dissection_tree
import cbc_ros.core.linalg.solve as solve_mod
from cbc_ros.core.linalg.solve import SolveError, factorize, node_dofs


def fem(dim, cells, seed=0, held=True):
    """A perturbed two-material box held on one face: SPD stiffness and its unknowns' positions."""
    mesh = box_mesh((1.0,) * dim, cells, perturb=0.2, seed=seed)
    mesh.labels[::3] = 2
    K = stiffness(mesh, {1: (1.0e4, 0.3), 2: (5.0e5, 0.45)})
    fixed = node_dofs(mesh.node_sets["min0"], dim) if held else np.zeros(0, np.int64)
    free = np.setdiff1d(np.arange(mesh.n_dofs), fixed)
    return sp.csr_matrix(K[free][:, free]), mesh.points[free // dim]


SHAPES = [(2, (6, 5)), (2, (17, 9)), (3, (2, 2, 3)), (3, (4, 3, 5))]


def relative(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


def dense_factor(ch):
    """L (n, n) in the factor's order, written out from its blocks."""
    L = np.zeros((ch.n, ch.n))
    for t, (L11, L21) in enumerate(zip(ch.L11, ch.L21)):
        s, e = ch.starts[t], ch.starts[t + 1]
        L[s:e, s:e] = L11
        L[ch.bound[t], s:e] = L21
    return L


@pytest.mark.parametrize("dim, cells", SHAPES)
@pytest.mark.parametrize("leaf", [8, 31, 64, 10_000])
@pytest.mark.parametrize("with_coords", [True, False])
def test_factor_reproduces_the_matrix_and_solves_agree_with_dense(dim, cells, leaf, with_coords):
    A, X = fem(dim, cells)
    ch = SupernodalCholesky(A, X if with_coords else None, leaf=leaf)
    assert np.array_equal(np.sort(ch.perm), np.arange(A.shape[0]))
    leaves = np.setdiff1d(np.arange(ch.parent.size), ch.parent)
    assert np.diff(ch.starts)[leaves].max() <= leaf                              # larger parts were split
    L = dense_factor(ch)
    Ap = A[ch.perm][:, ch.perm].toarray()
    assert np.abs(np.triu(L, 1)).max() == 0.0
    assert relative(L @ L.T, Ap) < 1e-12
    B = np.random.default_rng(1).standard_normal((A.shape[0], 5))
    ref = np.linalg.solve(A.toarray(), B)
    cond = np.linalg.cond(A.toarray())
    assert relative(ch.solve(B), ref) < 1e-15 * cond
    assert relative(ch.solve(B[:, 2]), ref[:, 2]) < 1e-15 * cond                 # 1-D right-hand side
    assert ch.solve(B[:, 2]).shape == (A.shape[0],)


def test_many_right_hand_sides_equal_one_at_a_time_and_sparse_ones_equal_dense_ones():
    A, X = fem(3, (4, 4, 6))
    ch = SupernodalCholesky(A, X, leaf=40)
    n = A.shape[0]
    B = np.zeros((n, 7))
    B[[3, n // 2, n - 1], [0, 3, 6]] = 1.0                      # unit loads: most supernodes see no load
    B[:, 5] = np.random.default_rng(2).standard_normal(n)
    X_all = ch.solve(B)
    for k in range(B.shape[1]):
        assert relative(ch.solve(B[:, k]), X_all[:, k]) < 1e-13 if B[:, k].any() else not ch.solve(B[:, k]).any()
    assert relative(X_all, np.linalg.solve(A.toarray(), B)) < 1e-10


def test_solution_does_not_depend_on_the_order_of_the_unknowns():
    A, X = fem(3, (3, 4, 4), seed=3)
    b = np.random.default_rng(3).standard_normal(A.shape[0])
    ref = SupernodalCholesky(A, X, leaf=30).solve(b)
    q = np.random.default_rng(4).permutation(A.shape[0])
    for coords in (X[q], None):
        got = SupernodalCholesky(A[q][:, q], coords, leaf=50).solve(b[q])
        assert relative(got, ref[q]) < 1e-11


def test_bad_shapes_are_refused():
    A, X = fem(2, (4, 3))
    with pytest.raises(ValueError, match=rf"coords must have shape \({A.shape[0]}, dim\), got \({A.shape[0] - 1}, 2\)"):
        SupernodalCholesky(A, X[1:])
    with pytest.raises(ValueError, match="matrix must be square"):
        SupernodalCholesky(A[:, 1:])


def test_disconnected_parts_give_empty_separators():
    A, X = fem(2, (5, 4))
    n = A.shape[0]
    A2 = sp.block_diag([A, 2.0 * A]).tocsr()
    X2 = np.vstack([X, X + [3.0, 0.0]])                          # side by side, not touching
    for coords in (X2, None):
        ch = SupernodalCholesky(A2, coords, leaf=16)
        assert 0 in np.diff(ch.starts)
        b = np.arange(2 * n, dtype=float)
        assert relative(ch.solve(b), np.linalg.solve(A2.toarray(), b)) < 1e-11


def test_tree_is_post_ordered_and_separators_cut_their_parts():
    A, X = fem(3, (4, 4, 5))
    p, starts, parent = dissection_tree(A, X, leaf=20)
    assert np.all((parent > np.arange(parent.size)) | (parent == -1)) and np.sum(parent == -1) == 1
    Ap = A[p][:, p].tocoo()
    block = np.repeat(np.arange(parent.size), np.diff(starts))
    r, c = block[Ap.row], block[Ap.col]

    def ancestors(t):
        out = set()
        while t >= 0:
            out.add(t)
            t = parent[t]
        return out
    # every coupling joins a supernode to itself or to one of its ancestors (no cross-subtree coupling)
    for a, b in set(zip(r.tolist(), c.tolist())):
        assert a in ancestors(b) or b in ancestors(a)


def test_factorize_takes_it_for_large_3d_meshes_only():
    from cbc_ros.core.linalg.solve import SUPERNODAL_MIN_DOFS, use_supernodal
    A3, X3 = fem(3, (10, 10, 10))
    A2, X2 = fem(2, (42, 42))
    assert min(A3.shape[0], A2.shape[0]) >= SUPERNODAL_MIN_DOFS
    assert use_supernodal(A3, X3) and use_supernodal(A3)                # by coordinates, by entries per row
    assert not use_supernodal(A2, X2) and not use_supernodal(A2)
    small, Xs = fem(3, (4, 4, 4))
    assert not use_supernodal(small, Xs) and not use_supernodal(small)


@pytest.fixture
def supernodal_everywhere(monkeypatch):
    monkeypatch.setattr(solve_mod, "use_supernodal", lambda A, coords=None: True)


@pytest.mark.parametrize("dim, cells", SHAPES[1:])
def test_factorize_uses_it_with_and_without_coords(supernodal_everywhere, dim, cells):
    A, X = fem(dim, cells)
    B = np.random.default_rng(5).standard_normal((A.shape[0], 3))
    ref = np.linalg.solve(A.toarray(), B)
    for coords in (X, None):
        assert relative(factorize(A, coords=coords)(B), ref) < 1e-10


def test_matrix_that_is_not_positive_definite_is_refused(supernodal_everywhere):
    A, X = fem(3, (3, 3, 4))
    lam = np.linalg.eigvalsh(A.toarray())
    indefinite = A - sp.identity(A.shape[0]) * (lam[0] + lam[1]) / 2           # one negative eigenvalue
    with pytest.raises(NotPositiveDefinite, match="pivot block of supernode"):
        SupernodalCholesky(indefinite, X, leaf=16)
    with pytest.raises(SolveError, match="not positive definite"):
        factorize(indefinite, coords=X)
    with pytest.raises(SolveError, match="not positive definite"):
        factorize(sp.csr_matrix(np.array([[1.0, 2.0], [2.0, 1.0]])))
    nan = A.copy()
    nan.data[0] = np.nan
    with pytest.raises(SolveError):
        factorize(nan, coords=X)


@pytest.mark.parametrize("dim, cells", [(2, (8, 8)), (3, (4, 4, 4))])
def test_free_rigid_modes_are_refused(supernodal_everywhere, dim, cells):
    A, X = fem(dim, cells, held=False)                           # no DOF held: every rigid mode is free
    for coords in (X, None):
        with pytest.raises(SolveError, match="is the model held against rigid motion"):
            factorize(A, coords=coords)


@pytest.mark.parametrize("dim, cells", SHAPES)
@pytest.mark.parametrize("leaf", [8, 64])
def test_partial_factorisation_leaves_the_schur_complement(dim, cells, leaf):
    A, X = fem(dim, cells, seed=6)
    n = A.shape[0]
    keep = np.random.default_rng(7).permutation(n)[: n // 5]      # scattered, in no particular order
    elim = np.setdiff1d(np.arange(n), keep)
    D = A.toarray()
    ref = D[np.ix_(keep, keep)] - D[np.ix_(keep, elim)] @ np.linalg.solve(D[np.ix_(elim, elim)], D[np.ix_(elim, keep)])
    for coords in (X, None):
        ch = SupernodalCholesky(A, coords, leaf=leaf, keep=keep)
        assert relative(ch.schur, ref) < 1e-11 and np.array_equal(ch.schur, ch.schur.T)
        with pytest.raises(TypeError):
            ch.solve(np.ones(n))
    assert relative(SupernodalCholesky(A, keep=np.arange(n)).schur, D) < 1e-15   # nothing to eliminate


def test_bench_compares_the_solvers_on_one_small_size(tmp_path):
    """``python -m cbc_ros.bench cholesky`` smoke test: every solver at each size, same answers (no timings)."""
    import json

    from cbc_ros.bench import __main__ as bench
    assert bench.main(["cholesky", "--out", str(tmp_path), "--sizes", "20", "--rhs", "3", "--repeat", "1"]) == 0
    rows = json.loads((tmp_path / "cholesky.json").read_text())["rows"]
    assert {(r["dim"], r["solver"]) for r in rows} == {(d, s) for d in (2, 3)
                                                       for s in ("superlu", "supernodal", "supernodal (graph)")}
    assert all(r["rel_diff"] < 1e-10 and r["nnz"] > 0 for r in rows)
    assert (tmp_path / "cholesky.md").read_text().count("\n| ") == len(rows) + 1
