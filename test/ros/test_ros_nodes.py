"""The three nodes in process (private Context, one executor): estimates and answers against the core."""
from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import yaml
from rclpy.parameter import Parameter
from scipy.spatial import cKDTree
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from cbc_ros.core.cbc.compliance import Compliance
from cbc_ros.core.cbc.estimators import EquationErrorEstimator
from cbc_ros.core.cbc.output_error import OutputErrorEstimator
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
from cbc_ros.core.scene.config import conventional_boundary
from cbc_ros.core.scene.interactions import distinct_directions
from cbc_ros.ros.client import GROUND_TRUTH, DeformationClient, QueryRejected, QueryTimeout, topics, wait
from cbc_ros.ros.msgs.compliance_cloud import compliance_from_cloud, compliance_to_cloud
from cbc_ros.ros.msgs.observation_cloud import observation_from_cloud
from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
from cbc_ros.ros.nodes.scanner_node import PhantomScanner
from cbc_ros.ros.nodes.server_node import DeformationServer
from cbc_ros.ros.runtime.params import ParameterError, config_file
from cbc_ros.ros.runtime.plumbing import LATCHED, RELIABLE
from ros_harness import SMALL, TINY, Harness

F32 = {"rtol": 1.2e-7, "atol": 1e-15}            # answers carry float32 values (one rounding, 2**-24 relative)


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


class Rig:
    """Scanner, estimator, server and a test node with a deformation client, on one harness."""

    def __init__(self, h, scene, state_file, **estimator):
        self.h = h
        self.scanner = h.add(PhantomScanner, scene)
        self.estimator = h.add(ComplianceEstimator, scene, {"state_file": str(state_file)}, estimator)
        self.server = h.add(DeformationServer, scene, {k: v for k, v in estimator.items() if k == "model"})
        self.node = h.plain_node("tester")
        self.observed = []
        self.node.create_subscription(PointCloud2, "observations", self.observed.append, RELIABLE)
        self.compliance = []
        self.node.create_subscription(PointCloud2, "compliance", self.compliance.append, LATCHED)
        self.client = DeformationClient(self.node)
        self.truth = DeformationClient(self.node, **topics(GROUND_TRUTH))
        self.scan_client = self.node.create_client(Trigger, "phantom_scanner/scan")

    def scan(self):
        """One palpation; waits until the estimator took it in and the server swapped the model."""
        self.h.scan_and_swap(self.scan_client, self.observed, self.server, 30)

    def observations(self, roi):
        tree = cKDTree(roi.mesh.points)
        return [observation_from_cloud(m, roi, tree, "roi", 1e-6) for m in self.observed]

    def ask(self, *futures):
        assert self.h.spin_until(lambda: all(f.done() for f in futures))
        return [f.result() for f in futures]


def test_estimate_and_answers_match_the_core(h, tmp_path):
    rig = Rig(h, SMALL, tmp_path / "state.json")
    for _ in range(3):
        rig.scan()
    roi = rig.estimator.roi
    core = EquationErrorEstimator(roi, "diag")
    for obs in rig.observations(roi):
        core.update(obs.u, obs.manipulated)
    expected = core.estimate()
    got = compliance_from_cloud(rig.compliance[-1], roi, cKDTree(roi.mesh.points), "roi", 1e-6)
    np.testing.assert_allclose(got.blocks, expected.blocks, rtol=1e-12, atol=1e-12 * np.abs(expected.blocks).max())

    solver = RoiSolver(roi, expected)
    forces = np.array([[0.0, 0.0, -0.02], [0.01, 0.0, 0.0]])
    points = np.array([[0.031, 0.029, 0.055], [0.024, 0.036, 0.043]])            # between nodes
    stamp = rig.client.new_stamp()
    truth, answer = rig.ask(rig.truth.query_force(forces, points=points, stamp=stamp),
                            rig.client.query_force(forces, points=points, stamp=stamp))
    assert answer.stamp == truth.stamp == stamp
    f_nodal = rig.server.locator.spread(points, forces, roi.mesh.n_nodes)
    np.testing.assert_allclose(answer.u, solver.solve(forces=f_nodal), **F32)
    scene = rig.scanner.scene                                         # ground truth: the full model
    f_full = np.zeros((scene.full.n_nodes, 3))
    f_full[scene.sub.node_map] = f_nodal
    u_full = LinearSolver(scene.K_full, node_dofs(scene.fixed, 3)).solve(f_full.ravel())[0].reshape(-1, 3)
    np.testing.assert_allclose(truth.u, u_full[scene.sub.node_map], **F32)
    (disp,) = rig.ask(rig.client.query_displacement([[0.0, 0.0, -1e-3]], nodes=[51]))
    np.testing.assert_allclose(disp.u, solver.solve(nodes=[51], values=[[0.0, 0.0, -1e-3]]), **F32)
    np.testing.assert_allclose(disp.u[51], [0.0, 0.0, -1e-3], **F32)


def config_overrides(name: str) -> dict:
    """A shipped parameter file as flat overrides (nested keys joined with dots)."""
    values = yaml.safe_load(config_file(name).read_text())["/**"]["ros__parameters"]
    flat = {f"scene.{k}": v for k, v in values.pop("scene").items()}
    return dict(values, **flat)


def test_2d_phantom_config_end_to_end(h, tmp_path):
    cfg = config_overrides("phantom2d.yaml")
    cfg.update(estimator="equation_error", model="diag", frame_id="roi")
    rig = Rig(h, cfg, tmp_path / "state.json")
    for _ in range(3):
        rig.scan()
    roi = rig.server.roi
    assert roi.dim == 2
    core = EquationErrorEstimator(roi, "diag")
    for obs in rig.observations(roi):
        core.update(obs.u, obs.manipulated)
    solver = RoiSolver(roi, core.estimate())
    point = roi.mesh.points.mean(axis=0)
    (answer,) = rig.ask(rig.client.query_force([[0.0, -0.05]], points=[point]))
    f = rig.server.locator.spread(point[None], [[0.0, -0.05]], roi.mesh.n_nodes)
    np.testing.assert_allclose(answer.u[:, :2], solver.solve(forces=f), **F32)
    assert np.all(answer.u[:, 2] == 0)


def test_output_error_estimator_node_matches_the_core(h, tmp_path):
    rig = Rig(h, TINY, tmp_path / "state.json", estimator="output_error", model="block")
    roi = rig.estimator.roi
    core = OutputErrorEstimator(roi, "block", alpha=rig.estimator.get_parameter("alpha").value)
    for k in range(2):                                # one estimate per scan, as the node did
        rig.scan()
        obs = rig.observations(roi)[-1]
        core.update(obs.u, obs.manipulated)
        expected = core.estimate()
    got = rig.estimator.latest[0]
    np.testing.assert_allclose(got.blocks, expected.blocks, rtol=1e-10, atol=1e-10 * np.abs(expected.blocks).max())


def test_restart_restores_the_estimate_and_late_joiners_get_it(h, tmp_path):
    path = tmp_path / "state.json"
    rig = Rig(h, SMALL, path)
    rig.scan()
    rig.scan()
    before = rig.estimator.latest[0]
    assert path.exists()
    h.remove(rig.estimator)
    h.remove(rig.server)
    again = h.add(ComplianceEstimator, SMALL, state_file=str(path))
    assert again.estimator.n_observations == 2
    np.testing.assert_array_equal(again.latest[0].blocks, before.blocks)
    late = h.add(DeformationServer, SMALL)                       # transient local: gets it on joining
    assert h.spin_until(lambda: late.model is not None and late.wait_idle(0))
    np.testing.assert_array_equal(late.model.solver.A.toarray(), RoiSolver(again.roi, before).A.toarray())
    rig.estimator, rig.server = again, late
    rig.scan()                                                   # the restored statistics carry on
    core = EquationErrorEstimator(again.roi, "diag")
    for o in rig.observations(again.roi):
        core.update(o.u, o.manipulated)
    np.testing.assert_allclose(again.latest[0].blocks, core.estimate().blocks, rtol=1e-12,
                               atol=1e-12 * np.abs(before.blocks).max())
    reset = h.call(rig.node.create_client(Trigger, "compliance_estimator/reset"), Trigger.Request())
    assert reset.success and h.spin_until(lambda: again.wait_idle(0) and again.estimator.n_observations == 0)
    assert not path.exists() and again.latest is None


def test_scan_nobody_hears_is_refused(h):
    scanner = h.add(PhantomScanner, SMALL)
    node = h.plain_node("tester")
    response = h.call(node.create_client(Trigger, "phantom_scanner/scan"), Trigger.Request())
    assert not response.success and "nobody subscribes" in response.message and scanner.n_scans == 0


def test_writable_parameters_follow_and_ranges_hold(h):
    scanner = h.add(PhantomScanner, SMALL)
    assert scanner.set_parameters([Parameter("snr", value=20.0)])[0].successful and scanner.snr == 20.0
    assert not scanner.set_parameters([Parameter("snr", value=-1.0)])[0].successful and scanner.snr == 20.0
    assert not scanner.set_parameters([Parameter("scene.mesh_scale", value=2.0)])[0].successful   # read-only
    desc = scanner.describe_parameter("palpation_magnitude")
    assert desc.floating_point_range[0].to_value == 1.0 and desc.description


def test_conventional_server_matches_core_baseline(h):
    server = h.add(DeformationServer, SMALL, boundary="all_fix")
    node = h.plain_node("tester")
    client = DeformationClient(node)
    assert h.spin_until(client.server_ready)
    fut = client.query_force([[0.0, 0.0, -0.05]], nodes=[60])
    assert h.spin_until(fut.done)
    expected = RoiSolver(server.roi, **conventional_boundary(server.roi, "all_fix"))
    f = np.zeros((server.roi.mesh.n_nodes, 3))
    f[60] = [0.0, 0.0, -0.05]
    np.testing.assert_allclose(fut.result().u, expected.solve(forces=f), **F32)
    bottom = conventional_boundary(server.roi, "bottom")["fixed"][0]
    assert np.abs(fut.result().u[bottom]).max() == 0.0
    status = json.loads(h.call(node.create_client(Trigger, "deformation_server/status"), Trigger.Request()).message)
    assert status["boundary"] == "all_fix" and status["version"] == 1 and status["stamp"] is None   # no estimate


def test_reset_tells_late_joiners_there_is_no_estimate(h, tmp_path):
    rig = Rig(h, SMALL, tmp_path / "state.json")
    rig.scan()
    served = rig.server.model
    fields = [(f.name, f.datatype) for f in rig.compliance[-1].fields]
    assert h.call(rig.node.create_client(Trigger, "compliance_estimator/reset"), Trigger.Request()).success
    assert h.spin_until(lambda: rig.estimator.wait_idle(0) and rig.server.wait_idle(0) and rig.server.estimate_reset)
    late = []
    rig.node.create_subscription(PointCloud2, "compliance", late.append, LATCHED)
    assert h.spin_until(lambda: late)
    assert late[-1].width * late[-1].height == 0 and [(f.name, f.datatype) for f in late[-1].fields] == fields
    assert rig.server.model is served                           # the last good model stays in use
    status = json.loads(h.call(rig.node.create_client(Trigger, "deformation_server/status"),
                               Trigger.Request()).message)
    assert status["estimate_reset"] and status["version"] == 1 and status["stamp"] == list(served.stamp)
    newcomer = h.add(DeformationServer, SMALL, boundary="cbc")
    newcomer.get_logger().info("late server")
    assert h.spin_until(lambda: newcomer.estimate_reset and newcomer.wait_idle(0)) and newcomer.model is None
    rig.scan()                                                  # a new estimate: one observation only
    assert not rig.server.estimate_reset and rig.server.model.version == 2
    assert rig.estimator.estimator.n_observations == 1


def test_persist_false_neither_reads_nor_writes_the_state_file(h, tmp_path):
    path = tmp_path / "state.json"
    path.write_text("not a state file")
    rig = Rig(h, SMALL, path, persist=False)
    rig.scan()
    assert rig.estimator.estimator.n_observations == 1 and path.read_text() == "not a state file"
    assert h.call(rig.node.create_client(Trigger, "compliance_estimator/reset"), Trigger.Request()).success
    assert h.spin_until(lambda: rig.estimator.wait_idle(0) and rig.estimator.latest is None)
    assert path.read_text() == "not a state file"
    assert "persist:=false" in rig.estimator.describe_parameter("persist").description


def test_scanner_and_server_read_displacement_queries_with_the_same_snap_distance(h):
    scanner = h.add(PhantomScanner, SMALL, snap_distance=2e-3)
    server = h.add(DeformationServer, SMALL, boundary="bottom", snap_distance=2e-3)
    node = h.plain_node("tester")
    client, truth = DeformationClient(node), DeformationClient(node, **topics(GROUND_TRUTH))
    assert h.spin_until(lambda: client.server_ready() and truth.server_ready())
    roi = server.roi
    target = int(np.argmin(np.linalg.norm(roi.mesh.points - [0.03, 0.03, 0.05], axis=1)))
    point = roi.mesh.points[target] + [3e-3, 0.0, 0.0]                 # 3 mm from its nearest node
    value = [[0.0, 0.0, -1e-3]]

    def ask():
        stamp = client.new_stamp()
        futures = (truth.query_displacement(value, points=[point], stamp=stamp),
                   client.query_displacement(value, points=[point], stamp=stamp))
        assert h.spin_until(lambda: all(f.done() for f in futures))
        return futures

    for future in ask():                                             # beyond 2 mm: neither answers
        with pytest.raises(QueryRejected):
            future.result()
    for n in (scanner, server):
        assert n.set_parameters([Parameter("snap_distance", value=5e-3)])[0].successful
    gt, answer = (f.result() for f in ask())                         # within 5 mm: both, at the same node
    for u in (gt.u, answer.u):
        np.testing.assert_allclose(u[target], value[0], atol=1e-15)


def test_model_parameter_is_checked_and_no_compliance_message_kills_the_server(h, monkeypatch, capfd):
    with pytest.raises(ParameterError,
                       match="parameter 'model' must be one of \\['diag', 'block', 'padding'\\], got 'full'"):
        DeformationServer(context=h.context, parameter_overrides=[Parameter("model", value="full")])
    server = h.add(DeformationServer, SMALL)
    node = h.plain_node("tester")
    pub = node.create_publisher(PointCloud2, "compliance", LATCHED)
    roi = server.roi
    comp = Compliance(roi.interface, np.eye(3) * 100.0 * np.ones((roi.interface.size, 1, 1)))
    h.wait_matched(pub)
    pub.publish(compliance_to_cloud(Header(frame_id="roi"), comp, roi.mesh.points))
    assert h.spin_until(lambda: server.model is not None and server.wait_idle(0))
    model, received, rejected = server.model, server.n_received, server.n_rejected

    def unexpected(*args, **kwargs):
        raise TypeError("an error nobody foresaw")
    monkeypatch.setattr("cbc_ros.ros.nodes.server_node.compliance_from_cloud", unexpected)
    capfd.readouterr()
    pub.publish(compliance_to_cloud(Header(frame_id="roi"), comp, roi.mesh.points))
    assert h.spin_until(lambda: server.n_received > received)
    assert server.n_rejected == rejected + 1 and server.model is model
    warnings = [line for line in capfd.readouterr().err.splitlines() if "compliance dropped" in line]
    assert len(warnings) == 1 and "TypeError: an error nobody foresaw" in warnings[0]


def test_blocking_wait_for_scripts_that_spin_elsewhere(h):
    server = h.add(DeformationServer, SMALL, boundary="bottom")
    client = DeformationClient(h.plain_node("script"))
    spinner = threading.Thread(target=h.executor.spin, daemon=True)
    spinner.start()
    deadline = time.monotonic() + 10
    while not client.server_ready() and time.monotonic() < deadline:
        time.sleep(0.01)
    p = server.roi.mesh.points
    top = int(np.argmax(p[:, 2] - np.abs(p[:, 0] - 0.03) - np.abs(p[:, 1] - 0.03)))     # top centre
    answer = wait(client.query_displacement([[0.0, 0.0, -1e-3]], nodes=[top]), timeout=5)
    expected = RoiSolver(server.roi, **conventional_boundary(server.roi, "bottom"))
    np.testing.assert_allclose(answer.u, expected.solve(nodes=[top], values=[[0.0, 0.0, -1e-3]]), **F32)
    h.executor.shutdown()
    spinner.join(5)


def test_unanswerable_queries_are_rejected_and_unheard_ones_time_out(h):
    server = h.add(DeformationServer, SMALL)                    # cbc, but no estimate yet
    node = h.plain_node("tester")
    client = DeformationClient(node)
    assert h.spin_until(client.server_ready)
    fut = client.query_force([[0.0, 0.0, 1.0]], nodes=[3])
    assert h.spin_until(fut.done)
    with pytest.raises(QueryRejected):
        fut.result()
    status = json.loads(h.call(node.create_client(Trigger, "deformation_server/status"), Trigger.Request()).message)
    assert status["version"] == 0 and status["rejected"] == 1 and server.model is None
    lost = DeformationClient(node, force_topic="nobody_listens", answer_topic="nobody_answers")
    fut = lost.query_force([[0.0, 0.0, 1.0]], nodes=[3], timeout=0.2)
    assert h.spin_until(fut.done, 5)
    with pytest.raises(QueryTimeout):
        fut.result()


def test_model_swap_is_atomic(h):
    """Queries answered while new estimates are built get the old model or the new one, never a mix."""
    server = h.add(DeformationServer, SMALL, float_type="float64")          # exact answers tell the models apart
    node = h.plain_node("tester")
    pub = node.create_publisher(PointCloud2, "compliance", LATCHED)
    client = DeformationClient(node)
    roi = server.roi
    comps = [Compliance(roi.interface, np.eye(3) * k * np.ones((roi.interface.size, 1, 1))) for k in (50.0, 400.0)]
    h.wait_matched(pub)
    pub.publish(compliance_to_cloud(Header(frame_id="roi"), comps[0], roi.mesh.points))
    assert h.spin_until(lambda: server.model is not None and server.wait_idle(0))
    f = np.zeros((roi.mesh.n_nodes, 3))
    f[60] = [0.0, 0.0, -0.05]
    candidates = [RoiSolver(roi, c).solve(forces=f) for c in comps]
    assert h.spin_until(client.server_ready)
    futures = []
    pub.publish(compliance_to_cloud(Header(frame_id="roi"), comps[1], roi.mesh.points))
    for _ in range(30):
        futures.append(client.query_force([[0.0, 0.0, -0.05]], nodes=[60]))
        h.executor.spin_once(timeout_sec=0.001)
    assert h.spin_until(lambda: all(x.done() for x in futures) and server.wait_idle(0))
    for fut in futures:
        u = fut.result().u
        assert min(np.abs(u - c).max() for c in candidates) <= 1e-12 * np.abs(candidates[0]).max()
    assert server.model.version == 2


def test_the_scanner_scans_each_distinct_direction_once_and_says_how_many(capfd):
    """Issue 24, item 17: grid [3, 4] holds -z four times of 12; the scanner scans the 9 distinct directions
    in turn and its start-up log says so."""
    h = Harness()
    try:
        scanner = h.add(PhantomScanner, SMALL, palpation_grid=[3, 4])
        assert len(scanner.directions) == 9
        values = np.array([scanner.palpation(k)[1] for k in range(9)])
        gaps = np.linalg.norm(values[:, None] - values[None], axis=2) + np.eye(9)
        assert gaps.min() > 1e-9 and np.allclose(values[9 % 9], scanner.palpation(9)[1])
    finally:
        h.close()
    assert "9 distinct directions (grid [3, 4]: 12, 3 repeated)" in capfd.readouterr().err


def test_the_scanner_palpates_sideways_round_the_up_axis_with_the_ring(capfd):
    """palpation_directions 'ring': eight directions normal to the ROI's up axis, evenly spaced, then the push
    along -up, in turn; 'both': the grid's, then the ring's it lacks; a value it does not know is refused by name."""
    h = Harness()
    try:
        scanner = h.add(PhantomScanner, SMALL, palpation_directions="ring")
        up = scanner.scene.roi.up
        values = np.array([scanner.palpation(k)[1] for k in range(9)]) / scanner.d0
        assert np.allclose(values[:8] @ up, 0.0, atol=1e-12) and np.allclose(values[8], -up)
        assert np.allclose(np.linalg.norm(values, axis=1), 1.0)
        assert np.allclose(np.sum(values[:7] * values[1:8], axis=1), np.cos(np.pi / 4))
        both = h.add(PhantomScanner, SMALL, palpation_directions="both", palpation_grid=[2, 2])
        assert np.allclose(both.directions[:3], distinct_directions(3, [2, 2]))      # the grid's, then the ring's
        assert len(both.directions) == 3 + 9 - 3          # the grid's +y, -x and -z (= -up) are on the ring
        with pytest.raises(ParameterError, match="palpation_directions"):
            h.add(PhantomScanner, SMALL, palpation_directions="spiral")
    finally:
        h.close()
    assert "9 distinct directions (a ring round the up axis and the push)" in capfd.readouterr().err


def test_the_cores_warnings_are_logged_as_the_nodes_own(capfd):
    """Issue 24, item 13: a core warning (unused mesh nodes dropped) was a bare stderr line beside the node's log."""
    import logging
    from cbc_ros.ros.runtime.plumbing import _ToRclpy
    core = logging.getLogger("cbc_ros.core.scene.config")
    handler = _ToRclpy("phantom_scanner")
    logging.getLogger("cbc_ros").addHandler(handler)
    try:
        capfd.readouterr()
        core.warning("m.vtu: dropped %d unused node(s)", 2)
        core.info("not forwarded")
    finally:
        logging.getLogger("cbc_ros").removeHandler(handler)
    lines = [x for x in capfd.readouterr().err.splitlines() if "unused" in x or "forwarded" in x]
    assert len(lines) == 1 and lines[0].startswith("[WARN]") and "[phantom_scanner]: cbc_ros.core.scene.config: " \
        "m.vtu: dropped 2 unused node(s)" in lines[0]
