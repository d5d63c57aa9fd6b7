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


def _write_with_unused(path, mesh, sets, at):
    """``mesh`` as a VTU with point-data node ``sets``, plus nodes no cell uses inserted before file nodes ``at``
    (so that every later node moves up); the first unused node is put into every set.  Returns their indices."""
    import meshio
    at = np.asarray(at)
    new = np.arange(mesh.n_nodes) + np.searchsorted(at, np.arange(mesh.n_nodes), side="right")
    unused = at + np.arange(at.size)
    points = np.zeros((mesh.n_nodes + at.size, mesh.dim))
    points[new], points[unused] = mesh.points, 1.0 + np.arange(at.size)[:, None]
    data = {}
    for name, nodes in sets.items():
        flag = np.zeros(len(points), np.uint8)
        flag[new[nodes]] = 1
        flag[unused[0]] = 1
        data[name] = flag
    meshio.write(path, meshio.Mesh(points, [("tetra", new[mesh.cells])], point_data=data))
    return unused


def test_unused_mesh_nodes_are_dropped_with_a_warning_and_the_numbering_follows(tmp_path, caplog):
    """Item 13 of issue 24: a mesh with nodes no cell uses stopped the scanner with "stiffness matrix is not
    positive definite ... held against rigid motion?" (the cause only a bare warning).  They are dropped with
    a warning naming them; the node sets, the ROI and the interface are those of the mesh without them."""
    import logging
    from cbc_ros.core.fem.mesh import box_mesh
    from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
    from cbc_ros.core.scene.config import roi_from_config
    box = {"roi_box": [0.01, 0.01, 0.02, 0.03, 0.03, 0.04], "fixed_sets": ["bottom"]}
    clean = box_mesh([0.04] * 3, [4] * 3)
    ref = scene_from_config(dict(box, box_lengths=[0.04] * 3, box_divisions=[4] * 3, fixed_sets=["min2"]))
    full = tmp_path / "full.vtu"
    unused = _write_with_unused(full, clean, {"bottom": clean.node_sets["min2"]}, [7, 40])
    with caplog.at_level(logging.WARNING, logger="cbc_ros.core.scene.config"):
        scene = scene_from_config(dict(box, mesh_file=str(full)))
    assert f"dropped 2 unused node(s) (no cell uses them): {unused.tolist()}" in caplog.text
    np.testing.assert_array_equal(scene.full.points, ref.full.points)
    np.testing.assert_array_equal(scene.fixed, ref.fixed)
    np.testing.assert_array_equal(scene.roi.mesh.points, ref.roi.mesh.points)
    np.testing.assert_array_equal(scene.roi.interface, ref.roi.interface)
    LinearSolver(scene.K_full, node_dofs(scene.fixed, 3))                # held: factorises
    roi = ref.roi
    part = tmp_path / "roi.vtu"
    _write_with_unused(part, roi.mesh, {"cut": roi.interface}, [0, roi.mesh.n_nodes])    # first and last
    alone = roi_from_config({"mesh_file": str(part), "roi_only": True, "interface_sets": ["cut"], "fixed_sets": []},
                            need_interface=True)
    np.testing.assert_array_equal(alone.mesh.points, roi.mesh.points)
    np.testing.assert_array_equal(alone.mesh.cells, roi.mesh.cells)
    np.testing.assert_array_equal(alone.interface, roi.interface)   # the unused node in the set: gone with it
