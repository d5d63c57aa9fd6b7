"""Sub-models: selection by box, sphere, labels and nodes; node maps; interface; sub-model stiffness."""
import numpy as np
import pytest

from cbc_ros.core.fem.assembly import assemble, element_stiffness, stiffness
from cbc_ros.core.fem.mesh import box_mesh, validate_mesh
from cbc_ros.core.fem.submodel import cells_in_box, cells_in_sphere, cells_of_nodes, cells_with_labels, extract_submodel
from cbc_ros.core.linalg.solve import node_dofs
from test_fem_helpers import delaunay_mesh

MATS = {1: (1.0e4, 0.3), 2: (5.0e4, 0.45)}


def labelled(mesh):
    mesh.labels = np.where(mesh.points[mesh.cells].mean(axis=1)[:, -1] < 0.5, 2, 1)
    return mesh


MESHES = {
    "box2d": lambda: labelled(box_mesh((1.0, 1.0), (8, 8), perturb=0.2, seed=1)),
    "box3d": lambda: labelled(box_mesh((1.0, 1.0, 1.0), (5, 5, 5), perturb=0.2, seed=2)),
    "delaunay3d": lambda: labelled(delaunay_mesh(3, 150, seed=4)),
}


@pytest.fixture(params=sorted(MESHES), scope="module")
def mesh(request):
    return MESHES[request.param]()


def selections(mesh):
    d = mesh.dim
    return {
        "box": cells_in_box(mesh, [0.2] * d, [0.7] * d),
        "sphere": cells_in_sphere(mesh, [0.5] * d, 0.35),
        "labels": cells_with_labels(mesh, [2]),
        "nodes": cells_of_nodes(mesh, np.flatnonzero(mesh.points[:, 0] > 0.4)),
    }


def test_selectors_pick_exactly_the_cells_described(mesh):
    sel = selections(mesh)
    x = mesh.points[mesh.cells]                                  # (m, k, dim)
    assert np.array_equal(sel["box"], np.all((x >= 0.2 - 1e-9) & (x <= 0.7 + 1e-9), axis=(1, 2)))
    assert np.array_equal(sel["sphere"], np.all(np.linalg.norm(x - 0.5, axis=2) <= 0.35 * (1 + 1e-12), axis=1))
    assert np.array_equal(sel["labels"], mesh.labels == 2)
    assert np.array_equal(sel["nodes"], np.all(x[:, :, 0] > 0.4, axis=1))
    for name, mask in sel.items():
        assert 0 < mask.sum() < len(mesh.cells), name


@pytest.mark.parametrize("how", ["box", "sphere", "labels", "nodes"])
def test_extracted_submodel_maps_and_geometry(mesh, how):
    mask = selections(mesh)[how]
    sub = extract_submodel(mesh, mask)
    validate_mesh(sub.mesh)
    assert np.array_equal(sub.cell_map, np.flatnonzero(mask))
    # node_map and full_to_sub are inverse on the sub-model's nodes, -1 elsewhere.
    assert np.array_equal(sub.full_to_sub[sub.node_map], np.arange(sub.node_map.size))
    outside = np.setdiff1d(np.arange(mesh.n_nodes), sub.node_map)
    assert np.all(sub.full_to_sub[outside] == -1)
    assert np.array_equal(sub.node_map, np.unique(mesh.cells[mask]))
    # Same cells, same coordinates, same labels.
    assert np.array_equal(sub.node_map[sub.mesh.cells], mesh.cells[mask])
    assert np.array_equal(sub.mesh.points, mesh.points[sub.node_map])
    assert np.array_equal(sub.mesh.labels, mesh.labels[mask])
    assert np.array_equal(sub.to_sub(sub.node_map[::3]), np.arange(0, sub.node_map.size, 3))
    if outside.size:
        with pytest.raises(ValueError, match=rf"full-mesh node\(s\) \[{outside[0]}\] are not in the sub-model"):
            sub.to_sub([sub.node_map[0], outside[0]])
    # Index selection gives the same sub-model as the mask.
    again = extract_submodel(mesh, np.flatnonzero(mask)[::-1])
    assert np.array_equal(again.node_map, sub.node_map) and np.array_equal(again.mesh.cells, sub.mesh.cells)


@pytest.mark.parametrize("how", ["box", "sphere", "labels"])
def test_interface_is_exactly_the_nodes_shared_with_outside_cells(mesh, how):
    mask = selections(mesh)[how]
    sub = extract_submodel(mesh, mask)
    iface = sub.interface_nodes(mesh)
    shared = np.intersect1d(mesh.cells[mask].ravel(), mesh.cells[~mask].ravel())
    assert np.array_equal(sub.node_map[iface], shared)
    # Interface nodes lie on the sub-model's boundary; sub-model interior nodes are never interface.
    assert np.all(np.isin(iface, sub.mesh.boundary_nodes()))
    # Interface nodes are the sub-model's boundary nodes that are not on the full model's boundary,
    # plus full-boundary nodes touched by outside cells.
    free_bnd = np.setdiff1d(sub.mesh.boundary_nodes(), sub.full_to_sub[mesh.boundary_nodes()])
    assert np.all(np.isin(free_bnd, iface))


def test_node_sets_are_restricted_and_renumbered():
    mesh = box_mesh((1.0, 1.0, 1.0), (4, 4, 4))
    sub = extract_submodel(mesh, cells_in_box(mesh, [0, 0, 0], [0.5, 1.0, 1.0]))
    assert set(sub.mesh.node_sets) == set(mesh.node_sets)
    for name, nodes in mesh.node_sets.items():
        expected = np.intersect1d(nodes, sub.node_map)
        assert np.array_equal(sub.node_map[sub.mesh.node_sets[name]], expected), name
    assert sub.mesh.node_sets["max0"].size == 0                 # x = 1 face is outside the half box


@pytest.mark.parametrize("how", ["box", "sphere", "labels"])
def test_submodel_stiffness_is_the_restriction_of_its_elements(mesh, how):
    mask = selections(mesh)[how]
    sub = extract_submodel(mesh, mask)
    K_sub = stiffness(sub.mesh, MATS)
    # The full-numbering stiffness of the selected elements only, restricted to the sub-model's DOFs.
    blocks = element_stiffness(mesh, MATS)
    blocks[~mask] = 0.0
    K_part = assemble(mesh, blocks)
    dofs = node_dofs(sub.node_map, mesh.dim)
    assert abs(K_sub - K_part[dofs][:, dofs]).max() <= 1e-13 * abs(K_sub).max()
    # And it is zero outside those DOFs.
    others = np.setdiff1d(np.arange(mesh.n_dofs), dofs)
    assert abs(K_part[others]).max() == 0
    # Rows of nodes off the interface (all their cells are selected) are the full stiffness's rows.
    interior = np.setdiff1d(np.arange(sub.node_map.size), sub.interface_nodes(mesh))
    full = stiffness(mesh, MATS)
    if how == "labels":
        assert interior.size > 0
    if interior.size:                                             # small 3D boxes may have none
        ii = node_dofs(interior, mesh.dim)
        assert abs(K_sub[ii] - full[dofs[ii]][:, dofs]).max() <= 1e-13 * abs(K_sub).max()
        assert abs(full[dofs[ii]][:, others]).max() == 0


def test_empty_selection_is_rejected():
    mesh = box_mesh((1.0, 1.0), (2, 2))
    with pytest.raises(ValueError, match="sub-model selection contains no cells"):
        extract_submodel(mesh, np.zeros(len(mesh.cells), bool))


def test_bad_selections_are_rejected():
    mesh = box_mesh((1.0, 1.0), (2, 2))                           # 8 cells, 9 nodes
    with pytest.raises(ValueError, match=r"cell mask must have shape \(8,\) \(one entry per cell\), got \(9,\)"):
        extract_submodel(mesh, np.ones(mesh.n_nodes, bool))       # a node mask is not a cell mask
    for bad in (-1, 8):
        with pytest.raises(ValueError, match=rf"cell indices must lie in \[0, 8\), got {bad}"):
            extract_submodel(mesh, [0, bad])
