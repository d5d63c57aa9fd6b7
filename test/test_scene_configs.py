"""The shipped parameter files (config/*.yaml): every key is a parameter of a node, every scene builds.

The fine variants (issue: resolution studies) keep the body, ROI and palpation of their coarse files; the
slender bodies' files (issue 20) build the experiments' scenes.
"""
from __future__ import annotations

import numpy as np
import pytest

from cbc_ros.core.scene.config import roi_from_config, scene_from_config
from cbc_ros.experiments import scenes as experiments
from cbc_ros.ros.nodes import estimator_node, scanner_node, server_node
from cbc_ros.ros.nodes.scanner_node import probe_nodes
from cbc_ros.ros.runtime.params import SCENE, config_file, read_params_file, resolve_mesh, scene_config

CONFIGS = sorted(p.name for p in config_file("phantom3d.yaml").parent.glob("*.yaml"))
DECLARED = {s.name for s in SCENE + estimator_node.PARAMS + server_node.PARAMS + scanner_node.PARAMS}


@pytest.mark.parametrize("name", CONFIGS)
def test_every_key_is_a_node_parameter(name):
    values = read_params_file(config_file(name))
    assert set(values) <= DECLARED, sorted(set(values) - DECLARED)


def _scene(name):
    return scene_from_config(scene_config(read_params_file(config_file(name))))


def test_fine_phantom_is_the_phantom_at_half_the_spacing():
    coarse, fine = _scene("phantom3d.yaml"), _scene("phantom3d_fine.yaml")
    assert fine.full.n_nodes == 29 * 29 * 33 and fine.full.n_dofs == 83259
    assert fine.roi.mesh.n_nodes == 13 * 13 * 17 == 2873
    for s in (coarse, fine):                  # same body and ROI box
        assert np.allclose(s.full.points.max(axis=0), [0.14, 0.14, 0.16])
        assert np.allclose(s.roi.mesh.points.min(axis=0), [0.04, 0.04, 0.08])
        assert np.allclose(s.roi.mesh.points.max(axis=0), [0.10, 0.10, 0.16])
    # interface: the ROI's bottom and side faces (the top face's inner 11 x 11 nodes are free skin)
    assert fine.roi.interface.size == 2873 - 11 * 11 * 15 - 11 * 11
    a, b = (read_params_file(config_file(n)) for n in ("phantom3d.yaml", "phantom3d_fine.yaml"))
    differ = {k for k in a.keys() | b.keys() if a.get(k) != b.get(k)}
    assert differ == {"scene.box_divisions", "state_file"}


def test_fine_pelvis_is_the_pelvis_with_more_nodes():
    coarse, fine = _scene("pelvis.yaml"), _scene("pelvis_fine.yaml")
    assert 2.5 < fine.full.n_nodes / coarse.full.n_nodes < 3.5
    assert set(fine.full.node_sets) == set(coarse.full.node_sets)
    assert np.array_equal(np.unique(fine.full.labels), np.unique(coarse.full.labels))
    lo, hi = coarse.roi.mesh.points.min(axis=0), coarse.roi.mesh.points.max(axis=0)
    np.testing.assert_allclose(fine.roi.mesh.points.min(axis=0), lo, atol=1e-9)   # the same ROI box
    np.testing.assert_allclose(fine.roi.mesh.points.max(axis=0), hi, atol=1e-9)
    assert fine.roi.fixed.size > coarse.roi.fixed.size > 0              # the ROI touches the pubic arch
    exp = experiments.pelvis(mesh_path=resolve_mesh("pelvis_fine.vtu"))
    assert exp.roi.mesh.n_nodes == fine.roi.mesh.n_nodes and exp.probe_surface.size > 0
    np.testing.assert_array_equal(exp.scene.sub.cell_map, fine.sub.cell_map)


@pytest.mark.parametrize("name, height", [("slender", 0.30), ("stalk", 0.16)])
def test_slender_body_files_are_the_experiment_scenes(name, height):
    """config/<body>.yaml builds the experiments' scene: same ROI cells, foot held, the palpation at the ROI
    top's centre with d0 = 0.3 % of the body's height; <body>_roi.yaml the same ROI model alone."""
    values = read_params_file(config_file(f"{name}.yaml"))
    scene, exp = _scene(f"{name}.yaml"), getattr(experiments, name)()
    np.testing.assert_array_equal(scene.sub.cell_map, exp.scene.sub.cell_map)
    np.testing.assert_array_equal(scene.fixed, exp.scene.fixed)
    assert np.allclose(scene.full.points[scene.fixed, 2], 0.0) and scene.roi.fixed.size == 0
    assert np.ptp(scene.full.points[:, 2]) == pytest.approx(height)
    assert values["palpation_magnitude"] == pytest.approx(exp.d0) == pytest.approx(0.003 * height)
    probe = scene.sub.full_to_sub[probe_nodes(scene, values["palpation_points"])[0]]
    assert probe in exp.probe_surface
    roi_pts = scene.roi.mesh.points
    centre = np.append(0.5 * (roi_pts[:, :2].min(axis=0) + roi_pts[:, :2].max(axis=0)), height)
    assert np.linalg.norm(roi_pts[probe] - centre) < 0.006                  # within a cell of the centre
    alone = roi_from_config(scene_config(read_params_file(config_file(f"{name}_roi.yaml"))))
    np.testing.assert_array_equal(alone.interface, scene.roi.interface)
    used = np.unique(scene.roi.mesh.labels).tolist()                         # stalk_roi.yaml lists no stalk
    assert alone.interface.size > 0 and alone.materials == {k: scene.roi.materials[k] for k in used}
