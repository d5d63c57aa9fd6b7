"""Force-sensed observations through the ROS layer: the observation cloud's ``fx fy fz`` / ``sigma_f`` fields
(round trip, as the upstream reader sees them, malformed ones named), the journal records that carry them,
the scanner's force sensor (``observe_force``), and the estimator node taking them in, rejecting bad ones
without a change, and replaying them after a restart.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from cbc_ros.core.cbc import registry
from cbc_ros.core.observations.layout import make_layout, random_markers
from cbc_ros.core.observations.plausible import force_ceiling
from cbc_ros.core.scene.config import scene_from_config
from cbc_ros.ros.msgs.observation_cloud import LayoutCache, observation_from_cloud, observation_to_cloud
from cbc_ros.ros.msgs.point_cloud import CloudError, create_cloud, read_structured
from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
from cbc_ros.ros.nodes.scanner_node import PhantomScanner
from cbc_ros.ros.runtime.journal import HEAD2, MAGIC2, Journal, _extent, replay_items
from cbc_ros.ros.runtime.plumbing import RELIABLE
from ros_harness import TINY, Harness
from test_ros_point_cloud import ref_read_points

TOL = 1e-6
HEADER = Header(frame_id="roi")
SCENE3 = scene_from_config({k[6:]: v for k, v in TINY.items() if k.startswith("scene.")})
SCENE2 = scene_from_config({"box_lengths": [0.06, 0.04], "box_divisions": [6, 4], "fixed_sets": ["min1"],
                            "roi_box": [0.01, 0.0, 0.05, 0.04]})


def cols(msg) -> dict:
    s = read_structured(msg)
    return {k: s[k].copy() for k in s.dtype.names}


def decode(msg, roi):
    return observation_from_cloud(msg, roi, cKDTree(roi.mesh.points), "roi", TOL)


def free_nodes(roi, k, rng):
    return rng.choice(np.setdiff1d(np.arange(roi.mesh.n_nodes), roi.fixed), k, replace=False)


@pytest.mark.parametrize("scene", [SCENE3, SCENE2], ids=["3d", "2d"])
@pytest.mark.parametrize("partial", [False, True], ids=["full", "markers"])
def test_a_force_carrying_observation_round_trips_and_reads_upstream(scene, partial):
    roi = scene.roi
    n, d = roi.mesh.points.shape
    rng = np.random.default_rng(3)
    probe = free_nodes(roi, 2, rng)                                   # given unsorted: rows follow their nodes
    layout = make_layout(roi.mesh, np.r_[probe, np.full(6, -1)], np.r_[roi.mesh.points[probe],
                                                                       random_markers(roi.mesh, 6, rng)]) \
        if partial else None
    u = rng.normal(scale=1e-4, size=(n if layout is None else layout.k, d))
    force = rng.normal(scale=0.1, size=(2, d))
    msg = observation_to_cloud(HEADER, roi.mesh.points, u, probe, layout, force=force, sigma_f=0.01)
    ref = ref_read_points(msg)
    flagged = ref["manipulated"] == 1
    assert {"fx", "fy", "fz", "sigma_f"} <= set(ref.dtype.names)
    F = np.stack([ref[k] for k in ("fx", "fy", "fz")], axis=1)
    assert np.isnan(F[~flagged]).all() and np.isnan(ref["sigma_f"][~flagged]).all()
    assert (ref["sigma_f"][flagged] == 0.01).all()
    obs = decode(msg, roi)
    order = np.argsort(probe)
    np.testing.assert_array_equal(obs.manipulated, probe[order])
    np.testing.assert_array_equal(obs.force, force[order])
    assert obs.sigma_f == 0.01
    plain = decode(observation_to_cloud(HEADER, roi.mesh.points, u, probe, layout), roi)
    assert plain.force is None and plain.sigma_f is None
    no_sigma = decode(observation_to_cloud(HEADER, roi.mesh.points, u, probe, layout, force=force), roi)
    np.testing.assert_array_equal(no_sigma.force, force[order])
    assert no_sigma.sigma_f is None


def malformed(roi, c, probe_row, other_row):
    """Changed columns of a good force-carrying cloud -> the words of the error."""
    at = lambda name, row, value: c | {name: np.where(np.arange(c["x"].size) == row, value, c[name])}  # noqa: E731
    return {
        "force fields must come together (fx, fy, fz), the cloud has only ['fx', 'fy']":
            {k: v for k, v in c.items() if k != "fz"},
        f"manipulated point {probe_row} has no finite force": at("fy", probe_row, np.nan),
        "sigma_f must be a positive finite number of newtons, got 0.0": at("sigma_f", probe_row, 0.0),
        "sigma_f must be a positive finite number of newtons, got -0.5": at("sigma_f", probe_row, -0.5),
        "field 'sigma_f' must be one finite value at every manipulated point": at("sigma_f", probe_row, np.inf),
        f"point {other_row} is not manipulated but carries the force": at("fx", other_row, 0.3),
        "field 'sigma_f' is given without the force fields":
            {k: v for k, v in c.items() if k not in ("fx", "fy", "fz")},
        "beyond the plausibility bound": at("fz", probe_row, 2 * force_ceiling(roi)),
    }


def good_cloud(roi, rng, probe):
    u = rng.normal(scale=1e-5, size=(roi.mesh.n_nodes, 3))
    return observation_to_cloud(HEADER, roi.mesh.points, u, [probe], force=np.array([[0.01, -0.02, 0.05]]),
                                sigma_f=0.002)


def test_malformed_force_fields_are_named():
    roi = SCENE3.roi
    rng = np.random.default_rng(5)
    probe = int(free_nodes(roi, 1, rng)[0])
    c = cols(good_cloud(roi, rng, probe))
    other = (probe + 1) % roi.mesh.n_nodes
    for words, changed in malformed(roi, c, probe, other).items():
        with pytest.raises(CloudError) as err:
            decode(create_cloud(HEADER, changed), roi)
        assert words in str(err.value), (words, str(err.value))
    zero = c | {"fx": np.where(np.arange(c["x"].size) == other, 0.0, c["fx"])}     # 0 off the probe: no load
    assert decode(create_cloud(HEADER, zero), roi).force is not None
    flat = cols(observation_to_cloud(HEADER, SCENE2.roi.mesh.points, np.zeros((SCENE2.roi.mesh.n_nodes, 2)), [3],
                                     force=np.array([[0.1, 0.2]])))
    flat["fz"][3] = 0.5
    with pytest.raises(CloudError, match="force of point 0 has out-of-plane component fz = 0.5 in a 2D scene"):
        decode(create_cloud(HEADER, flat), SCENE2.roi)


def test_journal_records_carry_the_force_and_old_records_still_read(tmp_path):
    roi = SCENE3.roi
    n, d = roi.mesh.points.shape
    rng = np.random.default_rng(6)
    layout = make_layout(roi.mesh, np.r_[4, 9, np.full(5, -1)], np.r_[roi.mesh.points[[4, 9]],
                                                                      random_markers(roi.mesh, 5, rng)])
    f = rng.normal(scale=0.1, size=(1, d))
    batch = [(rng.normal(size=(n, d)), np.array([4]), (1, 1)),                                   # CBJ1
             (rng.normal(size=(layout.k, d)), np.array([4]), (1, 2), layout, None),               # CBJ2, flags 0
             (rng.normal(size=(n, d)), np.array([9]), (1, 3), None, None, f, 0.02),               # full + force
             (rng.normal(size=(layout.k, d)), np.array([9]), (1, 4), layout, np.full(layout.k, 1e-5), f, None)]
    j = Journal(str(tmp_path / "s.json"))
    j.append(batch)
    data = open(j.path, "rb").read()
    flags, at = [], 0
    while at < len(data):                                           # the records' own flags, as written
        if data[at:at + 4] == MAGIC2:
            flags.append(HEAD2.unpack_from(data, at)[-1])
        _, size = _extent(data, at)
        at += size
    assert flags == [0, 2, 3]
    records, problem = Journal(str(tmp_path / "s.json")).read(n, d)
    assert problem is None and [r[0] for r in records] == [1, 2, 3, 4]
    items, bad = replay_items(records, None, n, LayoutCache(roi, TOL))
    assert bad == 0
    obs = [it[1] for it in items]
    assert obs[0].force is None and obs[1].force is None
    np.testing.assert_array_equal(obs[2].force, f)
    assert obs[2].sigma_f == 0.02 and obs[2].layout.full
    np.testing.assert_array_equal(obs[3].force, f)
    assert obs[3].sigma_f is None and obs[3].sigma is not None
    j2 = Journal(str(tmp_path / "s.json"))
    j2.read(n, d)
    j2.drop_through(2)                                              # compaction measures the new records right
    assert [r[0] for r in Journal(str(tmp_path / "s.json")).read(n, d)[0]] == [3, 4]
    bad_force = [(r[0], r[1], r[2], r[3], r[4][:3] + (np.full((1, d), np.nan), None)) for r in records[2:3]]
    assert replay_items(bad_force, None, n, LayoutCache(roi, TOL)) == ([], 1)


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def scans(h, scanner, count, subscribers=1):
    """``count`` scans of ``scanner`` (once ``subscribers`` besides the test's own listen); the clouds."""
    from std_srvs.srv import Trigger
    node = h.plain_node("listener")
    got = []
    node.create_subscription(PointCloud2, "observations", got.append, RELIABLE)
    client = node.create_client(Trigger, "phantom_scanner/scan")
    assert h.spin_until(lambda: scanner._obs.get_subscription_count() >= 1 + subscribers)
    for k in range(count):
        assert h.call(client, Trigger.Request()).success
        assert h.spin_until(lambda: len(got) > k)
    h.remove(node)
    return got


def test_the_scanner_senses_the_full_models_probe_reaction(h):
    clean = h.add(PhantomScanner, TINY, observe_force=True)
    roi = clean.scene.roi
    msg = scans(h, clean, 1, 0)[0]
    obs = decode(msg, roi)
    node, value = clean.palpation(0)
    from cbc_ros.core.linalg.solve import node_dofs
    dofs = node_dofs([node], 3)
    u, r = clean.solver.solve(extra_dofs=dofs, extra_values=value)
    np.testing.assert_allclose(obs.force, r[dofs][None], rtol=0, atol=1e-12 * np.abs(r[dofs]).max())
    assert float(np.sum(obs.force * obs.g)) > 0 and obs.sigma_f is None and "sigma_f" not in cols(msg)
    h.remove(clean)
    noisy = h.add(PhantomScanner, TINY, observe_force=True, snr=20.0, seed=4)
    obs = decode(scans(h, noisy, 1, 0)[0], roi)
    assert obs.sigma_f == pytest.approx(np.linalg.norm(r[dofs]) / 20.0, rel=1e-12)
    err = np.abs(obs.force - r[dofs][None])
    assert 0 < err.max() < 6 * obs.sigma_f


def test_the_sensor_reading_of_a_probe_that_does_not_move_is_an_exact_zero():
    from cbc_ros.ros.runtime.scan import sensed_force
    rng = np.random.default_rng(0)
    force, sigma_f = sensed_force(np.zeros((1, 3)), 20.0, rng)
    assert sigma_f is None and not force.any()
    force, sigma_f = sensed_force(np.array([[0.0, 0.0, 2.0]]), 20.0, rng)
    assert sigma_f == 0.1 and force.shape == (1, 3)


def send(h, pub, est, msg):
    before = est.n_received
    pub.publish(msg)
    assert h.spin_until(lambda: est.n_received > before)
    assert est.wait_idle(30)


def core_estimate(roi, observations):
    core = registry.make_estimator("oe_diag", roi, alpha=0.0)
    for o in observations:
        core.update(o)
    return core.estimate().blocks


def test_force_observations_reach_the_estimator_bad_ones_change_nothing_and_a_restart_replays_them(h, tmp_path,
                                                                                                     capfd):
    path = tmp_path / "s.json"
    params = dict(TINY, estimator="output_error", model="diag", state_file=str(path))
    scanner = h.add(PhantomScanner, TINY, observe_force=True, snr=20.0, palpation_grid=[2, 3])
    est = h.add(ComplianceEstimator, params)
    roi = est.roi
    clouds = scans(h, scanner, 2)
    pub = h.plain_node("sender").create_publisher(PointCloud2, "observations", RELIABLE)
    h.wait_matched(pub)
    assert h.spin_until(lambda: est.estimator.n_observations == 2 and est.wait_idle(0), 30)
    groups = est.estimator.stats.groups.values()
    assert sum(g.nf for g in groups) == 2 and sum(g.nf_sigma for g in groups) == 2
    assert est.latest[0].meta["force_observations"] == 2 and est.n_rejected == 0
    decoded = [decode(m, roi) for m in clouds]
    expected = core_estimate(roi, decoded)
    np.testing.assert_allclose(est.latest[0].blocks, expected, rtol=1e-6, atol=1e-9 * np.abs(expected).max())

    c = cols(clouds[0])
    probe = int(np.flatnonzero(c["manipulated"])[0])
    before = (est.estimator.n_observations, est.latest, json.dumps(est.estimator.state()))
    capfd.readouterr()
    bad = malformed(roi, c, probe, (probe + 1) % len(c["x"]))
    for k, (words, changed) in enumerate(bad.items()):
        send(h, pub, est, create_cloud(HEADER, changed))
        assert est.n_rejected == k + 1, words
        assert (est.estimator.n_observations, est.latest, json.dumps(est.estimator.state())) == before
        lines = [x for x in capfd.readouterr().err.splitlines() if "observation dropped" in x]
        assert len(lines) == 1 and words in lines[0], (words, lines)

    h.remove(est)                                                  # the state file holds the force sums ...
    third = decode(scans(h, scanner, 1, 0)[0], roi)
    saved = json.loads(path.read_text())["meta"]["journal_seq"]
    j = Journal(str(path))
    j.seq = saved                                                  # ... and a third one only journaled
    stamp = [clouds[-1].header.stamp.sec + 10, 0]
    j.append([(third.u, third.manipulated, stamp, None, None, third.force, third.sigma_f)])
    again = h.add(ComplianceEstimator, params)
    assert h.spin_until(lambda: again.latest is not None and again.latest[1] == stamp and again.wait_idle(0), 30)
    assert sum(g.nf for g in again.estimator.stats.groups.values()) == 3 and again.n_rejected == 0
    expected = core_estimate(roi, decoded + [third])
    np.testing.assert_allclose(again.latest[0].blocks, expected, rtol=1e-6, atol=1e-9 * np.abs(expected).max())
