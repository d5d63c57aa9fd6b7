"""The clouds and the marker the nodes send, decoded the way a client without cbc_ros would.

Deformation and roi clouds are read with the reference of sensor_msgs_py.point_cloud2 (read_points,
read_points_numpy, create_cloud; see test_ros_point_cloud.py); the marker by its documented layout.
No rclpy.init(): message objects are plain Python classes.
"""
import numpy as np
import pytest
from sensor_msgs.msg import PointField
from std_msgs.msg import Header

from cbc_ros.core.cbc.assumptions import check_assumptions, unloaded_residual
from cbc_ros.core.cbc.estimators import ObservationError
from cbc_ros.core.fem.mesh import signed_volumes
from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
from cbc_ros.core.scene.config import scene_from_config
from cbc_ros.ros.msgs.marker import deformation_marker, marker_arrays, surface_triangles
from cbc_ros.ros.msgs.point_cloud import create_cloud, read_structured
from cbc_ros.ros.msgs.queries import DeformationPacker, deformation_from_cloud
from cbc_ros.ros.msgs.roi_cloud import CLASSES, roi_from_cloud, roi_to_cloud
from test_ros_point_cloud import ref_create_cloud, ref_read_points, ref_read_points_numpy

SCENE3 = scene_from_config({"box_lengths": [0.06, 0.06, 0.06], "box_divisions": [6, 6, 6],
                            "roi_box": [0.01, 0.01, 0.0, 0.05, 0.05, 0.06]})
SCENE2 = scene_from_config({"box_lengths": [0.06, 0.04], "box_divisions": [6, 4], "fixed_sets": ["min1"],
                            "roi_box": [0.01, 0.0, 0.05, 0.04]})
RNG = np.random.default_rng(3)
HEADER = Header(frame_id="roi")


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("scene", [SCENE3, SCENE2], ids=["3d", "2d"])
def test_deformation_layout_decodes_with_the_upstream_helpers(scene, dtype):
    points = scene.roi.mesh.points
    n, d = points.shape
    u = RNG.normal(scale=1e-3, size=(n, d))
    msg = DeformationPacker(points, dtype).pack(HEADER, u)
    full = np.zeros((n, 3))
    full[:, :d] = u
    xyz = ref_read_points_numpy(msg, ["x", "y", "z"])
    disp = ref_read_points_numpy(msg, ["ux", "uy", "uz"])
    assert xyz.dtype == disp.dtype == dtype and xyz.shape == disp.shape == (n, 3)
    np.testing.assert_array_equal(disp, full.astype(dtype))
    rest = np.zeros((n, 3))
    rest[:, :d] = points
    np.testing.assert_array_equal(xyz, (rest + full).astype(dtype))
    np.testing.assert_array_equal(ref_read_points(msg, ["node"])["node"], np.arange(n))
    whole = ref_read_points(msg)
    assert whole.tobytes() == read_structured(msg).tobytes() and whole.dtype == read_structured(msg).dtype
    again = ref_create_cloud(msg.header, msg.fields, whole)                  # upstream writer, same bytes
    assert bytes(again.data) == bytes(msg.data) and again.point_step == msg.point_step
    with pytest.raises(AssertionError, match="same datatype"):               # node is uint32: by name only
        ref_read_points_numpy(msg)


def test_the_reference_reproduces_the_mixed_layout_failure():
    """The earlier layout (float32 positions, float64 displacements) is what upstream cannot read."""
    n = 5
    mixed = create_cloud(HEADER, {"x": np.zeros(n), "y": np.zeros(n), "z": np.zeros(n), "ux": np.ones(n),
                                  "uy": np.ones(n), "uz": np.ones(n), "node": np.arange(n)},
                         dtypes={"x": np.float32, "y": np.float32, "z": np.float32, "node": np.uint32})
    with pytest.raises(AssertionError, match="All fields need to have the same datatype"):
        ref_read_points_numpy(mixed, ["ux", "uy", "uz"])
    assert ref_read_points_numpy(mixed, ["x", "y", "z"]).shape == (n, 3)
    nodes, u = deformation_from_cloud(mixed)                                 # ours reads either layout
    np.testing.assert_array_equal(u, np.ones((n, 3)))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("scene", [SCENE3, SCENE2], ids=["3d", "2d"])
def test_roi_cloud_carries_rest_positions_and_disjoint_node_classes(scene, dtype):
    roi = scene.roi
    msg = roi_to_cloud(HEADER, roi, dtype)
    assert [(f.name, f.datatype) for f in msg.fields] == [
        ("x", PointField.FLOAT32 if dtype == np.float32 else PointField.FLOAT64),
        ("y", msg.fields[0].datatype), ("z", msg.fields[0].datatype),
        ("node", PointField.UINT32), ("node_class", PointField.UINT8)]
    xyz = ref_read_points_numpy(msg, ["x", "y", "z"])
    np.testing.assert_array_equal(xyz[:, :roi.dim], roi.mesh.points.astype(dtype))
    got = roi_from_cloud(msg)
    np.testing.assert_array_equal(got.nodes, np.arange(roi.mesh.n_nodes))
    for name, nodes in roi.classes.items():
        np.testing.assert_array_equal(got.of_class(name), nodes)
    assert sum(got.of_class(name).size for name in CLASSES) == roi.mesh.n_nodes
    assert got.of_class("interface").size and got.of_class("surface").size
    boundary = roi.mesh.boundary_nodes()                              # interior nodes are off the boundary
    assert not np.isin(got.of_class("interior"), boundary).any()
    assert np.isin(got.of_class("surface"), boundary).all()


def test_roi_cloud_that_is_not_one_is_rejected_by_name():
    msg = roi_to_cloud(HEADER, SCENE3.roi)
    points = read_structured(msg).copy()
    points["node_class"][4] = 9
    bad = create_cloud(HEADER, points)
    with pytest.raises(ValueError, match="unknown node_class 9"):
        roi_from_cloud(bad)
    with pytest.raises(ValueError, match="missing required field"):
        roi_from_cloud(create_cloud(HEADER, {k: points[k] for k in ("x", "y", "z", "node")}))


@pytest.mark.parametrize("scene", [SCENE3, SCENE2], ids=["3d", "2d"])
def test_marker_is_the_deformed_surface_coloured_by_displacement(scene):
    mesh = scene.roi.mesh
    n, d = mesh.points.shape
    u = RNG.normal(scale=1e-3, size=(n, d))
    tri = surface_triangles(mesh)
    marker = deformation_marker(HEADER, mesh.points, tri, u)
    assert marker.type == marker.TRIANGLE_LIST and marker.header.frame_id == "roi"
    pts, rgba = marker_arrays(marker)
    assert len(pts) == len(rgba) == 3 * len(tri)
    expected = np.zeros((n, 3))
    expected[:, :d] = mesh.points + u
    np.testing.assert_array_equal(pts, expected[tri.ravel()])
    mag = np.linalg.norm(u, axis=1)[tri.ravel()]
    np.testing.assert_allclose(rgba[:, 0], mag / np.linalg.norm(u, axis=1).max(), rtol=1e-6)
    np.testing.assert_allclose(rgba[:, 0] + rgba[:, 2], 1.0, rtol=1e-6)
    assert np.all(rgba[:, 3] == 1.0)
    if d == 2:                                                        # every cell, counter-clockwise
        assert len(tri) == len(mesh.cells) and np.all(signed_volumes(mesh.points, tri) > 0)
        return
    assert len(tri) == len(mesh.boundary_facets())
    a, b, c = (mesh.points[tri[:, k]] for k in range(3))
    normals = np.cross(b - a, c - a)
    outward = np.einsum("ij,ij->i", normals, (a + b + c) / 3 - mesh.points.mean(axis=0))
    assert np.all(outward > 0)                                        # a convex ROI: out of its centre


def test_marker_of_a_rest_state_is_all_blue():
    mesh = SCENE3.roi.mesh
    _, rgba = marker_arrays(deformation_marker(HEADER, mesh.points, surface_triangles(mesh),
                                               np.zeros_like(mesh.points)))
    np.testing.assert_array_equal(rgba, np.tile([0.0, 0.0, 1.0, 1.0], (len(rgba), 1)))


def test_observation_without_a_manipulated_node_or_with_a_fixed_one_is_rejected():
    roi = SCENE3.roi
    u = RNG.normal(scale=1e-4, size=(roi.mesh.n_nodes, 3))
    with pytest.raises(ObservationError, match=r"no manipulated node .*largest displacement .* at node"):
        check_assumptions(roi, u, [])
    with pytest.raises(ObservationError, match=r"no manipulated node .*\(at rest\)"):
        check_assumptions(roi, np.zeros_like(u), [])
    fixed = int(roi.fixed[0])
    with pytest.raises(ObservationError, match=rf"manipulated node\(s\) \[{fixed}\] are fixed"):
        check_assumptions(roi, u, [5, fixed])
    free = np.setdiff1d(np.arange(roi.mesh.n_nodes), roi.fixed)[:2]
    check_assumptions(roi, u, free)                                   # a probe on free nodes is fine


def test_optional_load_check_rejects_an_unflagged_load_on_clean_data_only():
    sc, roi = SCENE3, SCENE3.roi
    solver = LinearSolver(sc.K_full, node_dofs(sc.fixed, 3))
    skin = roi.classes["surface"]
    probe, other = int(skin[len(skin) // 2]), int(skin[0])                 # both on the free top surface
    full = sc.sub.node_map

    def observe(load):
        f = np.zeros((sc.full.n_nodes, 3))
        f[full[other]] = load
        u = solver.solve(f.ravel(), extra_dofs=node_dofs([full[probe]], 3), extra_values=[0.0, 0.0, -4e-4])[0]
        return u.reshape(-1, 3)[full]

    clean = observe([0.0, 0.0, 0.0])
    ratio, _ = unloaded_residual(roi, clean, [probe])
    assert ratio < 1e-9                                                      # equilibrium: K u = 0 off the probe
    check_assumptions(roi, clean, [probe], load_tolerance=1e-6)
    loaded = observe([0.0, 0.0, -0.01])                                      # a second, unflagged contact
    ratio, node = unloaded_residual(roi, loaded, [probe])
    assert node == other and ratio > 1e-3
    with pytest.raises(ObservationError, match=rf"node {other} .* out of equilibrium"):
        check_assumptions(roi, loaded, [probe], load_tolerance=1e-6)
    check_assumptions(roi, loaded, [probe])                                  # off by default (noise)
    check_assumptions(roi, loaded, [probe, other], load_tolerance=1e-6)      # flagged: fine
