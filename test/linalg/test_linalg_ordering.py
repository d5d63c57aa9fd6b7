"""Nested-dissection ordering: a permutation whose separators cut the mesh, and solves it leaves unchanged."""
import numpy as np
import scipy.sparse as sp

from cbc_ros.core.fem.assembly import stiffness
from cbc_ros.core.fem.mesh import box_mesh
from cbc_ros.core.linalg.ordering import nested_dissection
import cbc_ros.core.linalg.solve as solve_mod
from cbc_ros.core.linalg.solve import factorize, node_dofs


def held_box(n=8):
    mesh = box_mesh((1.0, 1.0, 1.0), (n, n, n))
    K = stiffness(mesh, {1: (1.0e4, 0.45)})
    free = np.setdiff1d(np.arange(mesh.n_dofs), node_dofs(mesh.node_sets["min2"], 3))
    return sp.csr_matrix(K[free][:, free]), mesh.points[free // 3]


def test_order_is_a_permutation_and_its_last_separator_disconnects_the_halves():
    A, coords = held_box()
    p = nested_dissection(A, coords)
    assert np.array_equal(np.sort(p), np.arange(A.shape[0]))
    x = coords[:, int(np.argmax(np.ptp(coords, axis=0)))]
    left = x < np.median(x)
    right = np.zeros(A.shape[0])
    right[~left] = 1.0
    sep = np.flatnonzero(left & ((A.astype(bool).astype(float) @ right) > 0))
    assert np.array_equal(np.sort(p[-sep.size:]), sep)           # the root separator comes last
    rest = np.setdiff1d(np.arange(A.shape[0]), sep)
    B = A[rest][:, rest]
    side = left[rest]
    assert abs(B[side][:, ~side]).sum() == 0.0                   # without it nothing couples the halves


def test_factorisation_in_nested_dissection_order_solves_the_same_system(monkeypatch):
    A, coords = held_box()
    b = np.random.default_rng(0).standard_normal((A.shape[0], 2))
    ref = factorize(A)(b)
    monkeypatch.setattr(solve_mod, "SUPERNODAL_MIN_DOFS", 0)         # the supernodal Cholesky in that order
    got = factorize(A, coords=coords)(b)
    assert np.abs(got - ref).max() <= 1e-10 * np.abs(ref).max()
    assert np.abs(A @ got - b).max() <= 1e-9 * np.abs(b).max()
