"""cbc_ros.core.scene.config (used by the nodes and the experiments; no ROS): config -> Scene, conventional BCs.

Palpation directions, noise and the needle load: test_core_interactions."""
from __future__ import annotations

import numpy as np
import pytest

from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.scene.config import conventional_boundary, scene_from_config
from cbc_ros.ros.runtime.params import resolve_mesh

PELVIS = {"mesh_file": str(resolve_mesh("pelvis.vtu")), "mesh_scale": 1e-3, "material_labels": [1, 2, 3],
          "youngs_modulus": [15e3, 20e3, 10e3], "poisson_ratio": [0.49] * 3, "fixed_sets": ["bone"],
          "roi_field": "roi"}


def test_roi_field_and_roi_box_select_the_same_cells():
    by_field = scene_from_config(PELVIS)
    box = [0.0415, 0.065, 0.0, 0.0895, 0.106, 0.076]                # meshes/README.md: the ROI box
    by_box = scene_from_config(dict(PELVIS, roi_field="", roi_box=box))
    np.testing.assert_array_equal(by_field.sub.cell_map, by_box.sub.cell_map)
    assert by_field.materials[2].E == 20e3 and by_field.full.points.max() < 0.2       # mm scaled to m


@pytest.mark.parametrize("change, words", [
    ({"mesh_sacle": 1.0}, "unknown scene key(s) ['mesh_sacle']"),
    ({"fixed_sets": ["floor"]}, "fixed_sets ['floor'] are not node sets"),
    ({"roi_box": [0.0, 0.1]}, "roi_box needs 6 numbers"),
    ({"youngs_modulus": [1e4, 2e4]}, "must be non-empty and of equal length"),
    ({"roi_box": [1.0, 1.0, 1.0, 2.0, 2.0, 2.0]}, "contains no cells"),
])
def test_bad_configuration_names_the_key(change, words):
    with pytest.raises(ValueError) as err:
        scene_from_config(change)
    assert words in str(err.value)


def test_conventional_boundaries_hold_what_they_say():
    roi = scene_from_config({}).roi                                   # the 3D phantom's ROI
    pts = roi.mesh.points
    f = np.zeros_like(pts)
    f[np.argmax(pts[:, 2] - np.abs(pts[:, 0] - 0.07) - np.abs(pts[:, 1] - 0.07))] = [0.01, 0.02, -0.05]
    bottom = conventional_boundary(roi, "bottom")
    assert np.allclose(pts[bottom["fixed"][0], 2], pts[:, 2].min()) and not bottom["normal"]
    u = RoiSolver(roi, **bottom).solve(forces=f)
    assert np.abs(u[bottom["fixed"][0]]).max() == 0 and np.abs(u).max() > 0
    allfix = conventional_boundary(roi, "all_fix")
    u = RoiSolver(roi, **allfix).solve(forces=f)
    for nodes, normal in allfix["normal"]:                            # side faces: no normal motion
        assert nodes.size and np.abs(u[nodes] @ normal).max() == 0
        assert np.isclose(np.abs(normal).max(), 1.0)                   # the box's own axes: the ROI's frame
        assert np.abs(u[nodes] - np.outer(u[nodes] @ normal, normal)).max() > 0
    pelvis = scene_from_config(PELVIS).roi
    held = conventional_boundary(pelvis, "all")["fixed"][0]
    skin = pelvis.mesh.node_sets["skin"]
    assert np.intersect1d(held, skin).size == 0
    assert np.array_equal(np.union1d(held, skin), np.union1d(pelvis.mesh.boundary_nodes(), skin))
    with pytest.raises(ValueError, match="unknown conventional boundary 'cbc'"):
        conventional_boundary(roi, "cbc")
