"""The coupled compliance: condensed virtual paddings and their output-error fit (``oe_padding``).

Physics: a padding of unit modulus and nu = 0 held at its far face resists a uniform normal translation
of a flat interface with the force of a uniaxial bar, E A delta / H, exactly (linear elements pass this
patch test).  Invariants: every basis matrix is symmetric PSD, supported on the interface, and equals
the condensation of the padding mesh computed independently with a dense inverse.  Estimation: an ROI
whose exterior really is a combination of paddings is recovered, and palpations never observed are
predicted; estimates stay PSD and the estimator streams, persists and rejects bad input like the others.
"""
import json

import numpy as np
import pytest

from cbc_ros.core.cbc.compliance import Compliance, CoupledCompliance
from cbc_ros.core.cbc.estimators import ObservationError
from cbc_ros.core.cbc.padding import median_extent, padding_basis, padding_layer, shear_groups
from cbc_ros.core.cbc.padding_fit import PaddingEstimator
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.fem.assembly import stiffness
from cbc_ros.core.fem.materials import Material
from cbc_ros.core.fem.mesh import box_mesh
from cbc_ros.core.linalg.solve import node_dofs
from cbc_ros.core.scene.frame import face_groups
from cbc_ros.core.scene.model import RoiModel
from cbc_ros.core.scene.surface import Surface, interface_faces, interface_surface
from test_cbc_estimators import KINDS, adversarial
from test_cbc_helpers import MATS, fitted, palpations, rel_err, scene, top_nodes


def slab(dim, nu=0.0, thickness=1.0):
    """A unit box whose bottom face (last axis = 0) is its only interface."""
    mesh = box_mesh([1.0] * dim, [3] * dim)
    bottom = mesh.node_sets[f"min{dim - 1}"]
    return RoiModel(mesh, {1: Material(1.0e3, nu)}, [], bottom, "strain", thickness)


@pytest.mark.parametrize("dim", [2, 3])
def test_flat_padding_resists_uniform_normal_translation_like_a_bar(dim):
    thickness = 0.01
    roi = slab(dim, thickness=thickness)
    basis = padding_basis(roi, thicknesses=(0.5,))
    H = 0.5 * 1.0                                           # fraction of the median extent (1 m)
    base = f"-{'xyz'[dim - 1]}"
    shear = [f"{base}:{a}" for a in "xyz"[:dim - 1]]
    assert [g for _, g in basis.labels] == [base, "all"] + shear
    area = 1.0 * (thickness if dim == 2 else 1.0)
    delta = 1e-3
    u = np.zeros((basis.nodes.size, dim))
    u[:, -1] = delta
    for C, (_, g) in zip(basis.mats, basis.labels):
        f = (C @ u.ravel()).reshape(-1, dim)
        if g in shear:        # far face free in the normal direction: the padding translates, no force
            assert np.abs(f).max() <= 1e-12 * np.abs(C).max() * delta
            continue
        assert f[:, -1].sum() == pytest.approx(1.0 * area * delta / H, rel=1e-10)    # E = 1 Pa
        assert np.abs(f[:, :-1].sum(axis=0)).max() <= 1e-12 * np.abs(f).max()
    for C, g in zip(basis.mats[2:], shear):          # ... and resists only the tangential component it holds
        axis = "xyz".index(g[-1])
        for a in range(dim):
            t = np.zeros((basis.nodes.size, dim))
            t[:, a] = delta
            f = (C @ t.ravel()).reshape(-1, dim)
            if a == axis:
                assert f[:, a].sum() > 0.1 * area * delta / H      # a shear layer: of order G A delta / H
            else:
                assert np.abs(f).max() <= 1e-12 * np.abs(C).max() * delta


def padding_reference(roi, H, shear=None):
    """The padding's condensation onto the interface with its far face held (``shear = (group, axis)``:
    held only on that group's faces, in that component), by a dense inverse."""
    surf, iface = interface_surface(roi)
    faces, normals, F = surf.faces, surf.normals, surf.frame
    mesh, layers = padding_layer(surf, H)
    nu = float(np.median([roi.materials[int(k)].nu for k in roi.mesh.labels]))
    Q = np.kron(np.eye(mesh.n_nodes), F)                     # every padding DOF in the ROI frame's axes
    K = Q.T @ stiffness(mesh, {1: Material(1.0, nu)}, roi.plane, roi.thickness).toarray() @ Q
    m, d = iface.size, roi.dim
    moving = ~np.isin(iface, roi.fixed)
    far = np.ones((m, d), bool)
    if shear is not None:
        on_group = np.isin(np.arange(m), faces[face_groups(normals, F) == shear[0]])
        far[:] = False
        far[on_group, "xyz".index(shear[1])] = True
    held = np.concatenate([np.repeat(~moving[:, None], d, 1)] * layers + [far | ~moving[:, None]]).ravel()
    keep = node_dofs(np.flatnonzero(moving), d)
    inner = np.setdiff1d(np.flatnonzero(~held), keep)
    C = K[np.ix_(keep, keep)] - K[np.ix_(keep, inner)] @ np.linalg.solve(K[np.ix_(inner, inner)], K[np.ix_(inner, keep)])
    Q0 = np.kron(np.eye(int(moving.sum())), F)              # back to the global axes at the interface
    return iface[moving], Q0 @ C @ Q0.T


@pytest.mark.parametrize("case", [(2, "top"), (3, "top"), (2, "bottom"), (3, "bottom")],
                         ids=["2d-floating", "3d-floating", "2d-column", "3d-column"])
def test_basis_is_symmetric_psd_on_the_interface_and_matches_a_dense_condensation(case):
    roi = scene(*case).roi
    basis = padding_basis(roi, thicknesses=(0.5,))
    assert np.array_equal(basis.nodes, np.setdiff1d(interface_faces(roi)[0], roi.fixed))
    assert np.isin(basis.nodes, roi.interface).all()
    faces, normals, _ = interface_faces(roi)
    groups = sorted(set(face_groups(normals, interface_surface(roi)[0].frame).tolist()))
    free = ["free"] if np.isin(faces, roi.fixed).any() else []          # held only along the fixed nodes
    assert [g for _, g in basis.labels] == groups + ["all"] + free + shear_groups(groups, roi.dim)
    held = basis.mats[len(groups)]
    for C in basis.mats:
        assert np.abs(C - C.T).max() <= 1e-12 * np.abs(C).max()
        assert np.linalg.eigvalsh(C).min() >= -1e-10 * np.abs(C).max()
    extent = median_extent(roi)
    iface, ref = padding_reference(roi, 0.5 * extent)
    assert np.array_equal(iface, basis.nodes)
    assert rel_err(held, ref) <= 1e-9
    first = shear_groups(groups, roi.dim)[0]                 # a shear-held variant, condensed independently
    _, ref = padding_reference(roi, 0.5 * extent, tuple(first.split(":")))
    assert rel_err(basis.mats[[g for _, g in basis.labels].index(first)], ref) <= 1e-9
    assert np.linalg.eigvalsh(held).min() > 0                # held everywhere: resists every motion
    # holding only part of the far face is softer than holding all of it
    for C in basis.mats:
        assert np.linalg.eigvalsh(held - C).min() >= -1e-9 * np.abs(C).max()


def padded_roi(dim, where, seed=3):
    """A stand-alone ROI whose exterior really is a positive combination of its paddings."""
    sc = scene(dim, where)
    roi = RoiModel(sc.roi.mesh, MATS, sc.roi.fixed, sc.roi.interface)
    est = PaddingEstimator(roi, thicknesses=(0.5, 1.0))
    rng = np.random.default_rng(seed)
    w = np.zeros(len(est.basis.labels))
    w[rng.choice(w.size, 2, replace=False)] = rng.uniform(0.5, 2.0, 2) * 1e4
    truth = CoupledCompliance(est.basis.nodes, est.basis.matrix(w), dim)
    return roi, est, truth, RoiSolver(roi, truth), rng


@pytest.mark.parametrize("case", [(2, "top"), (3, "top"), (3, "bottom")], ids=["2d", "3d-floating", "3d-column"])
def test_padding_exterior_is_recovered_and_predicts_unobserved_palpations(case):
    roi, est, truth, solver, rng = padded_roi(*case)
    top = top_nodes(roi)
    top = top[~np.isin(top, roi.interface)]
    C = fitted(est, palpations(rng, solver, top[:1], roi.dim))          # one probe node, as in diff1
    assert isinstance(C, CoupledCompliance) and C.model == "coupled"
    assert np.array_equal(C.nodes, est.nodes) and np.isin(est.nodes, roi.interface).all()
    assert rel_err(C.coupled, truth.coupled) <= 1e-3
    assert C.min_eigenvalue() >= -1e-12 * np.abs(C.coupled).max()
    pred = RoiSolver(roi, C)
    for u, m in palpations(rng, solver, top[-1:], 2):      # as close as C itself (20-38 moduli, one probe)
        assert rel_err(pred.solve(nodes=m, values=u[m]), u) <= 1e-3


def test_estimates_stay_psd_and_solvable_on_adversarial_observations():
    roi, est, truth, solver, rng = padded_roi(3, "top")
    for kind in KINDS:
        est.reset()
        C = fitted(est, adversarial(kind, roi, solver, rng))
        scale = np.abs(C.coupled).max()
        assert np.all(np.isfinite(C.coupled)) and C.min_eigenvalue() >= -1e-12 * scale, kind
        u = RoiSolver(roi, C).solve(nodes=top_nodes(roi)[[2]], values=np.full((1, 3), 1e-3))
        assert np.all(np.isfinite(u)), kind


def test_streaming_state_round_trip_and_rejected_input_change_nothing():
    roi, est, truth, solver, rng = padded_roi(2, "top")
    obs = palpations(rng, solver, top_nodes(roi)[[1, 3]], 2)
    for u, m in obs:
        est.update(u, m)
    first = est.estimate()
    with pytest.raises(ObservationError):
        est.update(np.full((roi.mesh.n_nodes, 2), np.nan), obs[0][1])
    assert est.n_observations == len(obs)
    state = json.loads(json.dumps(est.state()))
    other = PaddingEstimator(roi, thicknesses=(0.5, 1.0))
    other.load_state(state)
    assert rel_err(other.estimate().coupled, first.coupled) <= 1e-9
    wrong = PaddingEstimator(roi, thicknesses=(0.25,))
    with pytest.raises(ValueError, match="thicknesses"):
        wrong.load_state(state)
    with pytest.raises(ValueError, match="lacks the field"):
        other.load_state({"estimator": "padding", "thicknesses": [0.5, 1.0]})
    assert rel_err(other.estimate().coupled, first.coupled) <= 1e-9
    est.reset()
    assert est.n_observations == 0
    with pytest.raises(ValueError, match="manipulated"):
        est.estimate()


def test_coupled_compliance_file_round_trip_and_validation(tmp_path):
    roi, est, truth, solver, rng = padded_roi(2, "top")
    path = tmp_path / "c.json"
    truth.save(path)
    back = Compliance.load(path)
    assert isinstance(back, CoupledCompliance) and np.array_equal(back.nodes, truth.nodes)
    assert np.array_equal(back.coupled, truth.coupled)
    f = np.zeros((roi.mesh.n_nodes, 2))
    f[top_nodes(roi), 1] = -1.0
    assert rel_err(RoiSolver(roi, back).solve(forces=f), solver.solve(forces=f)) <= 1e-12
    k = truth.nodes.size * 2
    with pytest.raises(ValueError, match=f"must be \\({k}, {k}\\)"):
        CoupledCompliance(truth.nodes, truth.coupled[:-1], 2)
    bad = truth.coupled.copy()
    bad[0, 1] += 1.0
    with pytest.raises(ValueError, match="not symmetric"):
        CoupledCompliance(truth.nodes, bad, 2)
    data = truth.to_dict()
    del data["matrix"]
    with pytest.raises(ValueError, match="'matrix'"):
        Compliance.from_dict(data)


def test_roi_without_interface_faces_is_a_clear_error():
    mesh = box_mesh([1.0, 1.0], [2, 2])
    roi = RoiModel(mesh, {1: Material(1e3, 0.3)}, mesh.node_sets["min1"], [4])   # one interior node
    with pytest.raises(ValueError, match="no interface faces"):
        padding_basis(roi)


def test_cached_basis_is_built_once_and_bounded():
    from cbc_ros.core.cbc.padding import _CACHED_BASES, cached_basis
    roi = RoiModel(scene(2, "top").roi.mesh, MATS, scene(2, "top").roi.fixed, scene(2, "top").roi.interface)
    first = cached_basis(roi, (0.5,))
    assert cached_basis(roi, (0.5,)) is first
    for k in range(2 * _CACHED_BASES):
        cached_basis(roi, (0.1 + 0.05 * k,))
    assert len(roi._padding_bases) == _CACHED_BASES


def test_interface_without_an_outward_direction_is_a_clear_error():
    """Two interface edges meeting at node 1 with opposite outward normals: node 1 has no outward direction."""
    points = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    surf = Surface(points, np.array([[0, 1], [1, 2]]), np.array([[0.0, 1.0], [0.0, -1.0]]), np.ones(2),
                   np.zeros(3, bool), np.eye(2))
    with pytest.raises(ValueError, match="interface point 1 point in opposite directions"):
        padding_layer(surf, 0.5)


def test_a_rotated_scene_gets_the_same_padding_layer_count_at_a_tie():
    """Issue 24, item 20: the layer count was ceil(thickness / spacing), and at an exact tie the rounding of a
    rotated scene's face sizes (3.0000000000000004 for 3) gave 4 layers where the unrotated one had 3, a
    basis 13-17 % apart; the count now allows a relative 1e-9."""
    from scipy.spatial.transform import Rotation
    from cbc_ros.core.fem.mesh import Mesh

    def layers(R):
        mesh = box_mesh([0.06, 0.06, 0.03], [6, 6, 3])
        bottom = mesh.node_sets["min2"]
        mesh = Mesh(mesh.points @ R.T, mesh.cells, mesh.labels, mesh.node_sets)
        roi = RoiModel(mesh, {1: Material(1.0e3, 0.3)}, [], bottom, "strain", 1.0)
        surf = interface_surface(roi)[0]
        spacing = float(np.median(np.sqrt(2.0 * surf.sizes)))
        return padding_layer(surf, 0.03)[1], 0.03 / spacing

    ratios = {}
    for seed in range(8):
        count, ratios[seed] = layers(Rotation.random(random_state=seed).as_matrix())
        assert count == 3, (seed, ratios[seed])
    assert any(r > 3 for r in ratios.values())                 # the tie is really hit from above
    assert layers(np.eye(3))[0] == 3
    surf = interface_surface(slab(3))[0]                        # spacing 1/3 m: a real excess still counts
    assert padding_layer(surf, 1.0 * (1 + 1e-6))[1] == 4 and padding_layer(surf, 1.0)[1] == 3
