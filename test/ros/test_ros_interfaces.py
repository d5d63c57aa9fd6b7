"""The nodes' ROS interfaces in process: names, the latched roi cloud, the marker, /diagnostics, the
observation assumption and the INFO lines that say what happened (docs/interfaces.md)."""
from __future__ import annotations

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker

from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.scene.config import conventional_boundary
from cbc_ros.ros.client import GROUND_TRUTH, DeformationClient, topics
from cbc_ros.ros.msgs.marker import marker_arrays, surface_triangles
from cbc_ros.ros.msgs.observation_cloud import observation_to_cloud
from cbc_ros.ros.msgs.roi_cloud import roi_from_cloud
from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
from cbc_ros.ros.nodes.scanner_node import PhantomScanner
from cbc_ros.ros.nodes.server_node import DeformationServer
from cbc_ros.ros.runtime.diagnostics import QOS as DIAGNOSTICS_QOS
from cbc_ros.ros.runtime.plumbing import LATCHED, RELIABLE
from cbc_ros.ros.runtime.publishers import QOS as MARKER_QOS, RoiListener
from ros_harness import SMALL, Harness


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def test_services_are_node_private_and_ground_truth_has_its_own_topics(h, tmp_path):
    scanner = h.add(PhantomScanner, SMALL)
    h.add(ComplianceEstimator, SMALL, state_file=str(tmp_path / "s.json"))
    server = h.add(DeformationServer, SMALL, boundary="bottom")
    node = h.plain_node("tester")
    names = lambda: {n for n, _ in node.get_service_names_and_types()}  # noqa: E731
    want = {"/phantom_scanner/scan", "/compliance_estimator/reset", "/compliance_estimator/status",
            "/deformation_server/status"}
    assert h.spin_until(lambda: want <= names())
    assert not {"/scan", "/reset"} & names()
    topics_now = lambda: dict(node.get_topic_names_and_types())  # noqa: E731
    assert h.spin_until(lambda: {"/ground_truth/force_query", "/ground_truth/deformation", "/roi",
                                 "/diagnostics"} <= set(topics_now()))
    assert node.count_subscribers("/force_query") == 1                          # the server only
    assert node.count_subscribers("/ground_truth/force_query") == 1             # the scanner only

    client, truth = DeformationClient(node), DeformationClient(node, **topics(GROUND_TRUTH))
    assert h.spin_until(lambda: client.server_ready() and truth.server_ready())
    queried = scanner.n_received
    fut = client.query_force([[0.0, 0.0, -0.02]], nodes=[51])
    assert h.spin_until(fut.done)
    assert fut.result().nodes.size == server.roi.mesh.n_nodes and scanner.n_received == queried
    fut = truth.query_force([[0.0, 0.0, -0.02]], nodes=[51])
    assert h.spin_until(fut.done) and scanner.n_received == queried + 1


def test_roi_cloud_is_latched_and_gives_exact_rest_positions_and_classes(h):
    server = h.add(DeformationServer, SMALL, boundary="bottom", float_type="float64")
    node = h.plain_node("late_joiner")
    got = []
    node.create_subscription(PointCloud2, "roi", got.append, LATCHED)
    listener = RoiListener(node)
    assert h.spin_until(lambda: got and listener.roi is not None)
    roi = roi_from_cloud(got[0])
    assert got[0].header.frame_id == "roi" and listener.error is None
    np.testing.assert_array_equal(listener.roi.node_class, roi.node_class)
    np.testing.assert_array_equal(roi.points, server.roi.mesh.points)            # float64: no rounding
    for name, nodes in server.roi.classes.items():
        np.testing.assert_array_equal(roi.of_class(name), nodes)
    # a client that knows only the roi cloud: rest + u of an answer is the deformed position, exact in float64
    client = DeformationClient(node)
    assert h.spin_until(client.server_ready)
    fut = client.query_force([[0.0, 0.0, -0.02]], nodes=[51])
    assert h.spin_until(fut.done)
    f = np.zeros((server.roi.mesh.n_nodes, 3))
    f[51] = [0.0, 0.0, -0.02]
    expected = RoiSolver(server.roi, **conventional_boundary(server.roi, "bottom")).solve(forces=f)
    np.testing.assert_allclose(fut.result().u, expected, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("period", [0.0, 0.1])
def test_marker_draws_the_newest_answer_while_subscribed(h, period):
    server = h.add(DeformationServer, SMALL, boundary="bottom", marker_period=period)
    node = h.plain_node("rviz")
    markers = []
    node.create_subscription(Marker, "deformation_marker", markers.append, MARKER_QOS)
    client = DeformationClient(node)
    assert h.spin_until(lambda: client.server_ready() and server._marker._pub.get_subscription_count() == 1)
    futures = [client.query_force([[0.0, 0.0, -0.01 * (k + 1)]], nodes=[51]) for k in range(4)]
    assert h.spin_until(lambda: all(f.done() for f in futures))
    answers = [f.result() for f in futures]
    newest = max(answers, key=lambda a: a.stamp)
    stamp = lambda m: (m.header.stamp.sec, m.header.stamp.nanosec)  # noqa: E731
    assert h.spin_until(lambda: markers and stamp(markers[-1]) == newest.stamp)
    if period == 0:                                               # one built per answer
        assert server._marker.n_sent == len(answers)
    assert 1 <= server._marker.n_sent <= len(answers)
    got = [stamp(m) for m in markers]                             # keep-last 1: a slow reader may miss some
    assert got == sorted(got) and set(got) <= {a.stamp for a in answers}
    marker = markers[-1]
    tri = surface_triangles(server.roi.mesh)
    pts, rgba = marker_arrays(marker)
    u = newest.u[np.argsort(newest.nodes)]
    np.testing.assert_allclose(pts, (server.roi.mesh.points + u)[tri.ravel()], rtol=1e-7, atol=1e-12)
    mag = np.linalg.norm(u, axis=1)
    np.testing.assert_allclose(rgba[:, 0], (mag / mag.max())[tri.ravel()], atol=1e-6)   # red: |u| / max |u|
    np.testing.assert_allclose(rgba[:, 2], 1.0 - rgba[:, 0], atol=1e-6)


def test_no_marker_work_without_a_subscriber_and_none_when_turned_off(h):
    server = h.add(DeformationServer, SMALL, boundary="bottom")
    off = h.add(DeformationServer, SMALL, boundary="bottom", marker=False, diagnostics_period=0.0)
    assert off._marker is None
    assert server._marker.publish(Header(frame_id="roi"), np.zeros_like(server.roi.mesh.points)) is False


def _status(arrays, name):
    found = [s for a in arrays for s in a.status if s.name == name]
    return found[-1] if found else None


def test_diagnostics_report_model_estimate_and_counters(h, tmp_path):
    est = h.add(ComplianceEstimator, SMALL, state_file=str(tmp_path / "s.json"), diagnostics_period=0.1)
    server = h.add(DeformationServer, SMALL, diagnostics_period=0.1)
    h.add(PhantomScanner, SMALL, diagnostics_period=0.1)
    node = h.plain_node("monitor")
    arrays = []
    node.create_subscription(DiagnosticArray, "/diagnostics", arrays.append, DIAGNOSTICS_QOS)
    names = ("deformation_server: model", "compliance_estimator: estimate", "phantom_scanner: scanner")
    assert h.spin_until(lambda: all(_status(arrays, n) for n in names))
    srv = _status(arrays, names[0])
    assert srv.level == DiagnosticStatus.WARN and "no compliance estimate" in srv.message
    values = {kv.key: kv.value for kv in srv.values}
    assert values["model_version"] == "0" and values["estimate_age_s"] == "none"
    assert {"received", "rejected", "overloaded", "boundary", "estimate_stamp"} <= set(values)
    est_values = {kv.key: kv.value for kv in _status(arrays, names[1]).values}
    assert {"n_observations", "estimate_age_s", "persistence_errors", "received", "rejected"} <= set(est_values)

    scan = node.create_client(Trigger, "phantom_scanner/scan")
    assert h.spin_until(lambda: node.count_subscribers("/observations") >= 1)
    assert h.call(scan, Trigger.Request()).success
    assert h.spin_until(lambda: server.model is not None, 30)
    arrays.clear()
    assert h.spin_until(lambda: _status(arrays, names[0]) is not None and _status(arrays, names[1]) is not None)
    srv, est_status = _status(arrays, names[0]), _status(arrays, names[1])
    assert srv.level == DiagnosticStatus.OK and "version 1" in srv.message
    values = {kv.key: kv.value for kv in srv.values}
    assert values["model_version"] == "1" and 0.0 <= float(values["estimate_age_s"]) < 30.0
    assert {kv.key: kv.value for kv in est_status.values}["n_observations"] == str(est.estimator.n_observations)


def test_observation_without_a_manipulated_node_is_rejected_and_the_estimate_kept(h, tmp_path, capfd):
    est = h.add(ComplianceEstimator, SMALL, state_file=str(tmp_path / "s.json"))
    node = h.plain_node("tracker")
    pub = node.create_publisher(PointCloud2, "observations", RELIABLE)
    h.wait_matched(pub)
    roi = est.roi
    u = np.zeros((roi.mesh.n_nodes, 3))
    u[:, 2] = -1e-4 * roi.mesh.points[:, 2] / roi.mesh.points[:, 2].max()       # loaded, nothing flagged
    capfd.readouterr()
    pub.publish(observation_to_cloud(Header(frame_id="roi"), roi.mesh.points, u, []))
    assert h.spin_until(lambda: est.n_rejected == 1)
    assert h.spin_until(lambda: est.wait_idle(0)) and est.estimator.n_observations == 0 and est.latest is None
    err = capfd.readouterr().err
    assert "observation dropped" in err and "no manipulated node" in err


def test_info_lines_tell_when_each_node_is_ready_and_what_it_did(h, tmp_path, capfd):
    capfd.readouterr()
    h.add(PhantomScanner, SMALL)
    est = h.add(ComplianceEstimator, SMALL, state_file=str(tmp_path / "s.json"))
    server = h.add(DeformationServer, SMALL)
    node = h.plain_node("tester")
    scan = node.create_client(Trigger, "phantom_scanner/scan")
    assert h.spin_until(lambda: node.count_subscribers("/observations") >= 1)
    assert h.call(scan, Trigger.Request()).success
    assert h.spin_until(lambda: server.model is not None and server.wait_idle(0) and est.wait_idle(0), 30)
    lines = [line for line in capfd.readouterr().err.splitlines() if "[INFO]" in line]
    assert any("[deformation_server]" in line and "waiting for a compliance estimate" in line for line in lines)
    assert any("[phantom_scanner]" in line and "scan 1:" in line for line in lines)
    assert any("[compliance_estimator]" in line and "estimate of 1 observation(s) published" in line
               for line in lines)
    assert any("[deformation_server]" in line and "model version 1 in use" in line and line.endswith("ready")
               for line in lines)


def test_a_failed_state_file_write_is_counted_and_reported(h, tmp_path):
    blocker = tmp_path / "a_file"
    est = h.add(ComplianceEstimator, SMALL, state_file=str(blocker / "s.json"), diagnostics_period=0.1)
    blocker.rmdir()                                           # made at start-up; now a file: saves fail
    blocker.write_text("")
    node = h.plain_node("tracker")
    arrays = []
    node.create_subscription(DiagnosticArray, "/diagnostics", arrays.append, DIAGNOSTICS_QOS)
    pub = node.create_publisher(PointCloud2, "observations", RELIABLE)
    h.wait_matched(pub)
    roi = est.roi
    probe = int(roi.classes["surface"][0])
    u = np.zeros((roi.mesh.n_nodes, 3))
    u[:, 2] = -1e-4 * roi.mesh.points[:, 2] / roi.mesh.points[:, 2].max()
    pub.publish(observation_to_cloud(Header(frame_id="roi"), roi.mesh.points, u, [probe]))
    assert h.spin_until(lambda: est.latest is not None and est.wait_idle(0))      # published all the same
    arrays.clear()
    name = "compliance_estimator: estimate"
    assert h.spin_until(lambda: _status(arrays, name) is not None)
    status = _status(arrays, name)
    assert status.level == DiagnosticStatus.WARN and "state file write" in status.message
    assert {kv.key: kv.value for kv in status.values}["persistence_errors"] == "2"      # the journal append, the save
