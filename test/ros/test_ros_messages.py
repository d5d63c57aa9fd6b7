"""Message conversion of the cbc_ros interfaces (no rclpy.init): round trips, shape functions, every
malformed case of issue 5 rejected with a message naming the problem."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from std_msgs.msg import Header

from cbc_ros.core.cbc.compliance import Compliance
from cbc_ros.core.fem.locate import Locator, OutsideMeshError
from cbc_ros.core.fem.mesh import Mesh, box_mesh
from cbc_ros.core.scene.config import scene_from_config
from cbc_ros.ros.msgs.compliance_cloud import compliance_from_cloud, compliance_to_cloud
from cbc_ros.ros.msgs.observation_cloud import observation_from_cloud, observation_to_cloud
from cbc_ros.ros.msgs.point_cloud import CloudError, create_cloud
from cbc_ros.ros.msgs.queries import (DeformationPacker, deformation_from_cloud, deformation_to_cloud,
                                      displacements_from_cloud, forces_from_cloud, query_to_cloud)
from cbc_ros.ros.msgs.rules import MessageError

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
    ({"node": None, "x": PTS[:, 0] + np.where(np.arange(N) == 6, 1.0, 0.0)}, "point 6 at"),          # outside the ROI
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


def test_malformed_observation_frame_and_empty():
    with pytest.raises(MessageError, match="frame_id 'map' is not the ROI frame 'roi'"):
        convert_obs(obs_fields(), frame="map")
    short = convert_obs({k: v[:-1] for k, v in obs_fields().items()})       # a partial observation: valid here
    assert short.layout.k == N - 1 and not short.layout.full and short.field is None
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


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_deformation_cloud_round_trip_and_deformed_positions(dtype):
    msg = deformation_to_cloud(header(), PTS, U, dtype)
    nodes, u = deformation_from_cloud(msg)
    np.testing.assert_array_equal(nodes, np.arange(N))
    np.testing.assert_array_equal(u, U.astype(dtype))                   # each value rounded once to dtype
    empty_nodes, _ = deformation_from_cloud(deformation_to_cloud(header(), PTS[:0], U[:0], dtype))
    assert empty_nodes.size == 0
    from cbc_ros.ros.msgs.point_cloud import read_structured
    xyz = np.stack([read_structured(msg)[k] for k in "xyz"], axis=1)
    np.testing.assert_array_equal(xyz, (PTS + U).astype(dtype))


def reference_deformation(points, u, dtype=np.float32):
    """The deformation layout written out field by field with the generic packer."""
    X = np.zeros((len(points), 3))
    X[:, :points.shape[1]] = points
    V = np.zeros_like(X)
    V[:, :u.shape[1]] = u
    fields = {k: X[:, a] + V[:, a] for a, k in enumerate("xyz")}
    fields.update({k: V[:, a] for a, k in enumerate(("ux", "uy", "uz"))})
    fields["node"] = np.arange(len(points))
    return create_cloud(header(), fields, dtypes={**dict.fromkeys(("x", "y", "z", "ux", "uy", "uz"), dtype),
                                                  "node": np.uint32})


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("dim", [2, 3])
def test_deformation_packer_writes_the_documented_layout_and_answers_do_not_share_data(dim, dtype):
    points = PTS[:, :dim]
    packer = DeformationPacker(points, dtype)
    first = packer.pack(header(), U[:, :dim])
    second = packer.pack(header(), -2 * U[:, :dim])
    for msg, u in ((first, U[:, :dim]), (second, -2 * U[:, :dim])):
        ref = reference_deformation(points, u, dtype)
        assert bytes(msg.data) == bytes(ref.data)
        assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == \
            [(f.name, f.offset, f.datatype, f.count) for f in ref.fields]
        assert (msg.width, msg.height, msg.point_step, msg.row_step, msg.is_dense, msg.is_bigendian) == \
            (ref.width, ref.height, ref.point_step, ref.row_step, True, False)
    assert first.fields is not second.fields


def test_deformation_packer_rejects_overflow_and_wrong_shapes_then_packs_again():
    packer = DeformationPacker(PTS)
    huge = U.copy()
    huge[5, 1] = 1e300
    with pytest.raises(CloudError, match="field 'y': value .* at point 5 overflows float32"):
        packer.pack(header(), huge)
    huge_u = U.copy()
    huge_u[7, 2] = -1e39                       # fits float64, not float32: the displacement field says so too
    with pytest.raises(CloudError, match="field 'z': value .* at point 7 overflows float32"):
        packer.pack(header(), huge_u)
    np.testing.assert_array_equal(deformation_from_cloud(DeformationPacker(PTS, np.float64)
                                                         .pack(header(), huge_u))[1], huge_u)
    with pytest.raises(ValueError, match=r"shape \(%d, 3\)" % N):
        packer.pack(header(), U[:-1])
    assert bytes(packer.pack(header(), U).data) == bytes(reference_deformation(PTS, U).data)
    nan = U.copy()
    nan[2, 0] = np.nan
    assert packer.pack(header(), nan).is_dense is False                   # not an overflow: packed, not dense


def test_node_force_queries_decode_alike_in_the_client_layout_and_in_any_other():
    loc = Locator(ROI.mesh)
    f = RNG.normal(size=(3, 3))
    nodes = [4, 9, 4]
    client = query_to_cloud(header(), "force", f, nodes=nodes)
    expected = np.zeros((N, 3))
    np.add.at(expected, nodes, f)
    cols = {"fz": f[:, 2], "node": np.array(nodes), "fx": f[:, 0], "fy": f[:, 1]}
    others = [create_cloud(header(), cols, dtypes={"node": np.int32}),
              create_cloud(header(), {"node": np.array(nodes), "fx": f[:, 0], "fy": f[:, 1], "fz": f[:, 2]},
                           dtypes={"node": np.uint32}, point_step=32)]
    for msg in [client] + others:
        np.testing.assert_array_equal(forces_from_cloud(msg, ROI, loc, "roi", TOL), expected)


def client_query(force=(0.0, 0.0, 1.0), node=3, **change):
    """A force query in the client's own layout, with message attributes replaced by ``change``."""
    msg = query_to_cloud(header(), "force", [force], nodes=[node])
    for name, value in change.items():
        target = msg.header if name == "frame_id" else msg
        setattr(target, name, value(msg) if callable(value) else value)
    return msg


@pytest.mark.parametrize("msg, words", [
    (client_query(node=N), f"unknown node {N}"),
    (client_query(force=(0.0, np.nan, 1.0)), "'fy' has 1 non-finite"),
    (client_query(data=lambda m: m.data[:-1]), "data has 27 bytes"),
    (client_query(row_step=29), "row_step 29"),
    (client_query(width=0, row_step=0, data=b""), "cloud is empty"),
    (client_query(frame_id="map"), "frame_id 'map'"),
], ids=["node", "nan", "short", "row_step", "empty", "frame"])
def test_malformed_queries_in_the_client_layout_name_the_problem(msg, words):
    with pytest.raises(CloudError, match=words):
        forces_from_cloud(msg, ROI, Locator(ROI.mesh), "roi", TOL)
