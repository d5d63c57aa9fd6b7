"""Contact-only (``contact_query`` -> ``contact``) and batch (``case`` field) queries through the server: the
answers equal the in-process Responses / RoiSolver answers (float64 fields), malformed ones are rejected with a
warning naming the field, and ``~/status`` counts the cases per path."""
from __future__ import annotations

import json

import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from cbc_ros.core.cbc.responses import Responses
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.scene.config import conventional_boundary
from cbc_ros.ros.client import DeformationClient, QueryRejected
from cbc_ros.ros.msgs.cases import cases_to_cloud, contact_from_cloud
from cbc_ros.ros.msgs.point_cloud import create_cloud
from cbc_ros.ros.nodes.server_node import DeformationServer
from cbc_ros.ros.runtime.plumbing import RELIABLE
from ros_harness import SMALL, Harness

EXACT = {"rtol": 1e-9, "atol": 0.0}


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def serve(h, loadable="skin"):
    server = h.add(DeformationServer, SMALL, boundary="bottom", loadable=loadable, float_type="float64")
    client = DeformationClient(h.plain_node("tester"))
    assert h.spin_until(lambda: client.server_ready() and client._contact.get_subscription_count() > 0)
    roi = server.roi
    core = RoiSolver(roi, **conventional_boundary(roi, "bottom"), precompute_bytes=0)
    return server, client, core


def result(h, future):
    assert h.spin_until(future.done)
    return future.result()


def close(a, b):
    """Equal to 1e-9 of the largest entry (zeros of a held node compare exactly)."""
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * np.abs(b).max())


def status(h, client):
    return json.loads(h.call(client.node.create_client(Trigger, "deformation_server/status"), Trigger.Request(),
                             attempts=3).message)


@pytest.mark.parametrize("loadable", ["skin", ""])
def test_contact_answers_equal_the_core(h, loadable):
    server, client, core = serve(h, loadable)
    skin = server.roi.classes["surface"]
    nodes, f = skin[[2, 5]], np.array([[0.01, -0.02, -0.05], [0.0, 0.03, -0.01]])
    F = np.zeros((server.roi.mesh.n_nodes, 3))
    F[nodes] = f
    a = result(h, client.query_contact("force", f, nodes))
    assert a.f is None and np.array_equal(a.nodes, nodes) and not a.case.any()
    close(a.u, core.solve(forces=F)[nodes])
    g = np.array([[0.0, 0.0, -1e-3], [2e-4, 0.0, -5e-4]])
    a = result(h, client.query_contact("displacement", g, nodes))
    u = core.solve(nodes=nodes, values=g)
    np.testing.assert_array_equal(a.u, g)
    close(a.f, core.reactions(u)[nodes])
    if loadable:                                  # the columns' own answer, once more
        close(a.f, Responses(core, "skin").displace(nodes, g, field=False)[1])
    assert status(h, client)["paths"] == ({"columns": 2, "solve": 0} if loadable else {"columns": 0, "solve": 2})


def test_batches_equal_the_core_case_by_case(h):
    server, client, core = serve(h)
    roi = server.roi
    skin, inner = roi.classes["surface"], roi.classes["interior"][0]
    rng = np.random.default_rng(1)
    f = rng.normal(scale=0.02, size=(7, 2, 3))
    batch = result(h, client.query_batch("force", f, skin[[1, 4]]))
    assert batch.u.shape == (7, roi.mesh.n_nodes, 3) and np.array_equal(batch.nodes, np.arange(roi.mesh.n_nodes))
    for i in range(7):
        F = np.zeros((roi.mesh.n_nodes, 3))
        F[skin[[1, 4]]] = f[i]
        close(batch.u[i], core.solve(forces=F))
    nodes = np.array([[skin[0], skin[3]], [skin[2], inner], [skin[6], skin[7]]])        # nodes per case
    g = rng.normal(scale=3e-4, size=(3, 2, 3))
    batch = result(h, client.query_batch("displacement", g, nodes))
    contact = result(h, client.query_contact("displacement", g, nodes))
    for i in range(3):
        u = core.solve(nodes=nodes[i], values=g[i])
        close(batch.u[i], u)
        close(contact.f[contact.case == i], core.reactions(u)[nodes[i]])
    paths = status(h, client)["paths"]
    assert paths == {"columns": 7 + 2 + 2, "solve": 1 + 1}        # case 1 loads an interior node


def test_cases_of_different_sizes_answer_in_query_order(h):
    server, client, core = serve(h)
    skin = server.roi.classes["surface"]
    node, case = skin[[3, 1, 2, 1]], np.array([1, 0, 1, 1])           # case 0: one point, case 1: three
    f = np.array([[0.0, 0.0, -0.02], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]])
    header = Header(frame_id="roi")
    header.stamp.sec, header.stamp.nanosec = client.new_stamp()
    future = client.expect((header.stamp.sec, header.stamp.nanosec), decode=lambda m, s: m)
    client._contact.publish(cases_to_cloud(header, "force", f, node, case))
    a = contact_from_cloud(result(h, future))
    np.testing.assert_array_equal(a["node"], node)
    np.testing.assert_array_equal(a["case"], case)
    for c in (0, 1):
        F = np.zeros((server.roi.mesh.n_nodes, 3))
        np.add.at(F, node[case == c], f[case == c])
        close(a["u"][case == c], core.solve(forces=F)[node[case == c]])


BAD = [
    ("contact_query", {"node": [3], "fx": [0.0], "fy": [0.0], "fz": [0.1], "dx": [0.0], "dy": [0.0], "dz": [0.0]},
     "fx fy fz .* or dx dy dz .* not both"),
    ("contact_query", {"node": [3]}, "not neither"),
    ("contact_query", {"node": [3, 4], "case": [0, 2], "fx": [0.0, 0.0], "fy": [0.0, 0.0], "fz": [0.1, 0.1]},
     "field 'case': .* case 1 has no point"),
    ("force_query", {"node": [3], "case": [-1], "fx": [0.0], "fy": [0.0], "fz": [0.1]},
     "field 'case': value -1"),
    ("displacement_query", {"node": [3, 3], "case": [0, 0], "dx": [0.0, 0.0], "dy": [0.0, 0.0], "dz": [1e-4, 0.0]},
     "duplicate node 3 in case 0"),
    ("contact_query", {"node": [9999], "fx": [0.0], "fy": [0.0], "fz": [0.1]}, "unknown node 9999"),
    ("contact_query", {"node": [3], "fx": [0.0], "fy": [0.0], "fz": [np.nan]}, "field 'fz' has 1 non-finite"),
    ("force_query", {"node": [3], "case": [0.5], "fx": [0.0], "fy": [0.0], "fz": [0.1]}, "field 'case' has datatype"),
]


@pytest.mark.parametrize("topic, fields, reason", BAD)
def test_malformed_contact_and_batch_queries_are_rejected_naming_the_field(h, topic, fields, reason):
    server, client, _ = serve(h)
    warnings = []
    server.get_logger().warning = lambda text, **kw: warnings.append(text)
    types = {"node": np.uint32}
    if "case" in fields and isinstance(fields["case"][0], int):
        types["case"] = np.int32                  # signed: a negative case reaches the check
    header = Header(frame_id="roi")
    header.stamp.sec, header.stamp.nanosec = client.new_stamp()
    future = client.expect((header.stamp.sec, header.stamp.nanosec))
    pub = {"contact_query": client._contact, "force_query": client._force, "displacement_query": client._disp}[topic]
    pub.publish(create_cloud(header, {k: np.asarray(v) for k, v in fields.items()}, dtypes=types))
    assert h.spin_until(future.done)
    with pytest.raises(QueryRejected):
        future.result()
    assert len(warnings) == 1 and __import__("re").search(reason, warnings[0]), warnings
    assert server.n_rejected == 1


def test_a_contact_query_before_any_model_gets_an_empty_contact_cloud(h):
    server = h.add(DeformationServer, SMALL, boundary="cbc")
    node = h.plain_node("tester")
    got = []
    node.create_subscription(PointCloud2, "contact", got.append, RELIABLE)
    client = DeformationClient(node)
    assert h.spin_until(lambda: client._contact.get_subscription_count() > 0 and
                        client._contact_sub.get_publisher_count() > 0)
    future = client.query_contact("force", [[0.0, 0.0, 0.1]], [3])
    assert h.spin_until(future.done)
    with pytest.raises(QueryRejected):
        future.result()
    assert got and got[0].width == 0 and [f.name for f in got[0].fields][:2] == ["node", "case"]
    assert server.n_rejected == 1


def _published(server):
    """Capture what the server publishes on ``contact`` (the bytes of the fast path, or clouds)."""
    out = []
    server._contact_pub.publish = out.append
    return out


def _cloud(answer):
    from rclpy.serialization import deserialize_message
    return deserialize_message(answer, PointCloud2) if isinstance(answer, bytes) else answer


def test_one_point_contact_queries_answer_from_their_bytes_as_the_general_path_does(h):
    """The fast path (contact_wire) and the general path (deserialized, cases.py) give the same answer cloud."""
    from rclpy.serialization import serialize_message
    server, client, core = serve(h)
    assert server._wire.enabled
    skin, out = server.roi.classes["surface"], _published(server)
    for k, (node, f) in enumerate([(skin[0], [0.0, 0.0, -0.05]), (skin[7], [0.01, -0.02, 0.03]),
                                   (skin[-1], [1e-6, 0.0, 0.0])]):
        header = Header(frame_id="roi")
        header.stamp.sec, header.stamp.nanosec = 40 + k, 7 * k
        msg = cases_to_cloud(header, "force", [f], [node])
        server._on_contact(serialize_message(msg))
        server._on_cases(msg, None, True)
        fast, general = out[-2:]
        assert isinstance(fast, bytes) and not isinstance(general, bytes)
        fast = _cloud(fast)
        assert fast.header == general.header and fast.fields == general.fields
        assert (fast.width, fast.point_step, fast.row_step, fast.is_dense) == \
            (general.width, general.point_step, general.row_step, general.is_dense)
        a, b = contact_from_cloud(fast), contact_from_cloud(general)
        assert a["node"].tolist() == [node] and a["case"].tolist() == [0]
        F = np.zeros((server.roi.mesh.n_nodes, 3))
        F[node] = f
        close(a["u"], b["u"])
        close(a["u"], core.solve(forces=F)[[node]])
    assert server.paths["columns"] == 6 and server.paths["solve"] == 0 and server.n_rejected == 0
    # through DDS (the sender's bytes are padded to a multiple of 4): answered from the bytes, as bytes
    del server._contact_pub.publish
    sent, publish = [], server._contact_pub.publish
    server._contact_pub.publish = lambda m: (sent.append(type(m)), publish(m))
    for node in skin[:3]:
        a = result(h, client.query_contact("force", [[0.0, 0.02, -0.04]], [node]))
        F = np.zeros((server.roi.mesh.n_nodes, 3))
        F[node] = [0.0, 0.02, -0.04]
        assert a.nodes.tolist() == [node] and a.f is None
        close(a.u, core.solve(forces=F)[[node]])
    assert sent == [bytes] * 3 and server.paths["columns"] == 9


def test_one_point_queries_the_fast_path_leaves_are_answered_or_rejected_by_the_general_path(h):
    from rclpy.serialization import serialize_message
    server, client, core = serve(h)
    warnings, out = [], _published(server)
    server.get_logger().warning = lambda text, **kw: warnings.append(text)
    interior = np.setdiff1d(np.arange(server.roi.mesh.n_nodes), server.model.responses.nodes)
    interior = int(interior[~np.isin(interior, server.roi.fixed)][0])      # no columns: solved
    header = Header(frame_id="roi")
    server._on_contact(serialize_message(cases_to_cloud(header, "force", [[0.0, 0.0, 0.01]], [interior])))
    F = np.zeros((server.roi.mesh.n_nodes, 3))
    F[interior] = [0.0, 0.0, 0.01]
    assert not isinstance(out[-1], bytes)
    close(contact_from_cloud(out[-1])["u"], core.solve(forces=F)[[interior]])
    assert server.paths == {"columns": 0, "solve": 1}
    too_big = 10 * server.bounds.force
    server._on_contact(serialize_message(cases_to_cloud(header, "force", [[0.0, 0.0, too_big]], [3])))
    assert out[-1].width == 0 and "beyond the plausibility bound" in warnings[-1], warnings
    server._on_contact(serialize_message(cases_to_cloud(Header(frame_id="elsewhere"), "force", [[0, 0, 0.01]], [3])))
    assert out[-1].width == 0 and "frame_id 'elsewhere'" in warnings[-1], warnings
    assert server.n_rejected == 2 and len(warnings) == 2


def test_contact_query_bytes_that_do_not_deserialize_are_rejected_naming_why(h):
    from rclpy.serialization import serialize_message
    server, client, core = serve(h)
    warnings = []
    server.get_logger().warning = lambda text, **kw: warnings.append(text)
    node = int(server.roi.classes["surface"][0])
    raw = serialize_message(cases_to_cloud(Header(frame_id="roi"), "force", [[0.0, 0.0, 0.01]], [node]))
    client._contact.publish(raw[:len(raw) // 2])                 # cut short: not a PointCloud2
    assert h.spin_until(lambda: server.n_rejected == 1)
    assert len(warnings) == 1 and "do not deserialize as a PointCloud2" in warnings[0], warnings
    a = result(h, client.query_contact("force", [[0.0, 0.0, 0.01]], [node]))     # and it still answers
    assert a.nodes.tolist() == [node] and server.n_received == 2
