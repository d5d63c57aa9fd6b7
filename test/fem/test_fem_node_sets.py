"""Node sets from the configuration (cbc_ros.core.fem.node_sets) and the ROI-only scene's checks at start-up."""
from __future__ import annotations

import meshio
import numpy as np
import pytest

from cbc_ros.core.fem.mesh import box_mesh
from cbc_ros.core.fem.node_sets import with_node_sets
from cbc_ros.core.scene.config import roi_from_config, scene_from_config
from cbc_ros.ros.runtime.params import resolve_mesh

ROI3D = str(resolve_mesh("phantom3d_roi.vtu"))           # metres; ROI box [0.04, 0.10]^2 x [0.08, 0.16]
CUT = ["cut: halfspace -1 0 0 -0.04", "cut: halfspace 1 0 0 0.10", "cut: halfspace 0 -1 0 -0.04",
       "cut: halfspace 0 1 0 0.10", "cut: halfspace 0 0 -1 -0.08"]
ROI_ONLY = {"mesh_file": ROI3D, "roi_only": True, "fixed_sets": [], "interface_sets": ["interface"]}


def test_geometric_selectors_pick_boundary_nodes():
    mesh = box_mesh([0.04, 0.04, 0.04], [4, 4, 4])
    out = with_node_sets(mesh, ["lid: box 0 0 0.04 0.04 0.04 0.04", "low: halfspace 0 0 -2 -0.02",
                                "ball: sphere 0.02 0.02 0.02 0.035", "all: boundary", "rim: set lid",
                                "rim: not box 0.005 0.005 0 0.035 0.035 0.04"])
    z, bnd = mesh.points[:, 2], mesh.boundary_nodes()
    assert np.array_equal(out.node_sets["lid"], mesh.node_sets["max2"])
    assert np.array_equal(out.node_sets["low"], np.intersect1d(bnd, np.flatnonzero(z <= 0.01 + 1e-12)))
    assert np.array_equal(out.node_sets["all"], bnd)
    assert np.array_equal(out.node_sets["ball"], bnd), "every boundary node and no interior one"
    rim = mesh.points[out.node_sets["rim"]]
    assert rim.shape[0] == 16 and np.all(z[out.node_sets["rim"]] == 0.04)
    assert np.all((np.abs(rim[:, 0] - 0.02) > 0.015) | (np.abs(rim[:, 1] - 0.02) > 0.015))
    assert "lid" not in mesh.node_sets, "the mesh given is not changed"


def test_halfspaces_give_the_interface_the_file_carries():
    cfg = dict(ROI_ONLY, node_sets=CUT, interface_sets=["cut"])
    by_selectors, by_file = roi_from_config(cfg), roi_from_config(ROI_ONLY)
    assert np.array_equal(by_selectors.interface, by_file.interface) and by_file.interface.size


def test_facet_and_point_data_selectors_read_the_file(tmp_path):
    full = box_mesh([0.02, 0.02, 0.02], [2, 2, 2])
    bottom = full.boundary_facets()[np.all(full.points[full.boundary_facets()][:, :, 2] == 0, axis=1)]
    path = tmp_path / "labelled.vtu"
    meshio.write(path, meshio.Mesh(full.points, [("tetra", full.cells), ("triangle", bottom)],
                                   point_data={"zone": (full.points[:, 0] > 0.015).astype(np.int32) * 4},
                                   cell_data={"bc": [np.zeros(len(full.cells), int), np.full(len(bottom), 3)]}))
    cfg = {"mesh_file": str(path), "roi_only": True, "fixed_sets": ["floor"], "interface_sets": ["side"],
           "node_sets": ["floor: facets bc 3", "side: point_data zone 4"], "roi_box": [0] * 6}
    roi = roi_from_config(cfg)
    assert np.array_equal(roi.fixed, np.flatnonzero(full.points[:, 2] == 0))
    assert np.array_equal(roi.interface, np.setdiff1d(np.flatnonzero(full.points[:, 0] > 0.015), roi.fixed))


@pytest.mark.parametrize("entries, words", [
    (["top box 0 0 0 1 1 1"], "is not 'NAME: KIND ARGS...'"),
    (["top: cube 0 0 0 1 1 1"], "got name 'top' and kind 'cube'"),
    (["top: box 0 0 0 1 1"], "'box' in 3D (lo then hi) needs 6 numbers, got 5"),
    (["top: sphere 0 0 zero 1"], "needs numbers, got ['0', '0', 'zero', '1']"),
    (["top: halfspace 0 0 0 1"], "needs a nonzero normal"),
    (["top: box 1 1 1 0 0 0"], "exceeds hi"),
    (["top: set skin"], "unknown ['skin']"),
    (["top: facets gmsh:physical 1"], "reads the mesh file, and this mesh is built in code"),
    (["top: box 5 5 5 6 6 6"], "node set(s) ['top'] select no nodes"),
    (["min2: boundary"], "already has a node set 'min2'"),
])
def test_selector_mistakes_name_the_entry(entries, words):
    with pytest.raises(ValueError) as err:
        with_node_sets(box_mesh([1, 1, 1], [1, 1, 1]), entries)
    assert words in str(err.value) and "scene.node_sets" in str(err.value)


@pytest.mark.parametrize("change, words", [
    ({"interface_sets": ["interfaec"]}, "interface_sets ['interfaec'] are not node sets of the mesh"),
    ({"fixed_sets": ["bone"]}, "fixed_sets ['bone'] are not node sets"),
    ({"node_sets": ["none: point_data max2 7"], "interface_sets": ["none"]}, "['none'] select no nodes"),
    ({"interface_sets": []}, "scene.roi_only needs scene.interface_sets"),
    ({"roi_field": "roi"}, "selects an ROI in a full model"),
    ({"node_sets": ["deep: sphere 0.07 0.07 0.12 0.011"], "interface_sets": ["deep"]}, "no node"),
])
def test_roi_only_mistakes_stop_start_up_naming_the_set(change, words):
    with pytest.raises(ValueError) as err:
        roi_from_config(dict(ROI_ONLY, **change))
    assert words in str(err.value)


def test_interface_must_lie_on_the_boundary_and_a_cbc_needs_one(tmp_path):
    roi = roi_from_config(ROI_ONLY)
    inner = np.setdiff1d(np.arange(roi.mesh.n_nodes), roi.mesh.boundary_nodes())
    flag = np.zeros(roi.mesh.n_nodes, np.uint8)
    flag[inner[:3]] = 1
    m = meshio.read(ROI3D)
    m.point_data["inner"] = flag
    path = tmp_path / "inner.vtu"
    m.write(path)
    with pytest.raises(ValueError, match="hold 3 node.s. off the mesh boundary"):
        roi_from_config(dict(ROI_ONLY, mesh_file=str(path), interface_sets=["inner"]))
    whole = {"box_lengths": [0.02] * 3, "box_divisions": [2] * 3, "roi_box": [0, 0, 0, 0.02, 0.02, 0.02]}
    assert roi_from_config(whole).interface.size == 0                  # fine for a conventional boundary
    with pytest.raises(ValueError, match="no cell of the full model lies outside the ROI; for an ROI mesh alone"):
        roi_from_config(whole, need_interface=True)
    with pytest.raises(ValueError, match="hold only fixed nodes"):
        roi_from_config(dict(ROI_ONLY, fixed_sets=["interface"]), need_interface=True)


def test_the_scanner_needs_the_full_model():
    with pytest.raises(ValueError, match="scene.roi_only is true: the mesh is an ROI model alone"):
        scene_from_config(ROI_ONLY)
    with pytest.raises(ValueError, match="interface_sets .'interface'. needs scene.roi_only"):
        scene_from_config({"interface_sets": ["interface"]})


def test_a_gmsh_file_with_physical_surfaces_and_volumes(tmp_path):
    full = box_mesh([0.02, 0.02, 0.02], [2, 2, 2])
    facets = full.boundary_facets()
    low = np.all(full.points[facets][:, :, 2] == 0, axis=1)
    zone = (full.points[full.cells].mean(axis=1)[:, 0] > 0.01).astype(int) + 5     # labels 5 and 6
    m = meshio.Mesh(full.points, [("tetra", full.cells), ("triangle", facets[low]), ("triangle", facets[~low])],
                    cell_data={"gmsh:physical": [zone, np.full(low.sum(), 11), np.full((~low).sum(), 12)],
                               "gmsh:geometrical": [np.ones(len(full.cells), int), np.ones(low.sum(), int),
                                                    np.full((~low).sum(), 2)]})
    path = tmp_path / "third_party.msh"
    meshio.write(path, m, file_format="gmsh22", binary=False)
    cfg = {"mesh_file": str(path), "roi_only": True, "material_labels": [5, 6],
           "youngs_modulus": [1e4, 2e4], "poisson_ratio": [0.45, 0.49],
           "node_sets": ["held: facets gmsh:physical 11", "cut: facets gmsh:physical 12"],
           "fixed_sets": ["held"], "interface_sets": ["cut"]}
    roi = roi_from_config(cfg, need_interface=True)
    assert np.array_equal(roi.fixed, np.flatnonzero(full.points[:, 2] == 0))
    assert np.array_equal(roi.interface, np.setdiff1d(full.boundary_nodes(), roi.fixed))
    assert np.array_equal(roi.mesh.labels, zone) and roi.materials[6].E == 2e4
    with pytest.raises(ValueError, match=r"label\(s\) \[6\] have no material"):
        roi_from_config(dict(cfg, material_labels=[5], youngs_modulus=[1e4], poisson_ratio=[0.45]))
    with pytest.raises(ValueError, match=r"label\(s\) \[1\] have no material"):     # the volume's entity tag
        roi_from_config(dict(cfg, label_field="gmsh:geometrical"))
    with pytest.raises(ValueError, match=r"no cell data field 'zone'"):
        roi_from_config(dict(cfg, label_field="zone"))
