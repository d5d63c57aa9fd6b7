"""Message conversion of the cbc_ros interfaces (no rclpy.init): round trips, shape functions, every
malformed case of issue 5 rejected with a message naming the problem."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from std_msgs.msg import Header

from cbc_ros.core.compliance import Compliance
from cbc_ros.core.mesh import Mesh, box_mesh
from cbc_ros.core.scenes import scene_from_config
from cbc_ros.ros.locate import Locator, OutsideMeshError
from cbc_ros.ros.messages import (MessageError, compliance_from_cloud, compliance_to_cloud, deformation_from_cloud,
                                  deformation_to_cloud, displacements_from_cloud, forces_from_cloud,
                                  observation_from_cloud, observation_to_cloud, query_to_cloud)
from cbc_ros.ros.point_cloud import CloudError, create_cloud

TOL = 1e-6
SCENE = scene_from_config({"box_lengths": [0.06, 0.06, 0.06], "box_divisions": [3, 3, 3],
                           "roi_box": [0.0, 0.0, 0.02, 0.06, 0.06, 0.06]})
ROI = SCENE.roi
PTS = ROI.mesh.points
N = len(PTS)
TREE = cKDTree(PTS)
RNG = np.random.default_rng(1)
U = RNG.normal(scale=1e-4, size=(N, 3))


def header(frame="roi"):
    return Header(frame_id=frame)


def obs_fields(**change):
    """Observation columns (a dict, so a test can drop or change one) with node 0 manipulated."""
    manipulated = np.zeros(N, np.uint8)
    manipulated[0] = 1
    fields = {"x": PTS[:, 0], "y": PTS[:, 1], "z": PTS[:, 2], "ux": U[:, 0], "uy": U[:, 1], "uz": U[:, 2],
              "node": np.arange(N, dtype=np.uint32), "manipulated": manipulated}
    fields.update(change)
    return {k: v for k, v in fields.items() if v is not None}


def convert_obs(fields, frame="roi"):
    return observation_from_cloud(create_cloud(header(frame), fields), ROI, TREE, "roi", TOL)


def test_observation_round_trip_with_and_without_node_field():
    sent = observation_to_cloud(header(), PTS, U, [3])
    obs = observation_from_cloud(sent, ROI, TREE, "roi", TOL)
    np.testing.assert_array_equal(obs.u, U)
    np.testing.assert_array_equal(obs.manipulated, [3])
    perm = RNG.permutation(N)                       # shuffled points, matched by position only
    fields = {k: v[perm] for k, v in obs_fields(node=None).items()}
    obs = convert_obs(fields)
    np.testing.assert_array_equal(obs.u, U)
    np.testing.assert_array_equal(obs.manipulated, [0])


@pytest.mark.parametrize("change, words", [
    ({"uy": None}, "missing required field(s) ['uy']"),
    ({"ux": U[:, 0].astype(np.int32) * 0}, "field 'ux' has datatype INT32"),
    ({"uz": np.where(np.arange(N) == 4, np.nan, U[:, 2])}, "field 'uz' has 1 non-finite values; first at point 4"),
    ({"ux": np.where(np.arange(N) == 2, np.inf, U[:, 0])}, "non-finite values; first at point 2"),
    ({"node": np.where(np.arange(N) == 5, N + 7, np.arange(N)).astype(np.uint32)}, f"unknown node {N + 7}"),
    ({"node": None, "x": PTS[:, 0] + np.where(np.arange(N) == 6, 1e-3, 0.0)}, "point 6 at"),
    ({"node": np.where(np.arange(N) == 1, 0, np.arange(N)).astype(np.uint32)}, "names node 0"),
    ({"node": None, "x": np.where(np.arange(N) == 1, PTS[0, 0], PTS[:, 0]),
      "y": np.where(np.arange(N) == 1, PTS[0, 1], PTS[:, 1]),
      "z": np.where(np.arange(N) == 1, PTS[0, 2], PTS[:, 2])}, "duplicate node 0"),
    ({"manipulated": np.ones(N, np.uint8)}, "every node is manipulated"),
    ({"manipulated": np.full(N, 2, np.uint8)}, "'manipulated' must be 0 or 1"),
    ({"manipulated": np.zeros(N)}, "field 'manipulated' has datatype FLOAT64"),
])
def test_malformed_observation_names_the_problem(change, words):
    with pytest.raises(CloudError) as err:
        convert_obs(obs_fields(**change))
    assert words in str(err.value)


def test_malformed_observation_frame_count_and_empty():
    with pytest.raises(MessageError, match="frame_id 'map' is not the ROI frame 'roi'"):
        convert_obs(obs_fields(), frame="map")
    short = {k: v[:-1] for k, v in obs_fields().items()}
    with pytest.raises(MessageError, match=f"observation has {N - 1} points; the ROI has {N} nodes"):
        convert_obs(short)
    with pytest.raises(CloudError, match="cloud is empty"):
        convert_obs({k: v[:0] for k, v in obs_fields().items()})


def test_compliance_round_trip_and_checks():
    a = RNG.normal(size=(ROI.interface.size, 3, 3))
    blocks = a @ np.swapaxes(a, 1, 2) * 100.0                              # symmetric PSD
    comp = Compliance(ROI.interface, blocks, "block")
    back = compliance_from_cloud(compliance_to_cloud(header(), comp, PTS), ROI, TREE, "roi", TOL)
    np.testing.assert_array_equal(back.nodes, comp.nodes)
    np.testing.assert_allclose(back.blocks, comp.blocks, rtol=1e-12)
    bad = blocks.copy()
    bad[2] = -np.eye(3)
    with pytest.raises(MessageError, match=f"node {ROI.interface[2]} is not positive semi-definite"):
        compliance_from_cloud(compliance_to_cloud(header(), Compliance(ROI.interface, bad), PTS), ROI, TREE, "roi", TOL)
    part = Compliance(ROI.interface[1:], blocks[1:])
    with pytest.raises(MessageError, match=f"missing: \\[{ROI.interface[0]}\\]"):
        compliance_from_cloud(compliance_to_cloud(header(), part, PTS), ROI, TREE, "roi", TOL)


def test_shape_function_spreading_preserves_force_and_moment():
    loc = Locator(ROI.mesh)
    p = RNG.uniform(PTS.min(0), PTS.max(0), size=(20, 3))
    f = RNG.normal(size=(20, 3))
    cell, w = loc.locate(p)
    np.testing.assert_allclose(np.einsum("qk,qkd->qd", w, PTS[ROI.mesh.cells[cell]]), p, atol=1e-12)
    nodal = loc.spread(p, f, N)
    np.testing.assert_allclose(nodal.sum(axis=0), f.sum(axis=0), atol=1e-12)
    np.testing.assert_allclose(np.cross(PTS, nodal).sum(axis=0), np.cross(p, f).sum(axis=0), atol=1e-12)
    with pytest.raises(OutsideMeshError, match="point 1 at"):
        loc.locate(np.array([p[0], [0.5, 0.5, 0.5]]))


def test_locator_matches_brute_force_on_a_perturbed_mesh():
    mesh = box_mesh([1.0, 2.0, 1.0], [4, 5, 3], perturb=0.2, seed=3)
    loc = Locator(mesh, k=2)                        # few candidates: the fallback must find the rest
    p = RNG.uniform([0, 0, 0], [1, 2, 1], size=(200, 3))
    cell, w = loc.locate(p)
    all_w = loc.weights(np.arange(len(mesh.cells))[None, :], p[:, None, :])
    assert np.all(all_w[np.arange(200), cell].min(axis=1) >= -1e-9)
    assert np.all(w >= 0) and np.allclose(w.sum(axis=1), 1.0)


def test_nearest_vertex_is_the_nearest_of_the_containing_element_not_the_heaviest():
    skinny = Mesh(np.array([[0.0, 0.0], [0.10, 0.0], [0.0, 0.01]]), np.array([[0, 1, 2]]))
    p = np.array([[0.048, 0.001]])                   # weights (0.42, 0.48, 0.10): vertex 1 weighs most
    node, dist = Locator(skinny).nearest_vertex(p)
    assert node.tolist() == [0] and np.isclose(dist[0], np.hypot(0.048, 0.001))
    mesh = box_mesh([1.0, 2.0, 1.0], [4, 5, 3], perturb=0.2, seed=3)
    loc = Locator(mesh)
    q = RNG.uniform([0, 0, 0], [1, 2, 1], size=(300, 3))
    node, dist = loc.nearest_vertex(q)
    cell, w = loc.locate(q)
    vertices = mesh.cells[cell]
    assert np.all(np.any(vertices == node[:, None], axis=1))                # a vertex of the element
    every = np.linalg.norm(mesh.points[vertices] - q[:, None], axis=2)
    np.testing.assert_allclose(dist, np.linalg.norm(mesh.points[node] - q, axis=1), rtol=1e-12)
    assert np.all(dist <= every.min(axis=1) + 1e-15)                        # and none of them is nearer
    heaviest = vertices[np.arange(len(q)), w.argmax(axis=1)]
    assert np.any(heaviest != node)                 # the case the weight rule got wrong occurs here


def test_a_displacement_between_nodes_is_prescribed_at_the_nearest_vertex():
    loc = Locator(ROI.mesh)
    cell = 5
    corners = PTS[ROI.mesh.cells[cell]]
    p = np.array([0.32, 0.28, 0.25, 0.15]) @ corners          # vertex 0 weighs most
    dist = np.linalg.norm(corners - p, axis=1)
    want = ROI.mesh.cells[cell][dist.argmin()]
    assert dist.argmin() != 0                                   # in this element another vertex is nearer
    nodes, values = displacements_from_cloud(query_to_cloud(header(), "displacement", [[0, 0, 1e-3]], points=[p]),
                                             ROI, loc, "roi", TOL, snap=1.0)
    assert nodes.tolist() == [want] and np.allclose(values, [[0, 0, 1e-3]])


def test_empty_compliance_cloud_means_no_estimate():
    msg = compliance_to_cloud(header(), None, PTS)
    full = compliance_to_cloud(header(), Compliance(ROI.interface, np.zeros((ROI.interface.size, 3, 3))), PTS)
    assert msg.width * msg.height == 0
    assert [(f.name, f.datatype, f.offset) for f in msg.fields] == [(f.name, f.datatype, f.offset) for f in full.fields]
    assert compliance_from_cloud(msg, ROI, TREE, "roi", TOL, allow_empty=True) is None
    with pytest.raises(CloudError, match="cloud is empty"):
        compliance_from_cloud(msg, ROI, TREE, "roi", TOL)
    with pytest.raises(MessageError, match="frame_id 'map'"):
        compliance_from_cloud(compliance_to_cloud(header("map"), None, PTS), ROI, TREE, "roi", TOL, allow_empty=True)


def test_queries_at_nodes_and_points():
    loc = Locator(ROI.mesh)
    forces = forces_from_cloud(query_to_cloud(header(), "force", [[1.0, 2.0, 3.0]] * 2, nodes=[4, 4]),
                               ROI, loc, "roi", TOL)
    assert np.allclose(forces[4], [2.0, 4.0, 6.0]) and np.count_nonzero(forces) == 3   # loads add
    mid = PTS[ROI.mesh.cells[0]].mean(axis=0)
    forces = forces_from_cloud(query_to_cloud(header(), "force", [[0, 0, 4.0]], points=[mid]), ROI, loc, "roi", TOL)
    np.testing.assert_allclose(forces[ROI.mesh.cells[0], 2], 1.0)       # centroid: equal shares
    near = PTS[7] + 1e-4
    nodes, values = displacements_from_cloud(query_to_cloud(header(), "displacement", [[0, 0, 1e-3]], points=[near]),
                                             ROI, loc, "roi", TOL, snap=1e-3)
    assert nodes.tolist() == [7] and np.allclose(values, [[0, 0, 1e-3]])
    with pytest.raises(MessageError, match="snap distance"):
        displacements_from_cloud(query_to_cloud(header(), "displacement", [[0, 0, 1e-3]], points=[mid]),
                                 ROI, loc, "roi", TOL, snap=1e-3)
    with pytest.raises(MessageError, match="duplicate node 3"):
        displacements_from_cloud(query_to_cloud(header(), "displacement", [[0, 0, 1.0]] * 2, nodes=[3, 3]),
                                 ROI, loc, "roi", TOL, snap=1.0)
    with pytest.raises(MessageError, match="outside the ROI mesh"):
        forces_from_cloud(query_to_cloud(header(), "force", [[0, 0, 1.0]], points=[[1.0, 1.0, 1.0]]),
                          ROI, loc, "roi", TOL)
    with pytest.raises(MessageError, match="needs a 'node' field or x, y, z"):
        forces_from_cloud(create_cloud(header(), {"fx": [1.0], "fy": [0.0], "fz": [0.0]}), ROI, loc, "roi", TOL)


def test_2d_clouds_need_zero_out_of_plane_components():
    scene = scene_from_config({"box_lengths": [0.04, 0.04], "box_divisions": [2, 2], "fixed_sets": ["min1"],
                               "roi_box": [0.0, 0.02, 0.04, 0.04]})
    roi = scene.roi
    loc = Locator(roi.mesh)
    msg = query_to_cloud(header(), "force", [[1.0, 0.0, 0.5]], nodes=[0])
    with pytest.raises(MessageError, match="out-of-plane component fz = 0.5"):
        forces_from_cloud(msg, roi, loc, "roi", TOL)
    u = RNG.normal(size=(roi.mesh.n_nodes, 2))
    obs = observation_from_cloud(observation_to_cloud(header(), roi.mesh.points, u, [1]), roi,
                                 cKDTree(roi.mesh.points), "roi", TOL)
    np.testing.assert_array_equal(obs.u, u)


def test_deformation_cloud_round_trip_and_deformed_positions():
    msg = deformation_to_cloud(header(), PTS, U)
    nodes, u = deformation_from_cloud(msg)
    np.testing.assert_array_equal(nodes, np.arange(N))
    np.testing.assert_array_equal(u, U)
    empty_nodes, _ = deformation_from_cloud(deformation_to_cloud(header(), PTS[:0], U[:0]))
    assert empty_nodes.size == 0
    from cbc_ros.ros.point_cloud import read_structured
    xyz = np.stack([read_structured(msg)[k] for k in "xyz"], axis=1)
    np.testing.assert_allclose(xyz, PTS + U, atol=1e-8)                 # float32 positions for RViz
