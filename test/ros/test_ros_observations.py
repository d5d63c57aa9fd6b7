"""Observations as trackers deliver them, through the ROS layer: any subset of the ROI, at nodes or between them.

The observation cloud's layout round trip (also as the upstream reader sees it), off-node points read as the
interpolation of the nodal field, the layout cache, journal records of partial observations, the scanner's
``observe`` layouts, and the estimator node's rejections and start-up check (in process; the processes
themselves in test_ros_processes.py).
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from scipy.spatial import cKDTree
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from cbc_ros.core.observations.layout import make_layout, random_markers, surface_nodes
from cbc_ros.core.scene.config import scene_from_config
from cbc_ros.ros.msgs.observation_cloud import LayoutCache, observation_from_cloud, observation_to_cloud
from cbc_ros.ros.msgs.point_cloud import CloudError, create_cloud, read_structured
from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
from cbc_ros.ros.nodes.scanner_node import PhantomScanner
from cbc_ros.ros.runtime.journal import Journal, replay_items
from cbc_ros.ros.runtime.params import ParameterError
from cbc_ros.ros.runtime.plumbing import RELIABLE
from ros_harness import SMALL, TINY, Harness
from test_ros_point_cloud import ref_read_points

TOL = 1e-6
HEADER = Header(frame_id="roi")
SCENE3 = scene_from_config({k[6:]: v for k, v in SMALL.items() if k.startswith("scene.")})
SCENE2 = scene_from_config({"box_lengths": [0.06, 0.04], "box_divisions": [6, 4], "fixed_sets": ["min1"],
                            "roi_box": [0.01, 0.0, 0.05, 0.04]})
SCENES = {"3d": SCENE3, "2d": SCENE2}


def cols(msg) -> dict:
    """The cloud's columns as a plain dict (to drop or change one and re-pack)."""
    s = read_structured(msg)
    return {k: s[k].copy() for k in s.dtype.names}


@st.composite
def partial_observations(draw):
    """A random layout (node points and markers, shuffled), displacements, probe nodes and maybe sigma."""
    roi = SCENES[draw(st.sampled_from(sorted(SCENES)))].roi
    n, d = roi.mesh.points.shape
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    nodes = rng.choice(n, draw(st.integers(1, n)), replace=False)
    markers = random_markers(roi.mesh, draw(st.integers(1, 12)), rng) if draw(st.booleans()) else np.zeros((0, d))
    node = np.r_[nodes, np.full(len(markers), -1)]
    xyz = np.r_[roi.mesh.points[nodes], markers]
    order = rng.permutation(len(node))
    layout = make_layout(roi.mesh, node[order], xyz[order])
    probe = rng.choice(nodes, draw(st.integers(0, min(2, nodes.size - (len(markers) == 0)))), replace=False)
    u = rng.normal(scale=1e-4, size=(layout.k, d))
    sigma = rng.uniform(1e-6, 1e-3, layout.k) if draw(st.booleans()) else None
    return roi, layout, u, np.sort(probe), sigma


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=partial_observations())
def test_partial_layout_round_trips_and_reads_upstream(case):
    roi, layout, u, probe, sigma = case
    n, d = roi.mesh.points.shape
    msg = observation_to_cloud(HEADER, roi.mesh.points, u, probe, layout, sigma)
    ref = ref_read_points(msg)                                    # what a sensor_msgs_py user reads
    sent_node = np.where(layout.node >= 0, layout.node, 2**32 - 1)
    np.testing.assert_array_equal(ref["node"], sent_node)
    np.testing.assert_array_equal(ref["manipulated"], np.isin(layout.node, probe))
    np.testing.assert_array_equal(np.stack([ref[k] for k in ("ux", "uy", "uz")[:d]], axis=1), u)
    assert ("sigma" in ref.dtype.names) == (sigma is not None)
    tree = cKDTree(roi.mesh.points)
    for cloud in (msg, create_cloud(HEADER, {k: v for k, v in cols(msg).items() if k != "node"})):
        obs = observation_from_cloud(cloud, roi, tree, "roi", TOL)       # with the node field, and by position
        np.testing.assert_array_equal(obs.manipulated, probe)
        every = np.sort(layout.node[layout.node >= 0]).tolist() == list(range(n)) and layout.k == n
        if every:                                                  # every node once: the full field, in order
            assert obs.layout.full
            np.testing.assert_array_equal(obs.u[layout.node], u)
            continue
        np.testing.assert_array_equal(obs.layout.node, layout.node)
        np.testing.assert_allclose(obs.layout.points, layout.points, rtol=0, atol=1e-15)
        assert abs(obs.layout.W - layout.W).max() < 1e-12
        np.testing.assert_array_equal(obs.u, u)
        if sigma is None:
            assert obs.sigma is None
        else:
            np.testing.assert_array_equal(obs.sigma, sigma)


@pytest.mark.parametrize("scene", [SCENE3, SCENE2], ids=["3d", "2d"])
def test_off_node_points_read_the_interpolated_nodal_field(scene):
    """A linear field is reproduced exactly by the element's shape functions, so the observation of it at
    markers (through the cloud) equals the interpolation of its nodal values; a point on an edge's midpoint
    reads the mean of the edge's nodes, a point on a node that node."""
    roi = scene.roi
    pts = roi.mesh.points
    n, d = pts.shape
    rng = np.random.default_rng(7)
    A, b = rng.normal(size=(d, d)) * 1e-3, rng.normal(size=d) * 1e-4
    U = pts @ A.T + b                                             # nodal values of the linear field
    cell = roi.mesh.cells[3]
    mid = 0.5 * (pts[cell[0]] + pts[cell[1]])
    markers = np.r_[random_markers(roi.mesh, 20, rng), mid[None], pts[[5]]]
    probe = 2
    xyz = np.r_[pts[[probe]], markers]
    fields = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2] if d == 3 else np.zeros(len(xyz))}
    value = xyz @ A.T + b
    for a, name in enumerate(("ux", "uy", "uz")):
        fields[name] = value[:, a] if a < d else np.zeros(len(xyz))
    fields["manipulated"] = (np.arange(len(xyz)) == 0).astype(np.uint8)
    obs = observation_from_cloud(create_cloud(HEADER, fields), roi, cKDTree(pts), "roi", TOL)
    np.testing.assert_allclose(obs.layout.W @ U, obs.u, rtol=0, atol=1e-12 * np.abs(U).max())
    assert obs.layout.node[-1] == 5 and obs.layout.node[0] == probe        # snapped to their nodes
    assert (obs.layout.node[1:-1] < 0).all()
    np.testing.assert_allclose(obs.layout.W[-2].toarray().ravel()[cell[:2]], [0.5, 0.5], atol=1e-12)
    np.testing.assert_allclose(obs.g, U[[probe]], atol=1e-15)


def test_layout_cache_locates_a_repeated_cloud_once(monkeypatch):
    roi = SCENE3.roi
    rng = np.random.default_rng(2)
    layout = make_layout(roi.mesh, np.r_[5, np.full(200, -1)], np.r_[roi.mesh.points[[5]],
                                                                     random_markers(roi.mesh, 200, rng)])
    cache = LayoutCache(roi, TOL, size=2)
    calls = []
    real = cache.locator.locate
    monkeypatch.setattr(cache.locator, "locate", lambda *a, **k: calls.append(1) or real(*a, **k))
    u = rng.normal(scale=1e-4, size=(layout.k, 3))
    first = observation_from_cloud(observation_to_cloud(HEADER, None, u, [5], layout), roi, None, "roi", TOL, cache)
    again = observation_from_cloud(observation_to_cloud(HEADER, None, 2 * u, [5], layout), roi, None, "roi", TOL,
                                   cache)
    assert len(calls) == 1 and cache.hits == 1 and cache.misses == 1 and again.layout is first.layout
    np.testing.assert_array_equal(again.u, 2 * u)
    moved = layout.points.copy()
    moved[3] += 1e-4                                              # another layout: located again
    other = make_layout(roi.mesh, layout.node, moved)
    observation_from_cloud(observation_to_cloud(HEADER, None, u, [5], other), roi, None, "roi", TOL, cache)
    assert len(calls) == 2 and cache.misses == 2


@pytest.mark.parametrize("change, words", [
    (lambda c: c | {"x": np.where(np.arange(c["x"].size) == 4, 1.0, c["x"])}, "observed point 4 at"),
    (lambda c: c | {"manipulated": (np.arange(c["x"].size) == 3).astype(np.uint8)},
     "point 3 is flagged manipulated but is not a ROI node"),
    (lambda c: c | {"sigma": np.where(np.arange(c["x"].size) == 2, 0.0, 1e-5)}, "sigma of point 2 must be"),
    (lambda c: c | {"sigma": np.full(c["x"].size, -1e-5)}, "sigma of point 0 must be"),
    (lambda c: c | {"sigma": np.where(np.arange(c["x"].size) == 2, 1e-300, 1e-5)},   # issue 24, item 1
     "sigma of point 2 is 1e-300 m, below the plausible floor"),
    (lambda c: c | {"node": np.where(np.arange(c["x"].size) == 1, 7, c["node"]).astype(np.uint32),
                    "x": np.where(np.arange(c["x"].size) == 1, c["x"][0], c["x"]),
                    "y": np.where(np.arange(c["x"].size) == 1, c["y"][0], c["y"]),
                    "z": np.where(np.arange(c["x"].size) == 1, c["z"][0], c["z"])}, "duplicate node 7"),
    (lambda c: c | {"node": np.where(np.arange(c["x"].size) == 2, 3_000_000, c["node"]).astype(np.uint32)},
     "unknown node 3000000 at point 2"),
    (lambda c: c | {"sigma": np.full(c["x"].size, np.nan)}, "field 'sigma' has"),
])
def test_malformed_partial_observation_names_the_problem(change, words):
    roi = SCENE3.roi
    rng = np.random.default_rng(3)
    layout = make_layout(roi.mesh, np.r_[7, 9, np.full(5, -1)],
                         np.r_[roi.mesh.points[[7, 9]], random_markers(roi.mesh, 5, rng)])
    msg = observation_to_cloud(HEADER, None, rng.normal(scale=1e-4, size=(layout.k, 3)), [7], layout,
                               np.full(layout.k, 1e-5))
    with pytest.raises(CloudError) as err:                      # a MessageError, or the cloud's own
        observation_from_cloud(create_cloud(HEADER, change(cols(msg))), roi, cKDTree(roi.mesh.points), "roi", TOL)
    assert words in str(err.value)


def test_journal_keeps_partial_observations_for_the_replay(tmp_path):
    roi = SCENE3.roi
    n, d = roi.mesh.points.shape
    rng = np.random.default_rng(4)
    layout = make_layout(roi.mesh, np.r_[5, 8, np.full(9, -1)], np.r_[roi.mesh.points[[5, 8]],
                                                                      random_markers(roi.mesh, 9, rng)])
    cache = LayoutCache(roi, TOL)
    batch = [(rng.normal(size=(n, d)), np.array([5]), (1, 2)),                          # a full field (CBJ1)
             (rng.normal(size=(layout.k, d)), np.array([5]), (1, 3), layout, rng.uniform(1e-5, 1e-4, layout.k)),
             (rng.normal(size=(layout.k, d)), np.array([8]), (1, 4), layout, None)]
    j = Journal(str(tmp_path / "s.json"))
    assert j.append(batch) == 3
    records, problem = Journal(str(tmp_path / "s.json")).read(n, d)
    assert problem is None and [r[0] for r in records] == [1, 2, 3] and records[0][4] is None
    items, bad = replay_items(records, None, n, cache)
    assert bad == 0 and len(items) == 3
    for (_, obs, stamp, _, _), sent in zip(items[1:], batch[1:]):
        np.testing.assert_array_equal(obs.u, sent[0])
        np.testing.assert_array_equal(obs.layout.node, layout.node)
        assert abs(obs.layout.W - layout.W).max() == 0 and stamp == sent[2]
        assert (obs.sigma is None) == (sent[4] is None)
        if sent[4] is not None:
            np.testing.assert_array_equal(obs.sigma, sent[4])
    data = open(j.path, "rb").read()
    open(j.path, "wb").write(data[:-5])                                     # a kill during the last append
    records, problem = Journal(str(tmp_path / "s.json")).read(n, d)
    assert [r[0] for r in records] == [1, 2] and "does not fit" in problem
    outside = (records[1][0], records[1][1], records[1][2], records[1][3],
               (records[1][4][0], records[1][4][1] + 1.0, records[1][4][2]))   # markers moved out of the ROI
    assert replay_items([outside], None, n, cache) == ([], 1)


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def scan_cloud(h, scanner):
    """One scan of ``scanner``; the cloud it published."""
    node = h.plain_node("listener")
    got = []
    node.create_subscription(PointCloud2, "observations", got.append, RELIABLE)
    client = node.create_client(Trigger, "phantom_scanner/scan")
    assert h.spin_until(lambda: scanner._obs.get_subscription_count() >= 1)
    assert h.call(client, Trigger.Request()).success
    assert h.spin_until(lambda: got)
    return got[-1]


def truth(scanner):
    """The noise-free ROI field (n, d) of the scanner's first palpation."""
    from cbc_ros.core.linalg.solve import node_dofs
    node, value = scanner.palpation(0)
    u = scanner.solver.solve(extra_dofs=node_dofs([node], scanner.scene.dim), extra_values=value)[0]
    return u.reshape(-1, scanner.scene.dim)[scanner.scene.sub.node_map]


@pytest.mark.parametrize("observe", ["nodes", "surface", "markers"])
def test_scanner_observes_its_layout_with_the_noise_on_the_observed_values(h, observe):
    scanner = h.add(PhantomScanner, SMALL, observe=observe, markers=25, marker_seed=3, snr=20.0)
    roi = scanner.scene.roi
    msg = scan_cloud(h, scanner)
    obs = observation_from_cloud(msg, roi, cKDTree(roi.mesh.points), "roi", TOL)
    probe = int(scanner.scene.sub.full_to_sub[scanner.probes[0]])
    exact = truth(scanner)
    np.testing.assert_array_equal(obs.manipulated, [probe])
    np.testing.assert_array_equal(obs.g, exact[[probe]])           # the probe's own displacement: exact
    clean = obs.layout.W @ exact
    a = np.linalg.norm(clean, axis=1).max() / 20.0                  # the amplitude of the observed values
    err = np.abs(obs.u - clean)
    assert err.max() <= a * (1 + 1e-12) and err.max() > 0.5 * a
    if observe == "nodes":
        assert obs.layout.full and msg.point_step == 53
        assert [f.name for f in msg.fields] == ["x", "y", "z", "ux", "uy", "uz", "node", "manipulated"]
    elif observe == "surface":
        np.testing.assert_array_equal(obs.layout.node, np.union1d(surface_nodes(roi), [probe]))
        assert not np.isin(obs.layout.node, np.setdiff1d(roi.interface, surface_nodes(roi))).any()
    else:
        assert obs.layout.node.tolist() == [probe] + [-1] * 25
        np.testing.assert_array_equal(obs.layout.points, scanner.layout.points)


def test_scanner_markers_are_seeded_and_bad_observe_parameters_refused(h):
    from cbc_ros.ros.nodes.scanner_node import scanner_layout
    roi = SCENE3.roi
    a, b, c = (scanner_layout(roi, "markers", [5], 30, seed) for seed in (1, 1, 2))
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.allclose(a.points[1:], c.points[1:]) and a.k == 31
    with pytest.raises(ParameterError, match=r"parameter 'observe' must be one of \['nodes', 'surface', 'markers'\]"):
        h.add(PhantomScanner, SMALL, observe="camera")
    with pytest.raises(ParameterError, match="parameter 'markers' rejected"):
        h.add(PhantomScanner, SMALL, observe="markers", markers=0)


def test_estimator_refuses_a_layout_its_estimator_cannot_take_at_start_up(h):
    with pytest.raises(ParameterError) as err:
        h.add(ComplianceEstimator, SMALL, observe="surface", persist=False)        # SMALL: the paper's diag fit
    text = str(err.value)
    assert "'observe' 'surface'" in text and "paper_diag" in text and "output_error (model padding)" in text
    with pytest.raises(ParameterError, match="load check needs every ROI node"):
        h.add(ComplianceEstimator, SMALL, estimator="output_error", observe="markers", load_tolerance=1.0,
              persist=False)


def send(h, pub, est, msg):
    before = est.n_received
    pub.publish(msg)
    assert h.spin_until(lambda: est.n_received > before)
    assert est.wait_idle(30)


def tracker(h, roi, seed):
    """A publisher on ``observations`` (matched), a generator, a probe node on the free surface and a layout
    of it and 40 markers: what a marker tracker sends."""
    node = h.plain_node("tracker")
    pub = node.create_publisher(PointCloud2, "observations", RELIABLE)
    h.wait_matched(pub)
    rng = np.random.default_rng(seed)
    probe = int(np.setdiff1d(roi.classes["surface"], roi.fixed)[0])
    layout = make_layout(roi.mesh, np.r_[probe, np.full(40, -1)], np.r_[roi.mesh.points[[probe]],
                                                                        random_markers(roi.mesh, 40, rng)])
    return pub, rng, probe, layout


def test_rejected_partial_observation_changes_nothing(h, capfd):
    est = h.add(ComplianceEstimator, TINY, estimator="output_error", model="diag", observe="markers", persist=False)
    roi = est.roi
    pub, rng, probe, layout = tracker(h, roi, 5)
    u = rng.normal(scale=1e-5, size=(layout.k, 3))
    send(h, pub, est, observation_to_cloud(HEADER, None, u, [probe], layout))
    assert est.n_rejected == 0 and est.estimator.n_observations == 1 and est.latest is not None
    few = make_layout(roi.mesh, np.r_[probe, -1], np.r_[roi.mesh.points[[probe]], layout.points[[1]]])
    held = np.r_[probe, roi.fixed[:3]]
    bad = {"say nothing": observation_to_cloud(HEADER, None, u[:held.size], [probe], make_layout(roi.mesh, held)),
           "fewer than the": observation_to_cloud(HEADER, None, u[:2], [probe], few),
           "no manipulated node": observation_to_cloud(HEADER, None, u, [], layout)}
    moved = cols(observation_to_cloud(HEADER, None, u, [probe], layout))
    moved["z"][6] += 1.0
    bad["lies outside the ROI mesh"] = create_cloud(HEADER, moved)
    before = (est.estimator.n_observations, est.latest, json.dumps(est.estimator.state()))
    capfd.readouterr()
    for k, (words, msg) in enumerate(bad.items()):
        send(h, pub, est, msg)
        assert est.n_rejected == k + 1, words
        assert (est.estimator.n_observations, est.latest, json.dumps(est.estimator.state())) == before
        lines = [line for line in capfd.readouterr().err.splitlines() if "observation dropped" in line]
        assert len(lines) == 1 and words in lines[0], (words, lines)


def test_paper_estimator_rejects_a_partial_observation_naming_the_missing_nodes(h, capfd):
    est = h.add(ComplianceEstimator, SMALL, persist=False)
    roi = est.roi
    node = h.plain_node("tracker")
    pub = node.create_publisher(PointCloud2, "observations", RELIABLE)
    h.wait_matched(pub)
    n = roi.mesh.n_nodes
    keep = np.arange(n)[5:]
    u = np.random.default_rng(6).normal(scale=1e-5, size=(keep.size, 3))
    capfd.readouterr()
    send(h, pub, est, observation_to_cloud(HEADER, None, u, [keep[0]], make_layout(roi.mesh, keep)))
    assert est.n_rejected == 1 and est.estimator.n_observations == 0 and est.latest is None
    line = [x for x in capfd.readouterr().err.splitlines() if "observation dropped" in x][0]
    assert f"{n} nodes, 5 missing (first: [0, 1, 2, 3, 4])" in line


def test_worker_admits_what_the_callback_could_not_check_yet(tmp_path):
    """The padding model counts its unknowns once its basis is built (on the worker): a partial observation
    that came before is admitted there, and one without enough information is rejected, changing nothing."""
    from cbc_ros.core.cbc import registry
    from cbc_ros.core.cbc.estimators import check_observation
    from cbc_ros.ros.runtime.fit_loop import FitLoop
    scene = scene_from_config({k[6:]: v for k, v in TINY.items() if k.startswith("scene.")})
    roi = scene.roi
    est = registry.make_estimator("oe_padding", roi)
    rejected, published = [], []
    log = type("Log", (), {"info": lambda *a, **k: None, "error": lambda *a, **k: None})()
    loop = FitLoop(est, "", lambda comp, stamp: published.append(stamp), log, None, Journal(str(tmp_path / "s")),
                   rejected.append)
    probe = int(np.setdiff1d(roi.classes["surface"], roi.fixed)[0])
    few = make_layout(roi.mesh, np.r_[probe, -1], np.r_[roi.mesh.points[[probe]], [roi.mesh.points.mean(axis=0)]])
    obs = check_observation(roi, np.full((2, 3), 1e-5), [probe], few)
    loop.handle([("obs", obs, (1, 0), False)])
    assert len(rejected) == 1 and "unknowns of oe_padding" in rejected[0]
    assert est.n_observations == 0 and not published and not (tmp_path / "s.journal").exists()


def test_partial_observations_survive_the_state_file_and_the_journal(h, tmp_path):
    """Two partial observations fitted and saved, a third only journaled (a crash during its fit): the restart
    restores the two from the state file, replays the third, and fits what a core estimator fed all three fits."""
    from cbc_ros.core.cbc import registry
    path = tmp_path / "s.json"
    params = dict(TINY, estimator="output_error", model="diag", observe="markers", state_file=str(path))
    est = h.add(ComplianceEstimator, params)
    roi = est.roi
    pub, rng, probe, layout = tracker(h, roi, 8)
    clean = layout.W @ (rng.normal(scale=1e-5, size=(roi.mesh.n_nodes, 3)))
    sent = [(clean * (k + 1), np.full(layout.k, 1e-6 * (k + 1))) for k in range(3)]
    for k, (u, sigma) in enumerate(sent[:2]):
        msg = observation_to_cloud(HEADER, None, u, [probe], layout, sigma)
        msg.header.stamp.sec = 10 + k
        send(h, pub, est, msg)
    assert est.estimator.n_observations == 2 and est.latest[1] == [11, 0]
    h.remove(est)
    saved = json.loads(path.read_text())["meta"]["journal_seq"]
    j = Journal(str(path))
    j.seq = saved
    j.append([(sent[2][0], [probe], (12, 0), layout, sent[2][1])])
    again = h.add(ComplianceEstimator, params)
    assert h.spin_until(lambda: again.latest is not None and again.latest[1] == [12, 0] and again.wait_idle(0), 30)
    assert again.estimator.n_observations == 3 and again.n_rejected == 0
    core = registry.make_estimator("oe_diag", roi, alpha=0.0)
    for u, sigma in sent:
        core.update(u, [probe], layout, sigma)
    expected = core.estimate().blocks
    np.testing.assert_allclose(again.latest[0].blocks, expected, rtol=1e-6, atol=1e-9 * np.abs(expected).max())


def test_observation_beyond_the_point_cap_is_refused_before_its_columns_are_read():
    from cbc_ros.ros.msgs.observation_cloud import MAX_POINTS
    roi = SCENE3.roi
    q = MAX_POINTS + 1
    msg = create_cloud(HEADER, {k: np.zeros(q) for k in ("x", "y", "z", "ux", "uy", "uz")})
    with pytest.raises(CloudError, match=f"observation has {q} points; at most {MAX_POINTS} are accepted"):
        observation_from_cloud(msg, roi, cKDTree(roi.mesh.points), "roi", TOL)
