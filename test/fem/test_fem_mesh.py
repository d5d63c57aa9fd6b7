"""Meshes: structured generation, validation errors (each one provoked), and meshio file round trips."""
import logging
import re

import meshio
import numpy as np
import pytest

from cbc_ros.core.fem.assembly import stiffness
from cbc_ros.core.fem.mesh import (Mesh, MeshError, box_mesh, drop_unused_nodes, orient_cells, signed_volumes,
                                   validate_mesh)
from cbc_ros.core.fem.mesh_io import load_mesh

UNIT_TRI = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
UNIT_TET = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])


def two_triangles():
    return Mesh(UNIT_TRI.copy(), np.array([[0, 1, 2], [1, 3, 2]]))


def two_tets():
    cells = orient_cells(UNIT_TET, np.array([[0, 1, 2, 3], [1, 2, 3, 4]]))
    return Mesh(UNIT_TET.copy(), cells)


# --- box_mesh ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("lengths,div", [((2.0, 0.5), (6, 3)), ((1.0, 2.0, 0.5), (3, 4, 2))])
@pytest.mark.parametrize("perturb", [0.0, 0.2])
def test_box_mesh_fills_the_box_conformingly(lengths, div, perturb):
    mesh = box_mesh(lengths, div, origin=np.full(len(lengths), -0.25), perturb=perturb, seed=4)
    validate_mesh(mesh)
    dim = len(lengths)
    vol = signed_volumes(mesh.points, mesh.cells)
    assert np.all(vol > 0)
    assert vol.sum() == pytest.approx(np.prod(lengths), rel=1e-12)
    assert len(mesh.cells) == np.prod(div) * (2 if dim == 2 else 6)
    # Conforming: every interior facet is shared by exactly two cells, so the boundary facets have the
    # measure of the box surface (a hanging facet would add to it).
    faces = mesh.points[mesh.boundary_facets()]
    if dim == 2:
        surface = np.linalg.norm(faces[:, 1] - faces[:, 0], axis=1).sum()
        assert surface == pytest.approx(2 * sum(lengths), rel=1e-12)
    else:
        surface = 0.5 * np.linalg.norm(np.cross(faces[:, 1] - faces[:, 0], faces[:, 2] - faces[:, 0]), axis=1).sum()
        l0, l1, l2 = lengths
        assert surface == pytest.approx(2 * (l0 * l1 + l1 * l2 + l0 * l2), rel=1e-12)
    for a in range(dim):
        lo, hi = mesh.node_sets[f"min{a}"], mesh.node_sets[f"max{a}"]
        assert np.all(mesh.points[lo, a] == -0.25) and np.all(mesh.points[hi, a] == -0.25 + lengths[a])
        n_face = np.prod([d + 1 for i, d in enumerate(div) if i != a])
        assert lo.size == hi.size == n_face
    assert np.array_equal(np.unique(np.concatenate(list(mesh.node_sets.values()))), mesh.boundary_nodes())


def test_box_mesh_perturbation_moves_only_interior_nodes():
    flat, moved = box_mesh((1, 1, 1), (4, 4, 4)), box_mesh((1, 1, 1), (4, 4, 4), perturb=0.2, seed=1)
    shift = np.abs(moved.points - flat.points).max(axis=1)
    boundary = flat.boundary_nodes()
    assert np.all(shift[boundary] == 0)
    interior = np.setdiff1d(np.arange(flat.n_nodes), boundary)
    assert np.all(shift[interior] > 0) and shift.max() <= 0.2 * 0.25


# --- validate_mesh: every error --------------------------------------------------------------------

def test_validate_accepts_good_meshes(caplog):
    with caplog.at_level(logging.WARNING, logger="cbc_ros.core.fem.mesh"):
        validate_mesh(two_triangles(), {1: (1.0, 0.3)})
        validate_mesh(two_tets())
    assert not caplog.records


def test_points_must_be_2d_or_3d():
    with pytest.raises(MeshError, match=re.escape("points must be (n, 2) or (n, 3), got shape (3, 4)")):
        validate_mesh(Mesh(np.zeros((3, 4)), np.array([[0, 1, 2]])))


def test_cells_must_match_dimension():
    with pytest.raises(MeshError, match=re.escape("2D mesh needs cells with 3 nodes, got shape (1, 4)")):
        validate_mesh(Mesh(UNIT_TRI, np.array([[0, 1, 2, 3]])))


def test_mesh_needs_cells():
    with pytest.raises(MeshError, match="no cells"):
        validate_mesh(Mesh(UNIT_TRI, np.zeros((0, 3), np.int64)))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_coordinates_name_the_node(bad):
    mesh = two_tets()
    mesh.points[3, 1] = bad
    with pytest.raises(MeshError, match=rf"node 3 has non-finite coordinates \[0\.0, {bad}, 1\.0\] \(1 such"):
        validate_mesh(mesh)


@pytest.mark.parametrize("node", [-1, 4])
def test_out_of_range_connectivity_names_the_element(node):
    mesh = two_triangles()
    mesh.cells[1, 2] = node
    with pytest.raises(MeshError, match=rf"element 1 references node\(s\) out of range \[0, 4\): \[1, 3, {node}\]"):
        validate_mesh(mesh)


def test_repeated_node_names_the_element():
    mesh = two_tets()
    mesh.cells[1] = [1, 2, 2, 4]
    with pytest.raises(MeshError, match=re.escape("element 1 repeats a node: [1, 2, 2, 4]")):
        validate_mesh(mesh)


def test_label_count_must_match():
    mesh = two_triangles()
    mesh.labels = np.array([1])
    with pytest.raises(MeshError, match="1 labels for 2 cells"):
        validate_mesh(mesh)


@pytest.mark.parametrize("make,swap,volume", [(two_triangles, (1, 2), "-0.5"), (two_tets, (0, 1), "-0.333333")])
def test_inverted_element_reports_signed_volume(make, swap, volume):
    mesh = make()
    i, j = swap
    mesh.cells[1, [i, j]] = mesh.cells[1, [j, i]]
    with pytest.raises(MeshError, match=rf"element 1 is inverted: signed volume {volume} \(1 inverted"):
        validate_mesh(mesh)
    with pytest.raises(MeshError, match="element 1 has non-positive signed volume"):
        stiffness(mesh, {1: (1.0, 0.3)})


@pytest.mark.parametrize("make", [two_triangles, two_tets])
def test_degenerate_element_is_named(make):
    mesh = make()
    last = mesh.cells[1, -1]
    first = mesh.cells[1, :-1]
    mesh.points[last] = mesh.points[first[:2]].mean(axis=0)   # onto an edge of element 1: zero measure
    with pytest.raises(MeshError, match=r"element 1 is degenerate: signed volume [-0-9.e]+ \(1 degenerate"):
        validate_mesh(mesh)


def test_node_set_out_of_range():
    mesh = two_triangles()
    mesh.node_sets["clamp"] = np.array([0, 7])
    with pytest.raises(MeshError, match=re.escape("node set 'clamp' has indices outside [0, 4)")):
        validate_mesh(mesh)


def test_label_without_material_is_named_in_validate_and_assembly():
    mesh = box_mesh((1, 1), (2, 2))
    mesh.labels[5:] = 7
    mesh.labels[6:] = 9
    for call in (lambda: validate_mesh(mesh, {1: (1.0, 0.3)}), lambda: stiffness(mesh, {1: (1.0, 0.3)})):
        with pytest.raises(MeshError, match=re.escape("label(s) [7, 9] have no material (first at element 5)")):
            call()


def test_unused_nodes_are_reported(caplog):
    mesh = two_triangles()
    mesh.points = np.vstack([mesh.points, [[5.0, 5.0], [6.0, 6.0]]])
    with caplog.at_level(logging.WARNING, logger="cbc_ros.core.fem.mesh"):
        validate_mesh(mesh)
    assert [r.getMessage() for r in caplog.records] == [
        "mesh has 2 unused node(s) (not referenced by any cell): [4, 5]; they have no stiffness, drop them "
        "(drop_unused_nodes)"]


def test_dropping_unused_nodes_renumbers_cells_and_node_sets():
    mesh = two_triangles()
    mesh = Mesh(np.insert(mesh.points, 1, [[5.0, 5.0]], axis=0), np.where(mesh.cells >= 1, mesh.cells + 1, 0),
                None, {"a": [1, 2, 4], "b": [1]})
    kept, unused = drop_unused_nodes(mesh)
    assert unused.tolist() == [1]
    np.testing.assert_array_equal(kept.points, two_triangles().points)
    np.testing.assert_array_equal(kept.cells, two_triangles().cells)
    assert kept.node_sets["a"].tolist() == [1, 3] and kept.node_sets["b"].size == 0
    assert drop_unused_nodes(kept)[0] is kept


# --- load_mesh --------------------------------------------------------------------------------------

def test_vtu_round_trip_with_materials_node_sets_and_mm(tmp_path):
    mesh = box_mesh((40.0, 20.0, 10.0), (4, 2, 1), perturb=0.1)              # millimetres
    mat = np.where(mesh.points[mesh.cells].mean(axis=1)[:, 0] < 20.0, 3, 5)
    fixed = np.zeros(mesh.n_nodes, np.int32)
    fixed[mesh.node_sets["min2"]] = 1
    flag = np.zeros(mesh.n_nodes, np.uint8)
    flag[[0, 3]] = True
    path = tmp_path / "box.vtu"
    meshio.write(path, meshio.Mesh(mesh.points, [("tetra", mesh.cells)], cell_data={"material": [mat]},
                                   point_data={"bottom": fixed, "probe": flag, "temperature": np.ones(mesh.n_nodes)}))
    back = load_mesh(path, scale=1e-3)
    assert back.dim == 3
    assert np.allclose(back.points, mesh.points * 1e-3, rtol=1e-15, atol=0)
    assert np.array_equal(back.cells, mesh.cells) and np.array_equal(back.labels, mat)
    assert set(back.node_sets) == {"bottom", "probe"}                       # float point data is not a set
    assert np.array_equal(back.node_sets["bottom"], mesh.node_sets["min2"])
    assert np.array_equal(back.node_sets["probe"], [0, 3])
    assert np.array_equal(load_mesh(path, label_key="material").labels, mat)
    with pytest.raises(MeshError, match=r"no cell data field 'gmsh:physical' \(have \['material'\]\)"):
        load_mesh(path, label_key="gmsh:physical")


def test_2d_triangles_with_constant_z_load_as_2d(tmp_path):
    mesh = box_mesh((3.0, 2.0), (3, 2))
    pts = np.column_stack([mesh.points, np.full(mesh.n_nodes, 7.0)])
    meshio.write(tmp_path / "flat.vtu", meshio.Mesh(pts, [("triangle", mesh.cells)]))
    back = load_mesh(tmp_path / "flat.vtu")
    assert back.dim == 2 and np.array_equal(back.points, mesh.points) and np.all(back.labels == 1)


def test_gmsh_round_trip_names_lower_dimensional_groups(tmp_path):
    mesh = box_mesh((10.0, 10.0, 10.0), (2, 2, 2))
    centre = mesh.points[mesh.cells].mean(axis=1)
    vol_tag = np.where(centre[:, 2] < 5.0, 1, 2)
    bottom = mesh.boundary_facets()
    bottom = bottom[np.all(mesh.points[bottom][:, :, 2] == 0.0, axis=1)]
    probe_line = np.array([[0, 1]])
    # Physical tags repeat across dimensions (volume 1 and surface 1), as gmsh allows.
    field_data = {"bottom": np.array([1, 2]), "soft": np.array([1, 3]), "hard": np.array([2, 3]),
                  "probe": np.array([4, 1])}
    m = meshio.Mesh(mesh.points, [("tetra", mesh.cells), ("triangle", bottom), ("line", probe_line)],
                    cell_data={"gmsh:physical": [vol_tag, np.ones(len(bottom), int), np.array([4])],
                               "gmsh:geometrical": [vol_tag, np.ones(len(bottom), int), np.array([1])]},
                    field_data=field_data)
    path = tmp_path / "box.msh"
    meshio.write(path, m, file_format="gmsh22", binary=False)
    back = load_mesh(path, scale=1e-3)
    assert back.cells.shape == mesh.cells.shape                # tetra wins; triangles are facets
    assert np.array_equal(back.labels, vol_tag)
    assert np.allclose(back.points, mesh.points * 1e-3, rtol=1e-15, atol=0)
    assert np.array_equal(back.node_sets["bottom"], mesh.node_sets["min2"])
    assert np.array_equal(back.node_sets["probe"], [0, 1])
    assert "soft" not in back.node_sets and "hard" not in back.node_sets


@pytest.mark.parametrize("cell_type,cells", [("quad", [[0, 1, 3, 2]]),
                                             ("hexahedron", [[0, 1, 3, 2, 4, 5, 7, 6]])])
def test_unsupported_cell_types_are_named(tmp_path, cell_type, cells):
    pts = np.stack(np.meshgrid([0.0, 1.0], [0.0, 1.0], [0.0, 1.0], indexing="ij"), -1).reshape(-1, 3)
    path = tmp_path / "bad.vtu"
    meshio.write(path, meshio.Mesh(pts if cell_type == "hexahedron" else pts[:4], [(cell_type, np.array(cells))]))
    with pytest.raises(MeshError, match=rf"unsupported cell types \['{cell_type}'\]; need first-order"):
        load_mesh(path)


def test_mixed_triangle_and_quad_is_rejected(tmp_path):
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0]])
    path = tmp_path / "mixed.vtu"
    meshio.write(path, meshio.Mesh(pts, [("triangle", np.array([[1, 4, 2]])), ("quad", np.array([[0, 1, 2, 3]]))]))
    with pytest.raises(MeshError, match=r"unsupported cell types \['quad'\]"):
        load_mesh(path)


def test_second_order_tetra_is_rejected(tmp_path):
    pts = np.random.default_rng(0).uniform(size=(10, 3))
    path = tmp_path / "tet10.vtu"
    meshio.write(path, meshio.Mesh(pts, [("tetra10", np.arange(10)[None])]))
    with pytest.raises(MeshError, match=r"unsupported cell types \['tetra10'\]"):
        load_mesh(path)


def test_inverted_file_cells_rejected_or_oriented(tmp_path):
    mesh = two_tets()
    cells = mesh.cells.copy()
    cells[0, [0, 1]] = cells[0, [1, 0]]
    path = tmp_path / "inv.vtu"
    meshio.write(path, meshio.Mesh(mesh.points, [("tetra", cells)]))
    with pytest.raises(MeshError, match="element 0 is inverted"):
        load_mesh(path)
    fixed = load_mesh(path, orient=True)
    assert np.all(signed_volumes(fixed.points, fixed.cells) > 0)
    assert np.array_equal(np.sort(fixed.cells, 1), np.sort(mesh.cells, 1))


def test_surface_triangles_in_3d_are_not_a_volume_mesh(tmp_path):
    path = tmp_path / "surface.vtu"
    meshio.write(path, meshio.Mesh(UNIT_TET[:4], [("triangle", np.array([[0, 1, 2], [0, 1, 3]]))]))
    with pytest.raises(MeshError, match=re.escape(f"{path}: triangles in 3D space (a surface mesh) and no tetra")):
        load_mesh(path)


def test_assembly_refuses_non_finite_coordinates_instead_of_returning_nan():
    mesh = two_tets()
    mesh.points[4, 0] = np.nan
    with pytest.raises(MeshError, match=r"node 4 has non-finite coordinates \[nan, 1\.0, 1\.0\]"):
        stiffness(mesh, {1: (1.0, 0.3)})
