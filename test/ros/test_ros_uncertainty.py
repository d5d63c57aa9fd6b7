"""The predictive uncertainty over ROS: the covariance in the padding compliance cloud (round trip in the
receiver's basis order, every malformed one refused), the sigma fields of the answers, and the nodes end to
end (estimator ``publish_uncertainty``, server ``uncertainty``) against ``PredictiveStd`` in-process."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from cbc_ros.core.cbc.cases import LoadCases
from cbc_ros.core.cbc.registry import make_estimator
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.cbc.uncertainty import PredictiveStd
from cbc_ros.core.scene.config import scene_from_config
from cbc_ros.ros.client import DeformationClient
from cbc_ros.ros.msgs.cases import batch_deformation_to_cloud, contact_to_cloud
from cbc_ros.ros.msgs.observation_cloud import observation_from_cloud
from cbc_ros.ros.msgs.padding_cloud import COVARIANCE_CODE, PALPATION_CODE, padding_from_cloud, padding_to_cloud
from cbc_ros.ros.msgs.point_cloud import cloud_to_arrays, create_cloud
from cbc_ros.ros.msgs.queries import deformation_to_cloud, sigma_from_cloud
from cbc_ros.ros.msgs.rules import MessageError
from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
from cbc_ros.ros.nodes.scanner_node import PhantomScanner
from cbc_ros.ros.nodes.server_node import DeformationServer
from cbc_ros.ros.runtime.params import ParameterError
from cbc_ros.ros.runtime.plumbing import LATCHED, RELIABLE
from ros_harness import TINY, Harness
from test_cbc_helpers import palpated_default

CONFIG = {k[len("scene."):]: v for k, v in TINY.items() if k.startswith("scene.")}
FIELDS = {"thickness": "float", "group": "uint", "weight": "float", "entry": "uint", "column": "uint"}
UINT8 = {"group": np.uint8, "entry": np.uint8, "column": np.uint8}


def _probe(scene):
    return int(np.linalg.norm(scene.full.points - TINY["palpation_points"], axis=1).argmin())


@pytest.fixture(scope="module")
def fitted():
    """(scene, the default estimator fed two full-model palpations, its estimate with a covariance, the cloud)."""
    scene = scene_from_config(CONFIG)
    est, comp = palpated_default(scene, _probe(scene), np.eye(3)[:2] * 4e-4)
    return scene, est, comp, padding_to_cloud(Header(frame_id="roi"), comp, est.basis.labels)


def _sent(comp):
    S = np.asarray(comp.meta["uncertainty"]["covariance"])
    return 0.5 * (S + S.T)


def test_covariance_round_trip_is_exact_on_a_basis_rebuilt_from_another_roi(fitted):
    scene, est, comp, msg = fitted
    kinds = {f.name: (f.offset, f.datatype) for f in msg.fields}
    assert kinds["column"] == (18, PointField.UINT8) and msg.point_step == 19
    f = cloud_to_arrays(msg, FIELDS)
    p = len(est.basis.labels)
    on = f["group"] == COVARIANCE_CODE
    assert on.sum() == p * (p + 1) // 2 and (f["column"][on] <= f["entry"][on]).all()
    assert (f["column"][~on] == 0).all() and (f["thickness"][on] == 0).all()
    other = scene_from_config(CONFIG).roi
    back = padding_from_cloud(msg, other, "roi").compliance(other)
    np.testing.assert_array_equal(np.asarray(back.meta["uncertainty"]["covariance"]), _sent(comp))


def test_shuffled_points_give_the_same_covariance_in_the_basis_order(fitted):
    """The rows name the cloud's own parameters (its padding points in cloud order): a sender that orders its
    points otherwise numbers its covariance accordingly, and the receiver puts it back in its basis order."""
    scene, est, comp, msg = fitted
    f = cloud_to_arrays(msg, FIELDS)
    pad = np.flatnonzero(f["group"] != COVARIANCE_CODE)
    perm = np.random.default_rng(4).permutation(pad.size)        # new padding point j is old point perm[j]
    pos = np.argsort(perm)                                       # old parameter i -> new parameter pos[i]
    on = f["group"] == COVARIANCE_CODE
    r, c = pos[f["entry"][on]], pos[f["column"][on]]
    f["entry"][on], f["column"][on] = np.maximum(r, c), np.minimum(r, c)
    order = np.concatenate([pad[perm], np.random.default_rng(5).permutation(np.flatnonzero(on))])
    cloud = create_cloud(Header(frame_id="roi"), {k: v[order] for k, v in f.items()}, dtypes=UINT8)
    back = padding_from_cloud(cloud, scene.roi, "roi").compliance(scene.roi)
    np.testing.assert_array_equal(np.asarray(back.meta["uncertainty"]["covariance"]), _sent(comp))
    assert back.meta["weights_Pa"] == comp.meta["weights_Pa"]


def test_a_cloud_without_covariance_keeps_the_old_layout(fitted):
    scene, est, comp, _ = fitted
    plain = padding_to_cloud(Header(frame_id="roi"), comp, est.basis.labels, covariance=False)
    assert [f.name for f in plain.fields] == ["thickness", "group", "weight", "entry"]
    assert plain.width == len(est.basis.labels)
    assert "uncertainty" not in padding_from_cloud(plain, scene.roi, "roi").compliance(scene.roi).meta
    bad = dict(comp.meta, uncertainty={"covariance": np.eye(3).tolist()})
    with pytest.raises(ValueError, match=f"finite {len(est.basis.labels)} x {len(est.basis.labels)} matrix"):
        padding_to_cloud(Header(frame_id="roi"), type(comp)(comp.nodes, comp.coupled, comp.dim, bad,
                                                            comp.restriction), est.basis.labels)


def test_palpation_terms_round_trip_and_a_malformed_pair_is_refused(fitted):
    """The estimate's palpation model-error terms travel with the covariance (group 23, entries 0 and 1) and
    reach the receiver's PredictiveStd; a repeated, negative or lone term is refused naming it."""
    scene, est, comp, _ = fitted
    unc = comp.meta["uncertainty"]
    unc["palpation"] = [0.25, 0.03]
    try:
        msg = padding_to_cloud(Header(frame_id="roi"), comp, est.basis.labels)
    finally:
        del unc["palpation"]
    f = cloud_to_arrays(msg, FIELDS)
    on = np.flatnonzero(f["group"] == PALPATION_CODE)
    assert f["entry"][on].tolist() == [0, 1] and f["weight"][on].tolist() == [0.25, 0.03]
    back = padding_from_cloud(msg, scene.roi, "roi").compliance(scene.roi)
    assert back.meta["uncertainty"]["palpation"] == [0.25, 0.03]
    pred = PredictiveStd.of(RoiSolver(scene.roi, back), est.basis, back)
    assert pred.palpation == (0.25, 0.03)

    def refused(edit, words):
        g = edit({k: v.copy() for k, v in f.items()})
        cloud = create_cloud(Header(frame_id="roi"), g, dtypes={k: v for k, v in UINT8.items() if k in g})
        with pytest.raises(MessageError, match=words):
            padding_from_cloud(cloud, scene.roi, "roi")
    refused(lambda g: {k: np.delete(v, on[1]) for k, v in g.items()}, r"entries 0 and 1 once each, got entries \[0\]")
    refused(lambda g: {k: np.append(v, v[on[0]]) for k, v in g.items()}, r"got entries \[0, 0, 1\]")
    refused(lambda g: {**g, "weight": np.where(np.arange(g["weight"].size) == on[1], -0.5, g["weight"])},
            rf"point {on[1]}: field 'weight' = -0.5: a palpation term must be finite and >= 0")
    unc["palpation"] = [0.25, np.nan]                  # the sender refuses it too (the estimate goes without)
    try:
        with pytest.raises(ValueError, match="palpation terms must be two finite values"):
            padding_to_cloud(Header(frame_id="roi"), comp, est.basis.labels)
    finally:
        del unc["palpation"]
    cov = np.flatnonzero(f["group"] == COVARIANCE_CODE)
    refused(lambda g: {k: np.delete(v, cov) for k, v in g.items()},
            rf"point {on[0] - cov.size}: group 23 .palpation. needs the covariance's points")


def _cov_points(f):
    return np.flatnonzero(f["group"] == COVARIANCE_CODE)


def _at(f, r, c):
    on = _cov_points(f)
    return on[np.flatnonzero((f["entry"][on] == r) & (f["column"][on] == c))[0]]


def _edit(case, f, p):
    on = _cov_points(f)
    off = on[np.flatnonzero(f["entry"][on] > f["column"][on])[0]]
    if case == "no column field":
        del f["column"]
        off = on[0]                                   # the first covariance point is named
    elif case == "row out of range":
        f["entry"][off] = p
    elif case == "upper triangle":
        f["entry"][off], f["column"][off] = f["column"][off], f["entry"][off]
    elif case == "repeated":
        f = {k: np.append(v, v[off]) for k, v in f.items()}
    elif case == "missing":
        f = {k: np.delete(v, off) for k, v in f.items()}
    elif case == "NaN":
        f["weight"][off] = np.nan
    elif case == "negative variance":
        f["weight"][_at(f, 1, 1)] = -1.0
    elif case == "indefinite":
        f["weight"][_at(f, 1, 0)] = 2.0 * np.sqrt(f["weight"][_at(f, 0, 0)] * f["weight"][_at(f, 1, 1)])
    elif case == "thickness":
        f["thickness"][off] = 0.01
    return f, off


REFUSED = {"no column field": "point {i}: group 22 .covariance. needs the field 'column'",
           "row out of range": "point {i}: field 'entry' = {p}: a covariance row must be 0 to {q}",
           "upper triangle": "point {i}: field 'column' = .*lower triangle",
           "repeated": "each of its {t} lower-triangle entries once, got {u} points .repeated",
           "missing": "each of its {t} lower-triangle entries once, got {m} points .* missing: \\[\\[",
           "NaN": "point {i}: field 'weight' = nan: a covariance entry must be finite",
           "negative variance": "field 'weight' = -1.0: a variance .entry = column = 1. must be >= 0",
           "indefinite": "not positive semi-definite: its correlation matrix has eigenvalue -",
           "thickness": "point {i}: field 'thickness' = 0.01: covariance points carry thickness 0"}


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_a_malformed_covariance_is_refused_naming_the_point_and_value(fitted, case):
    scene, est, comp, msg = fitted
    p = len(est.basis.labels)
    f, i = _edit(case, cloud_to_arrays(msg, FIELDS), p)
    t = p * (p + 1) // 2
    words = REFUSED[case].format(i=i, p=p, q=p - 1, t=t, u=t + 1, m=t - 1)
    cloud = create_cloud(Header(frame_id="roi"), f, dtypes={k: v for k, v in UINT8.items() if k in f})
    with pytest.raises(MessageError, match=words):
        padding_from_cloud(cloud, scene.roi, "roi")


def test_sigma_fields_follow_the_answers_layouts():
    """deformation: after node, of float_type (2D: two); batch: after case; contact: float64 after ux uy uz."""
    pts3, pts2 = np.random.default_rng(1).random((5, 3)), np.random.default_rng(2).random((4, 2))
    u3, s3 = 1e-4 * pts3, 1e-6 * pts3
    for dtype, offset, step in ((np.float32, 28, 40), (np.float64, 52, 76)):
        msg = deformation_to_cloud(Header(), pts3, u3, dtype, sigma=s3)
        at = {f.name: f.offset for f in msg.fields}
        assert (at["sigma_x"], at["sigma_z"], msg.point_step) == (offset, offset + 2 * np.dtype(dtype).itemsize, step)
        np.testing.assert_allclose(sigma_from_cloud(msg), s3, rtol=1e-6 if dtype is np.float32 else 0)
    two = deformation_to_cloud(Header(), pts2, 1e-4 * pts2, np.float64, sigma=2e-6 * pts2)
    assert [f.name for f in two.fields][-2:] == ["sigma_x", "sigma_y"] and sigma_from_cloud(two).shape == (4, 2)
    assert sigma_from_cloud(deformation_to_cloud(Header(), pts3, u3)) is None
    for dtype, offset, step in ((np.float32, 32, 44), (np.float64, 56, 80)):
        batch = batch_deformation_to_cloud(Header(), pts3, np.stack([u3, 2 * u3]), dtype, np.stack([s3, 2 * s3]))
        assert [f.name for f in batch.fields][-4:] == ["case", "sigma_x", "sigma_y", "sigma_z"]
        assert (batch.fields[-3].offset, batch.point_step) == (offset, step)
    for kind, offset, step in (("force", 32, 56), ("displacement", 56, 80)):
        cases = LoadCases(kind, np.array([1, 3]), np.zeros((2, 3)), np.zeros(2, np.int64), 1)
        contact = contact_to_cloud(Header(), cases, u3[[1, 3]], u3[[1, 3]] if kind == "displacement" else None,
                                   sigma=s3[[1, 3]])
        assert [(f.name, f.datatype) for f in contact.fields][-3:] == [(k, PointField.FLOAT64) for k in
                                                                       ("sigma_x", "sigma_y", "sigma_z")]
        assert (contact.fields[-3].offset, contact.point_step) == (offset, step)
        np.testing.assert_array_equal(sigma_from_cloud(contact), s3[[1, 3]])


# -- the nodes ---------------------------------------------------------------------------------------------

@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def _status(h, node, name):
    return json.loads(h.call(node.create_client(Trigger, f"{name}/status"), Trigger.Request(), attempts=3).message)


class Rig:
    """Scanner, estimator and server on TINY (the server float64), and a client."""

    def __init__(self, h, tmp_path, publish: bool, **server):
        self.h = h
        self.scanner = h.add(PhantomScanner, TINY)
        self.estimator = h.add(ComplianceEstimator, TINY, state_file=str(tmp_path / "state.json"),
                               publish_uncertainty=publish)
        self.server = h.add(DeformationServer, TINY, float_type="float64", **server)
        self.node = h.plain_node("tester")
        self.observed = []
        self.node.create_subscription(PointCloud2, "observations", self.observed.append, RELIABLE)
        self.compliance = []
        self.node.create_subscription(PointCloud2, "compliance", self.compliance.append, LATCHED)
        self.scan_client = self.node.create_client(Trigger, "phantom_scanner/scan")
        self.client = DeformationClient(self.node, frame_id="roi")
        assert h.spin_until(lambda: self.client.server_ready() and self.client._contact.get_subscription_count() > 0)

    def scan(self):
        """One palpation; waits until the server runs on the estimate that holds it."""
        self.h.scan_and_swap(self.scan_client, self.observed, self.server)

    def spread(self):
        """The estimate of the observations the node got, fitted and assessed in-process, and its spread."""
        roi = self.estimator.roi
        est = make_estimator("oe_padding", roi)
        for m in self.observed:
            obs = observation_from_cloud(m, roi, cKDTree(roi.mesh.points), "roi", 1e-6)
            est.update(obs.u, obs.manipulated)
        comp = est.estimate()
        est.quality(comp, lopo=True)
        solver = RoiSolver(roi, comp)
        return solver, PredictiveStd.of(solver, est.basis, comp)

    def get(self, future):
        assert self.h.spin_until(future.done, 30)
        return future.result()


def _close(a, b):
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-7 * np.abs(b).max())


def test_answers_carry_the_spread_of_the_estimate_computed_in_process(h, tmp_path):
    rig = Rig(h, tmp_path, True, uncertainty=True)
    rig.scan()
    rig.scan()
    roi, n = rig.server.roi, rig.server.roi.mesh.n_nodes
    assert "column" in {f.name for f in rig.compliance[-1].fields}
    est_status = _status(h, rig.node, "compliance_estimator")["uncertainty"]
    assert est_status["covariance"] is True and est_status["parameters"] == len(rig.estimator.estimator.basis.labels)
    assert _status(h, rig.node, "deformation_server")["uncertainty"]["sigma"] is True
    solver, spread = rig.spread()
    top = int(np.linalg.norm(roi.mesh.points - TINY["palpation_points"], axis=1).argmin())
    f = np.array([0.002, 0.0, -0.03])
    F = np.zeros((n, 3))
    F[top] = f
    a = rig.get(rig.client.query_force([f], nodes=[top]))                        # a force query
    u = solver.solve(forces=F)
    _close(a.u[np.argsort(a.nodes)], u)
    _close(a.sigma[np.argsort(a.nodes)], spread.std(u))
    assert a.sigma.max() > 0
    d = np.array([[0.0, 1e-4, -3e-4]])
    a = rig.get(rig.client.query_displacement(d, nodes=[top]))                  # a palpation: held at top
    u = solver.solve(nodes=[top], values=d)
    sigma = spread.std(u, held=[top])
    _close(a.sigma[np.argsort(a.nodes)], sigma)
    assert a.sigma[a.nodes == top].max() <= 1e-12 * a.sigma.max()           # held: no spread (to rounding)
    b = rig.get(rig.client.query_batch("force", np.stack([[f], [-f]]), [top]))   # a batch of two cases
    _close(b.sigma, np.stack([spread.std(solver.solve(forces=s * F)) for s in (1, -1)]))
    c = rig.get(rig.client.query_contact("force", [f], [top]))                   # contact: the general path
    _close(c.sigma, spread.std(solver.solve(forces=F))[[top]])
    _close(c.u, solver.solve(forces=F)[[top]])
    c = rig.get(rig.client.query_contact("displacement", d, [top]))
    assert c.sigma.max() <= 1e-12 * np.abs(a.sigma).max()
    _close(c.f, solver.reactions(solver.solve(nodes=[top], values=d))[[top]])

    # a restarted estimator publishes the saved covariance again
    h.remove(rig.estimator)
    again = h.add(ComplianceEstimator, TINY, state_file=str(tmp_path / "state.json"), publish_uncertainty=True)
    assert again.uncertainty["covariance"] is True


def test_without_a_covariance_answers_have_no_sigma_and_the_status_says_why(h, tmp_path):
    rig = Rig(h, tmp_path, False, uncertainty=True)
    rig.scan()
    assert {f.name for f in rig.compliance[-1].fields} == {"thickness", "group", "weight", "entry"}
    est_status = _status(h, rig.node, "compliance_estimator")["uncertainty"]
    assert est_status == {"covariance": False, "reason": "publish_uncertainty is false"}
    server = _status(h, rig.node, "deformation_server")["uncertainty"]
    assert server["enabled"] is True and server["sigma"] is False and "no parameter covariance" in server["reason"]
    top = int(np.linalg.norm(rig.server.roi.mesh.points - TINY["palpation_points"], axis=1).argmin())
    a = rig.get(rig.client.query_force([[0.0, 0.0, -0.03]], nodes=[top]))
    assert a.sigma is None and a.u.any()
    c = rig.get(rig.client.query_contact("force", [[0.0, 0.0, -0.03]], [top]))
    assert c.sigma is None


def test_publish_uncertainty_needs_a_fit_quality_report(h):
    with pytest.raises(ParameterError, match="'publish_uncertainty' true needs model 'padding' and fit_quality"):
        h.add(ComplianceEstimator, TINY, persist=False, publish_uncertainty=True, fit_quality="off")
