"""The coupled padding model over ROS: its compliance cloud, every malformed one, the nodes end to end."""
from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.parameter import Parameter
from scipy.spatial import cKDTree
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from cbc_ros.core.cbc.compliance import CoupledCompliance
from cbc_ros.core.cbc.padding_fit import PaddingEstimator
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
from cbc_ros.core.scene.config import scene_from_config
from cbc_ros.ros.msgs.compliance_cloud import compliance_to_cloud
from cbc_ros.ros.msgs.observation_cloud import observation_from_cloud
from cbc_ros.ros.msgs.padding_cloud import GROUP_CODES, padding_from_cloud, padding_to_cloud
from cbc_ros.ros.msgs.point_cloud import CloudError, cloud_to_arrays, create_cloud
from cbc_ros.ros.msgs.queries import deformation_from_cloud, query_to_cloud
from cbc_ros.ros.msgs.rules import MessageError
from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
from cbc_ros.ros.nodes.scanner_node import PhantomScanner
from cbc_ros.ros.nodes.server_node import DeformationServer
from cbc_ros.ros.runtime.params import ParameterError
from cbc_ros.ros.runtime.plumbing import LATCHED, RELIABLE
from ros_harness import TINY, Harness

CONFIG = {k[len("scene."):]: v for k, v in TINY.items() if k.startswith("scene.")}


def palpated(scene, k=2):
    """A padding estimate from k full-model palpations at the top centre (one probe node)."""
    solver = LinearSolver(scene.K_full, node_dofs(scene.fixed, 3))
    probe = int(np.linalg.norm(scene.full.points - TINY["palpation_points"], axis=1).argmin())
    est = PaddingEstimator(scene.roi)
    for v in np.eye(3)[:k] * 4e-4:
        u = solver.solve(extra_dofs=node_dofs([probe], 3), extra_values=v)[0].reshape(-1, 3)
        est.update(u[scene.sub.node_map], [int(scene.sub.full_to_sub[probe])])
    return est


@pytest.fixture(scope="module")
def fitted():
    """(roi, estimator, its estimate, the cloud of it stamped (4, 5))."""
    scene = scene_from_config(CONFIG)
    est = palpated(scene)
    comp = est.estimate()
    msg = padding_to_cloud(Header(frame_id="roi"), comp, est.basis.labels)
    msg.header.stamp.sec, msg.header.stamp.nanosec = 4, 5
    return scene.roi, est, comp, msg


def test_round_trip_is_exact_on_a_basis_rebuilt_from_another_roi_object(fitted):
    roi, est, comp, msg = fitted
    kinds = {f.name: f.datatype for f in msg.fields}
    assert kinds == {"thickness": PointField.FLOAT64, "group": PointField.UINT8, "weight": PointField.FLOAT64,
                     "entry": PointField.UINT8}
    assert msg.width == len(est.basis.labels)
    other = scene_from_config(CONFIG).roi                        # the server's own ROI: its own basis build
    got = padding_from_cloud(msg, other, "roi").compliance(other)
    assert isinstance(got, CoupledCompliance) and got.meta["stamp"] == [4, 5]
    np.testing.assert_array_equal(got.nodes, comp.nodes)
    np.testing.assert_array_equal(got.coupled, comp.coupled)
    assert got.meta["weights_Pa"] == comp.meta["weights_Pa"]
    off = got.coupled.copy()                                    # the coupling is there, not just node blocks
    for k in range(got.nodes.size):
        off[3 * k:3 * k + 3, 3 * k:3 * k + 3] = 0
    assert np.abs(off).max() > 0.1 * np.abs(got.blocks).max()


def test_point_order_does_not_matter(fitted):
    roi, _, comp, msg = fitted
    order = np.random.default_rng(3).permutation(msg.width)
    shuffled = _edited(msg, lambda c: {k: v[order] for k, v in c.items()})
    np.testing.assert_array_equal(padding_from_cloud(shuffled, roi, "roi").compliance(roi).coupled, comp.coupled)


def test_2d_phantom_round_trip():
    from cbc_ros.ros.runtime.params import config_file, read_params_file, scene_config
    cfg = scene_config(read_params_file(config_file("phantom2d.yaml")))
    scene = scene_from_config(cfg)
    solver = LinearSolver(scene.K_full, node_dofs(scene.fixed, 2))
    probe = int(np.linalg.norm(scene.full.points - [0.07, 0.16], axis=1).argmin())
    est = PaddingEstimator(scene.roi)
    for v in np.eye(2) * 4.8e-4:
        u = solver.solve(extra_dofs=node_dofs([probe], 2), extra_values=v)[0].reshape(-1, 2)
        est.update(u[scene.sub.node_map], [int(scene.sub.full_to_sub[probe])])
    comp = est.estimate()
    msg = padding_to_cloud(Header(frame_id="phantom_roi"), comp, est.basis.labels)
    codes = set(cloud_to_arrays(msg, {"group": "uint"})["group"].tolist())
    groups = ("-x", "+x", "-y")                                             # the top centre: cut at sides, bottom
    assert codes == {GROUP_CODES[g] for g in (*groups, "all", "-x:y", "+x:y", "-y:x")}
    other = scene_from_config(cfg).roi
    got = padding_from_cloud(msg, other, "phantom_roi").compliance(other)
    np.testing.assert_array_equal(got.coupled, comp.coupled)
    np.testing.assert_array_equal(got.nodes, est.basis.nodes)


def test_empty_cloud_means_no_estimate_and_a_coupled_compliance_is_never_sent_node_wise(fitted):
    roi, est, comp, _ = fitted
    empty = padding_to_cloud(Header(frame_id="roi"), None)
    assert empty.width == 0 and {f.name for f in empty.fields} == {"thickness", "group", "weight", "entry"}
    assert padding_from_cloud(empty, roi, "roi", allow_empty=True) is None
    with pytest.raises(CloudError, match="empty"):
        padding_from_cloud(empty, roi, "roi")
    with pytest.raises(ValueError, match="coupling between interface nodes would be lost"):
        compliance_to_cloud(Header(frame_id="roi"), comp, roi.mesh.points)


def _edited(msg, edit):
    cols = cloud_to_arrays(msg, {"thickness": "float", "group": "uint", "weight": "float"})
    cols = edit({k: v.copy() for k, v in cols.items()})
    cloud = create_cloud(Header(frame_id="roi"), cols, dtypes={"group": np.uint8} if "group" in cols else None)
    cloud.header.stamp = msg.header.stamp
    return cloud


def _set(name, i, value):
    def edit(c):
        c[name][i] = value
        return c
    return edit


def _drop(i):
    return lambda c: {k: np.delete(v, i) for k, v in c.items()}


MALFORMED = {
    "negative weight": (_set("weight", 3, -2.5), "point 3: field 'weight' = -2.5"),
    "NaN weight": (_set("weight", 2, np.nan), "point 2: field 'weight' = nan"),
    "infinite weight": (_set("weight", 0, np.inf), "point 0: field 'weight' = inf"),
    "group code 0": (_set("group", 1, 0), "point 1: field 'group' = 0: unknown group code"),
    "group code 24": (_set("group", 4, 24), "point 4: field 'group' = 24: unknown group code"),
    "palpation point without covariance": (_set("group", 4, 23), "point 4: group 23 .palpation. needs the "
                                                                 "covariance's points"),
    "covariance point without entry field": (_set("group", 4, 22), "point 4: group 22 .covariance. needs the "
                                                                   "field 'entry'"),
    "base point without entry field": (_set("group", 4, 21), "point 4: group 21 .base. needs the field 'entry'"),
    "zero thickness": (_set("thickness", 5, 0.0), "point 5: field 'thickness' = 0.0"),
    "thickness of 100 extents": (_set("thickness", 5, 2.0), "point 5: field 'thickness' = 2.0"),
    "duplicate entry": (lambda c: {k: np.append(v, v[2]) for k, v in c.items()}, "repeats point 2: thickness"),
    "no weight field": (lambda c: {k: v for k, v in c.items() if k != "weight"}, "missing required field"),
    "five thicknesses": (lambda c: {k: v[:5] * (np.linspace(1.0, 1.4, 5) if k == "thickness" else 1)
                                    for k, v in c.items()}, "5 distinct thicknesses; at most 4"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_cloud_is_refused_naming_the_point_and_value(fitted, case):
    roi, _, _, msg = fitted
    edit, words = MALFORMED[case]
    with pytest.raises(CloudError, match=words.replace("(", r"\(").replace("+", r"\+")):
        padding_from_cloud(_edited(msg, edit), roi, "roi")


def test_cloud_that_does_not_match_the_rebuilt_basis_is_refused(fitted):
    roi, est, _, msg = fitted
    labels = est.basis.labels
    elsewhere = _edited(msg, lambda c: c)
    elsewhere.header.frame_id = "pelvis"
    with pytest.raises(MessageError, match="frame_id 'pelvis' is not the ROI frame 'roi'"):
        padding_from_cloud(elsewhere, roi, "roi")
    entries = padding_from_cloud(_edited(msg, _drop(3)), roi, "roi")       # checks of the message alone pass
    H, g = labels[3]
    with pytest.raises(MessageError, match=rf"lacks basis matrices \[\({H!r}, '\{g}'\)\]"):
        entries.compliance(roi)
    free = padding_from_cloud(_edited(msg, _set("group", 6, GROUP_CODES["free"])), roi, "roi")
    assert "free" not in {g for _, g in labels}                             # this ROI has no fixed interface node
    with pytest.raises(MessageError, match=rf"point 6: thickness {labels[6][0]!r} m, group 'free' is not a matrix"):
        free.compliance(roi)


ROWS = st.lists(st.tuples(st.floats(width=64), st.integers(-3, 300), st.floats(width=64)), max_size=24)


@settings(max_examples=200, deadline=None)
@given(rows=ROWS, group_type=st.sampled_from([np.uint8, np.int32, np.float32]), data=st.data())
def test_random_padding_clouds_are_parsed_or_refused_with_a_cloud_error(fitted, rows, group_type, data):
    roi, _, _, msg = fitted
    if data.draw(st.booleans()):                               # near the real cloud: a few values changed
        base = cloud_to_arrays(msg, {"thickness": "float", "group": "uint", "weight": "float"})
        rows = [tuple(r) for r in zip(base["thickness"], base["group"], base["weight"])] + rows[:2]
    cols = {k: np.array([r[a] for r in rows], float) for a, k in enumerate(("thickness", "group", "weight"))}
    if group_type is not np.float32:
        cols["group"] = np.clip(cols["group"], np.iinfo(group_type).min, np.iinfo(group_type).max).astype(np.int64)
    cloud = create_cloud(Header(frame_id="roi"), cols, dtypes={"group": group_type})
    try:
        entries = padding_from_cloud(cloud, roi, "roi", allow_empty=True)
    except CloudError:
        return
    if entries is not None:
        assert np.all(np.isfinite(entries.weight) & (entries.weight >= 0)) and len(entries.fractions) <= 4
        assert set(entries.group) <= set(GROUP_CODES) and np.all(entries.thickness > 0)


# -- the nodes ---------------------------------------------------------------------------------------------

@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def test_equation_error_with_the_padding_model_is_a_parameter_error(h):
    with pytest.raises(ParameterError, match="'padding' .* needs estimator 'output_error', got estimator "
                                             "'equation_error'"):
        ComplianceEstimator(context=h.context, parameter_overrides=[Parameter("estimator", value="equation_error"),
                                                                    Parameter("persist", value=False)])
    with pytest.raises(ParameterError, match=r"\['diag', 'block', 'padding'\], got 'full'"):
        DeformationServer(context=h.context, parameter_overrides=[Parameter("model", value="full")])


class Rig:
    """Scanner, estimator and server with their defaults (output_error, padding) on TINY, and a tester."""

    def __init__(self, h, state_file):
        self.h = h
        self.scanner = h.add(PhantomScanner, TINY)
        self.estimator = h.add(ComplianceEstimator, TINY, state_file=str(state_file))
        self.server = h.add(DeformationServer, TINY)
        self.node = h.plain_node("tester")
        self.observed, self.compliance = [], []
        self.node.create_subscription(PointCloud2, "observations", self.observed.append, RELIABLE)
        self.node.create_subscription(PointCloud2, "compliance", self.compliance.append, LATCHED)
        self.scan_client = self.node.create_client(Trigger, "phantom_scanner/scan")
        self.force = self.node.create_publisher(PointCloud2, "force_query", RELIABLE)
        self.answers = []
        self.node.create_subscription(PointCloud2, "deformation", self.answers.append, RELIABLE)

    def scan(self):
        """One palpation; waits until the server runs on the estimate that holds it."""
        self.h.scan_and_swap(self.scan_client, self.observed, self.server)

    def core_estimate(self):
        """The in-process estimator fed the observations the node got (one fit per scan, as the node)."""
        roi = self.estimator.roi
        core = PaddingEstimator(roi)
        for m in self.observed:
            obs = observation_from_cloud(m, roi, cKDTree(roi.mesh.points), "roi", 1e-6)
            core.update(obs.u, obs.manipulated)
        return core.estimate()

    def answer(self, node, force):
        """The server's displacements (n, 3) for ``force`` at ROI ``node``."""
        n = len(self.answers)
        self.h.wait_matched(self.force)                          # the server (the scanner listens on ground_truth/)
        self.force.publish(query_to_cloud(Header(frame_id="roi"), "force", [force], nodes=[node]))
        assert self.h.spin_until(lambda: len(self.answers) > n)
        nodes, u = deformation_from_cloud(self.answers[-1])
        assert nodes.size == self.estimator.roi.mesh.n_nodes
        return u[np.argsort(nodes)]


def _top(roi):
    return int(np.linalg.norm(roi.mesh.points - TINY["palpation_points"], axis=1).argmin())


def test_padding_estimate_over_ros_answers_as_the_core_and_survives_a_restart(h, tmp_path):
    path = tmp_path / "state.json"
    rig = Rig(h, path)
    assert h.spin_until(lambda: rig.server.wait_idle(0))                   # the basis is built at start-up
    assert (0.5, 1.0) in rig.server.roi.__dict__.get("_padding_bases", {})
    rig.scan()
    rig.scan()
    roi, comp = rig.estimator.roi, rig.estimator.latest[0]
    assert isinstance(comp, CoupledCompliance) and rig.estimator.estimator.n_observations == 2
    expected = rig.core_estimate()
    np.testing.assert_allclose(comp.coupled, expected.coupled, rtol=1e-9, atol=1e-9 * np.abs(expected.coupled).max())
    assert {f.name for f in rig.compliance[-1].fields} == {"thickness", "group", "weight", "entry"}
    status = json.loads(h.call(rig.node.create_client(Trigger, "compliance_estimator/status"),
                               Trigger.Request()).message)["fit_quality"]   # the core's report, as the node made it
    report = rig.estimator.estimator.quality(comp, lopo=status["lopo_mean"] is not None)
    assert status["selected"] == comp.meta["selected"] and status["model_off"] == report["model_off"]
    assert status["rel_residual"] == pytest.approx(report["rel_residual"], rel=1e-9)
    f = np.zeros((roi.mesh.n_nodes, 3))
    f[_top(roi)] = [0.002, 0.0, -0.03]
    u_core = RoiSolver(roi, rig.estimator.estimator.estimate()).solve(forces=f)
    u_ros = rig.answer(_top(roi), f[_top(roi)])
    np.testing.assert_allclose(u_ros, u_core, rtol=2e-7, atol=1e-9 * np.abs(u_core).max())

    # a malformed cloud (callback) and one the basis does not fit (worker): the model in use stays
    served, received, rejected = rig.server.model, rig.server.n_received, rig.server.n_rejected
    pub = rig.node.create_publisher(PointCloud2, "compliance", LATCHED)
    h.wait_matched(pub, 2)
    pub.publish(_edited(rig.compliance[-1], _set("weight", 1, -1.0)))
    assert h.spin_until(lambda: rig.server.n_rejected == rejected + 1)
    pub.publish(_edited(rig.compliance[-1], _drop(0)))
    assert h.spin_until(lambda: rig.server.n_received == received + 2)
    assert h.spin_until(lambda: rig.server.wait_idle(0)) and rig.server.model is served
    assert rig.server.n_rejected == rejected + 2                          # counted, though found on the worker
    np.testing.assert_allclose(rig.answer(_top(roi), f[_top(roi)]), u_ros, rtol=2e-7, atol=1e-9 * np.abs(u_ros).max())
    rig.node.destroy_publisher(pub)                  # its latched cloud would reach the late server below

    # restart: the estimate and the statistics come back, a late server builds the same model
    h.remove(rig.estimator)
    h.remove(rig.server)
    again = h.add(ComplianceEstimator, TINY, state_file=str(path))
    assert again.estimator.n_observations == 2
    np.testing.assert_array_equal(again.latest[0].coupled, comp.coupled)
    late = h.add(DeformationServer, TINY)
    assert h.spin_until(lambda: late.model is not None and late.wait_idle(0), 30)
    rig.estimator, rig.server = again, late
    assert h.spin_until(lambda: rig.node.count_subscribers("observations") >= 2)
    np.testing.assert_allclose(rig.answer(_top(roi), f[_top(roi)]), u_core, rtol=2e-7,
                               atol=1e-9 * np.abs(u_core).max())
    rig.scan()                                                              # the restored statistics carry on
    np.testing.assert_allclose(again.latest[0].coupled, rig.core_estimate().coupled, rtol=1e-9,
                               atol=1e-9 * np.abs(comp.coupled).max())

    # reset: an empty padding cloud, the server keeps its model and says the estimate was reset
    assert h.call(rig.node.create_client(Trigger, "compliance_estimator/reset"), Trigger.Request()).success
    assert h.spin_until(lambda: again.wait_idle(0) and late.wait_idle(0) and late.estimate_reset)
    assert rig.compliance[-1].width == 0 and late.model is not None and not path.exists()
