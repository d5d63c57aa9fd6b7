"""The coarse interface compliance ``C = P^T C_c P`` and the solves that never form it.

Invariants: the restriction reads rigid motions exactly and averages (rows sum to one per component);
the coarse surface has at most ``max_nodes`` moving points and is the fine surface itself below that;
the low-rank compliance's node blocks, file round trip and Woodbury solves agree with the explicitly
formed ``P^T C_c P``; an exterior that is a combination of coarse paddings is recovered from one probe
and predicts palpations never observed.
"""
import numpy as np
import pytest
import scipy.sparse as sp

from cbc_ros.core.cbc.compliance import Compliance, CoupledCompliance
from cbc_ros.core.cbc.padding import padding_basis
from cbc_ros.core.cbc.padding_fit import PaddingEstimator
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.fem.mesh import rigid_modes
from cbc_ros.core.scene.model import RoiModel
from cbc_ros.core.scene.surface import coarsen, interface_surface
from test_cbc_helpers import MATS, fitted, palpations, rel_err, scene, top_nodes


def coarse_roi(dim=3):
    sc = scene(dim, "top")
    return RoiModel(sc.roi.mesh, MATS, sc.roi.fixed, sc.roi.interface)


def test_coarse_surface_keeps_at_most_max_nodes_and_is_the_fine_one_below():
    roi = coarse_roi()
    fine, _ = interface_surface(roi)
    same, cluster = coarsen(fine, max_nodes=len(fine.points))
    assert same is fine and cluster is None
    coarse, cluster = coarsen(fine, max_nodes=12)
    assert 0 < int(np.sum(~coarse.held)) <= 12
    assert cluster.shape == (len(fine.points),) and cluster.max() < len(coarse.points)
    assert np.all(coarse.sizes > 0) and np.allclose(np.linalg.norm(coarse.normals, axis=1), 1.0)


def test_restriction_averages_and_reads_rigid_motions_exactly():
    roi = coarse_roi()
    basis = padding_basis(roi, (0.5,), max_nodes=12)
    P = basis.restriction
    assert P is not None and P.shape == (basis.size, roi.mesh.n_dofs)
    d = roi.dim
    sums = np.asarray(P.sum(axis=1)).ravel()
    assert np.allclose(sums[np.abs(sums) > 0], 1.0)
    # a rigid motion of the ROI restricted to the coarse points is that motion at the clusters' centroids
    fine, nodes = interface_surface(roi)
    coarse, _ = coarsen(fine, 12)
    centres = coarse.points[~coarse.held]
    R = rigid_modes(roi.mesh.points)
    centre = roi.mesh.points.mean(axis=0)
    expected = rigid_modes(np.vstack([centres, roi.mesh.points]))[: centres.shape[0] * d]
    # rigid_modes centres its rotations on the points given: shift to the ROI's centroid
    shift = np.vstack([centres, roi.mesh.points]).mean(axis=0) - centre
    expected[:, d:] += _translations(centres.shape[0], d) @ _rotation_shift(shift, d)
    assert np.allclose(P @ R, expected, atol=1e-12)


def _translations(n, d):
    return np.tile(np.eye(d), (n, 1))


def _rotation_shift(s, d):
    """Translation part of the centred rotations when their centre moves by s (rows: translation axes)."""
    pairs = [(0, 1)] if d == 2 else [(0, 1), (1, 2), (0, 2)]
    out = np.zeros((d, len(pairs)))
    for k, (a, b) in enumerate(pairs):
        out[a, k], out[b, k] = -s[b], s[a]
    return out


def test_low_rank_compliance_blocks_file_and_solves_match_the_formed_matrix():
    roi = coarse_roi()
    basis = padding_basis(roi, (0.5, 1.0), max_nodes=12)
    rng = np.random.default_rng(0)
    C = basis.compliance(rng.uniform(0.5, 2.0, len(basis.labels)) * 1e3, roi.dim)
    assert C.low_rank
    formed = (C.restriction.T @ sp.csr_matrix(C.coupled) @ C.restriction).toarray()
    dofs = C.nodes[:, None] * roi.dim + np.arange(roi.dim)
    assert rel_err(C.blocks, formed[dofs[:, :, None], dofs[:, None, :]]) <= 1e-12
    back = Compliance.from_dict(C.to_dict())
    assert isinstance(back, CoupledCompliance) and back.low_rank
    assert np.array_equal(back.coupled, C.coupled) and (back.restriction != C.restriction).nnz == 0
    woodbury = RoiSolver(roi, C, precompute_bytes=0)
    direct = RoiSolver(roi, sp.csr_matrix(formed), precompute_bytes=0)
    F = rng.standard_normal((2, roi.mesh.n_nodes, roi.dim))
    assert rel_err(woodbury.solve(forces=F), direct.solve(forces=F)) <= 1e-9
    node = top_nodes(roi)[2]
    point = np.zeros((roi.mesh.n_nodes, roi.dim))
    point[node] = rng.standard_normal(roi.dim)                   # a load on one node: the one-solve path
    assert rel_err(woodbury.solve(forces=point), direct.solve(forces=point)) <= 1e-9
    vals = 1e-3 * rng.standard_normal((2, 1, roi.dim))
    assert rel_err(woodbury.solve(nodes=[node], values=vals), direct.solve(nodes=[node], values=vals)) <= 1e-9
    u = woodbury.solve(forces=F[0])
    assert np.abs(woodbury.reactions(u, F[0])).max() <= 1e-8 * np.abs(F).max()


@pytest.mark.parametrize("dim", [2, 3])
def test_coarse_padding_exterior_is_recovered_and_predicts_unobserved_palpations(dim):
    roi = coarse_roi(dim)
    est = PaddingEstimator(roi, thicknesses=(0.5, 1.0), max_nodes=8 if dim == 2 else 12)
    rng = np.random.default_rng(4)
    labels = [g for _, g in est.basis.labels]
    w = np.zeros(len(labels))
    w[labels.index("all")] = rng.uniform(0.5, 2.0) * 1e4               # held: the ROI floats otherwise
    w[rng.choice(w.size)] += rng.uniform(0.5, 2.0) * 1e4
    truth = est.basis.compliance(w, dim)
    assert truth.low_rank
    solver = RoiSolver(roi, truth)
    top = top_nodes(roi)
    top = top[~np.isin(top, roi.interface)]
    C = fitted(est, palpations(rng, solver, top[:1], dim))
    assert C.low_rank and C.meta["converged"]
    assert rel_err(C.coupled, truth.coupled) <= 1e-3
    pred = RoiSolver(roi, C)
    for u, m in palpations(rng, solver, top[-1:], 2):
        assert rel_err(pred.solve(nodes=m, values=u[m]), u) <= 1e-3
