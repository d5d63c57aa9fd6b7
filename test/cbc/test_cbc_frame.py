"""The default model in the ROI's own frame: rotating the whole scene changes no result.

Invariance: a rigid rotation R of everything (mesh, fixed set, ROI, probes, loads, ``up``) must rotate the
padding basis (``C' = Q C Q^T`` with Q = R per node), the fitted moduli must stay the same, and the
errors of the default estimator and of the conventional baselines must not move.  Also: the ROI's frame
is its own (a box's faces give the box's axes), only the ROI's cells set the moduli' scale, and free skin
never gets a padding.
"""
import numpy as np
import pytest

from cbc_ros.core.cbc.padding import padding_basis
from cbc_ros.core.cbc.padding_fit import PaddingEstimator
from cbc_ros.core.cbc.roi import RoiSolver, delta
from cbc_ros.core.fem.mesh import Mesh
from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
from cbc_ros.core.scene.config import conventional_boundary
from cbc_ros.core.scene.frame import roi_frame
from cbc_ros.core.scene.model import RoiModel, Scene
from cbc_ros.core.scene.surface import interface_faces
from test_cbc_helpers import MATS, rel_err, scene, top_nodes


def rotation(rx_deg: float, rz_deg: float) -> np.ndarray:
    a, c = np.radians(rx_deg), np.radians(rz_deg)
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return Rx @ Rz


def rotated(sc: Scene, R: np.ndarray) -> Scene:
    m = sc.full
    mesh = Mesh(m.points @ R.T, m.cells, m.labels, m.node_sets)
    return Scene(mesh, MATS, sc.fixed, _mask(sc), up=R @ np.eye(3)[2])


def _mask(sc: Scene) -> np.ndarray:
    mask = np.zeros(len(sc.full.cells), bool)
    mask[sc.sub.cell_map] = True
    return mask


def truth(sc: Scene, node: int, D: np.ndarray) -> np.ndarray:
    """Full-model ROI displacements (q, n_roi, d) for palpations D (q, d) of ROI node ``node``."""
    solver = LinearSolver(sc.K_full, node_dofs(sc.fixed, 3))
    full = int(sc.sub.node_map[node])
    u, _ = solver.solve(np.zeros((sc.full.n_dofs, len(D))), extra_dofs=node_dofs([full], 3), extra_values=D.T)
    return u.T.reshape(len(D), -1, 3)[:, sc.sub.node_map]


def errors(sc: Scene, R: np.ndarray):
    """(default estimator's diff1 error, bottom's, all_fix's, the estimate) with every vector rotated by R."""
    top = np.intersect1d(top_nodes_rotated(sc, R), sc.roi.classes["surface"])
    obs, ev = top[0], top[-1]
    D = 1e-3 * np.array([[0.0, 0.0, -1.0], [0.6, 0.0, -0.8], [0.0, 0.6, -0.8]]) @ R.T
    est = PaddingEstimator(sc.roi)
    for u in truth(sc, obs, D):
        est.update(u, [obs])
    C = est.estimate()
    U = truth(sc, ev, D)
    out = []
    for kw in ({"compliance": C}, conventional_boundary(sc.roi, "bottom"), conventional_boundary(sc.roi, "all_fix")):
        u = RoiSolver(sc.roi, **kw).solve(nodes=[ev], values=D[:, None, :])
        out.append(np.mean([delta(u[k], U[k], 1e-3) for k in range(len(D))]))
    return out, C


def top_nodes_rotated(sc: Scene, R: np.ndarray) -> np.ndarray:
    z = sc.roi.mesh.points @ R[:, 2]
    return np.flatnonzero(np.isclose(z, z.max()))


def test_a_box_gives_its_own_frame_whatever_the_rotation():
    normals = np.concatenate([np.eye(3), -np.eye(3)])
    sizes = np.array([1.0, 2.0, 3.0, 1.0, 2.0, 3.0])
    for angles in [(0, 0), (20, 30), (-50, 75), (90, 10)]:
        R = rotation(*angles)
        F = roi_frame(normals @ R.T, sizes, R[:, 2])
        assert np.allclose(F.T @ F, np.eye(3), atol=1e-12) and np.linalg.det(F) == pytest.approx(1.0)
        assert np.allclose(F[:, 2], R[:, 2], atol=1e-12)
        # every frame axis is one of the rotated box's axes
        assert np.allclose(np.sort(np.abs(R.T @ F), axis=0)[-1], 1.0, atol=1e-9)


def test_rotating_the_scene_rotates_the_basis_and_changes_no_error():
    sc = scene(3, "top")
    R = rotation(20, 30)
    sr = rotated(sc, R)
    assert np.array_equal(sr.roi.interface, sc.roi.interface)
    b0, b1 = padding_basis(sc.roi, (0.5,)), padding_basis(sr.roi, (0.5,))
    assert [g for _, g in b0.labels] == [g for _, g in b1.labels]
    assert np.array_equal(b0.nodes, b1.nodes)
    Q = np.kron(np.eye(b0.nodes.size), R)
    for C0, C1 in zip(b0.mats, b1.mats):
        assert rel_err(C1, Q @ C0 @ Q.T) <= 1e-9
    (e0, bottom0, fix0), C0 = errors(sc, np.eye(3))
    (e1, bottom1, fix1), C1 = errors(sr, R)
    assert abs(e1 - e0) <= 1e-3 and abs(bottom1 - bottom0) <= 1e-3 and abs(fix1 - fix0) <= 1e-3
    w0, w1 = np.array(list(C0.meta["weights_Pa"].values())), np.array(list(C1.meta["weights_Pa"].values()))
    assert rel_err(w1, w0) <= 1e-4


def test_a_material_outside_the_roi_changes_nothing():
    sc = scene(3, "top")
    roi = sc.roi
    extra = {**MATS, 7: (1.0e9, 0.2)}                               # a label with no ROI cell
    other = RoiModel(roi.mesh, extra, roi.fixed, roi.interface)
    rng = np.random.default_rng(3)
    node = top_nodes(roi)[1]
    solver = RoiSolver(roi, fixed=conventional_boundary(roi, "bottom")["fixed"])
    ests = [PaddingEstimator(roi, (0.5,)), PaddingEstimator(other, (0.5,))]
    for _ in range(3):
        u = solver.solve(nodes=[node], values=1e-3 * rng.standard_normal((1, 3)))
        for est in ests:
            est.update(u, [node])
    a, b = (est.estimate() for est in ests)
    assert np.array_equal(a.coupled, b.coupled)


def test_free_skin_at_a_corner_of_the_cut_gets_no_padding():
    roi = scene(3, "top").roi                                      # the ROI reaches the free top
    faces, normals, _ = interface_faces(roi)
    z = roi.mesh.points[:, 2]
    on_top = np.isclose(z[faces], z.max()).all(axis=1)
    assert not on_top.any()
    candidates = np.isin(roi.mesh.boundary_facets(), np.union1d(roi.interface, roi.fixed)).all(axis=1)
    top_all_attached = candidates & np.isclose(z[roi.mesh.boundary_facets()], z.max()).all(axis=1)
    assert top_all_attached.any()              # the corner facets exist: the rule, not the scene, keeps them out
