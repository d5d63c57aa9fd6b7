"""ROI-only configurations (config/*_roi.yaml on meshes/*_roi.vtu) against the full-mesh ones they were cut from.

The ROI files keep the full configuration's ROI numbering, so the ROI model, its interface, every estimate
from the same observations and every answer must be the same, bit for bit: the two configurations are
compared with each other, never with stored numbers.  Observations come from the full model, as the
phantom scanner makes them.
"""
from __future__ import annotations

import re

import numpy as np
import pytest

from cbc_ros.core.cbc import registry
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
from cbc_ros.core.scene.config import CONVENTIONAL, conventional_boundary, roi_from_config, scene_from_config
from cbc_ros.core.scene.interactions import palpation_directions
from cbc_ros.ros.nodes.scanner_node import probe_nodes
from cbc_ros.ros.runtime.params import config_file, read_params_file, scene_config

PAIRS = {"phantom2d": ("phantom2d.yaml", "phantom2d_roi.yaml", "top"),
         "phantom3d": ("phantom3d.yaml", "phantom3d_roi.yaml", "max2"),
         "pelvis": ("pelvis.yaml", "pelvis_roi.yaml", "skin"),
         "slender": ("slender.yaml", "slender_roi.yaml", "top"),
         "stalk": ("stalk.yaml", "stalk_roi.yaml", "top")}
# every estimator on the 2D phantom; the paper's and the default one on the pelvis and the slender bodies
# (their interfaces are small: about 2 s each); on the 3D phantom (whose
# padding basis takes the longest to build) the paper's and the output-error fit of the same springs
ESTIMATORS = {"phantom2d": sorted(registry.ESTIMATORS), "phantom3d": ["paper_diag", "oe_diag"],
              "pelvis": ["paper_diag", registry.DEFAULT], "slender": ["paper_diag", registry.DEFAULT],
              "stalk": ["paper_diag", registry.DEFAULT]}


def _values(name):
    return read_params_file(config_file(name))


@pytest.fixture(scope="module", params=sorted(PAIRS))
def pair(request):
    full_file, roi_file, free = PAIRS[request.param]
    full, values = scene_from_config(scene_config(_values(full_file))), _values(full_file)
    alone = roi_from_config(scene_config(_values(roi_file)), need_interface=True)
    return request.param, full, alone, values, free


def _observations(scene, values, count=3):
    """Palpations of the full model as the scanner makes them: (u_roi, [probe]) per scan."""
    d = scene.dim
    solver = LinearSolver(scene.K_full, node_dofs(scene.fixed, d))
    probe = probe_nodes(scene, values["palpation_points"])[0]
    obs = []
    for direction in palpation_directions(d, values["palpation_grid"])[:count]:
        value = values["palpation_magnitude"] * direction
        u = solver.solve(extra_dofs=node_dofs([probe], d), extra_values=value)[0].reshape(-1, d)
        obs.append((u[scene.sub.node_map], [int(scene.sub.full_to_sub[probe])]))
    return obs


def test_the_roi_model_is_the_same(pair):
    name, full, alone, _, _ = pair
    roi = full.roi
    for a, b in ((roi.mesh.points, alone.mesh.points), (roi.mesh.cells, alone.mesh.cells),
                 (roi.mesh.labels, alone.mesh.labels), (roi.fixed, alone.fixed), (roi.interface, alone.interface)):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    assert all(np.array_equal(roi.classes[k], alone.classes[k]) for k in roi.classes)
    assert roi.interface.size > 0 and (roi.K != alone.K).nnz == 0
    used = np.unique(roi.mesh.labels).tolist()               # pelvis_roi.yaml lists no bladder: no ROI cell
    assert {k: roi.materials[k] for k in used} == alone.materials
    assert (roi.plane, roi.thickness) == (alone.plane, alone.thickness) and np.array_equal(roi.up, alone.up)
    for key, nodes in roi.mesh.node_sets.items():             # the file keeps the sets with ROI nodes
        if nodes.size:
            assert np.array_equal(nodes, alone.mesh.node_sets[key]), key


def test_estimates_and_answers_are_the_same(pair):
    name, full, alone, values, _ = pair
    obs = _observations(full, values)
    rng = np.random.default_rng(0)
    forces = np.zeros((alone.mesh.n_nodes, alone.dim))
    free = alone.classes["surface"]
    forces[free[rng.choice(free.size, 3, replace=False)]] = rng.normal(scale=0.05, size=(3, alone.dim))
    for est_name in ESTIMATORS[name]:
        estimators = [registry.make_estimator(est_name, roi) for roi in (full.roi, alone)]
        for est in estimators:
            for u, manipulated in obs:
                est.update(u, manipulated)
        a, b = (est.estimate() for est in estimators)
        assert a.to_dict() == b.to_dict(), est_name
        ua, ub = (RoiSolver(roi, c).solve(forces=forces) for roi, c in ((full.roi, a), (alone, b)))
        assert np.array_equal(ua, ub) and np.abs(ua).max() > 0, est_name


def test_conventional_boundaries_are_the_same(pair):
    name, full, alone, _, free = pair
    forces = np.zeros((alone.mesh.n_nodes, alone.dim))
    forces[alone.classes["surface"][0], -1] = -0.05
    for bc in CONVENTIONAL:
        if bc == "only_bone" and alone.fixed.size == 0:
            continue                                          # nothing holds the ROI: singular by design
        try:
            a, b = (conventional_boundary(roi, bc, free) for roi in (full.roi, alone))
        except ValueError as exc:                             # e.g. the pelvis' ROI has no interface face below
            with pytest.raises(ValueError, match=re.escape(str(exc))):
                conventional_boundary(alone, bc, free)
            continue
        assert all(np.array_equal(x, y) for x, y in zip(a["fixed"], b["fixed"]))
        assert all(np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) for x, y in zip(a["normal"], b["normal"]))
        ua, ub = (RoiSolver(roi, **kw).solve(forces=forces) for roi, kw in ((full.roi, a), (alone, b)))
        assert np.array_equal(ua, ub), bc
