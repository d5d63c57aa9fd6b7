"""Single messages and state files that used to crash, stall or poison a node (issue cases 1-7), as named
regression tests against the running nodes: each is rejected with one warning, the node stays alive and its
estimate or model is unchanged."""
from __future__ import annotations

import array
import json
import os
import time

import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from cbc_ros.core.cbc import guard
from cbc_ros.core.cbc.compliance import Compliance
from cbc_ros.core.fem.locate import Locator, OutsideMeshError
from cbc_ros.ros.client import DeformationClient, QueryRejected
from cbc_ros.ros.msgs.compliance_cloud import compliance_to_cloud
from cbc_ros.ros.msgs.observation_cloud import observation_to_cloud
from cbc_ros.ros.msgs.point_cloud import CloudError, read_structured
from cbc_ros.ros.msgs.queries import query_to_cloud
from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
from cbc_ros.ros.nodes.scanner_node import PhantomScanner
from cbc_ros.ros.nodes.server_node import DeformationServer
from cbc_ros.ros.runtime import persist, state
from cbc_ros.ros.runtime.plumbing import LATCHED, RELIABLE
from ros_harness import SMALL, Harness, overrides

def isolated(h, ns, node_class, **params):
    """``node_class`` in namespace ``ns`` (away from the module's rig, which shares the domain)."""
    return h.add_node(node_class(context=h.context, namespace=ns, parameter_overrides=overrides(SMALL, **params)))


def plain(h, ns):
    from rclpy.node import Node
    return h.add_node(Node("src", namespace=ns, context=h.context))


TOPICS = ("observations", "compliance", "force_query", "displacement_query")
U32 = 2**32 - 1


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    h = Harness()
    r = type("Rig", (), {})()
    r.h, r.dir = h, tmp_path_factory.mktemp("hardening")
    r.est = h.add(ComplianceEstimator, SMALL, state_file=str(r.dir / "s.json"))
    r.srv = h.add(DeformationServer, SMALL)
    r.scanner = h.add(PhantomScanner, SMALL)
    node = h.plain_node("attacker")
    r.pubs = {t: node.create_publisher(PointCloud2, t, LATCHED if t == "compliance" else RELIABLE) for t in TOPICS}
    r.truth_pubs = {t: node.create_publisher(PointCloud2, f"ground_truth/{t}", RELIABLE)   # the scanner's own
                    for t in TOPICS if t.endswith("query")}
    r.client = DeformationClient(node)
    r.roi, r.points = r.srv.roi, r.srv.roi.mesh.points
    comp = Compliance(r.roi.interface, np.eye(3) * 200.0 * np.ones((r.roi.interface.size, 1, 1)))
    for pub in [*r.pubs.values(), *r.truth_pubs.values()]:
        h.wait_matched(pub)
    r.pubs["compliance"].publish(compliance_to_cloud(Header(frame_id="roi"), comp, r.points))
    assert h.spin_until(lambda: r.srv.model is not None and r.srv.wait_idle(0))
    yield r
    h.close()


def raw(fields=(), width=0, height=1, point_step=0, row_step=0, data=b""):
    """A PointCloud2 exactly as given (no consistency between its fields)."""
    msg = PointCloud2(header=Header(frame_id="roi"), height=height, width=width, point_step=point_step,
                      row_step=row_step, is_bigendian=False, is_dense=True)
    msg.fields = [PointField(name=n, offset=o, datatype=t, count=c) for n, o, t, c in fields]
    msg.data = array.array("B", data)
    return msg


def deliver(rig, topic, msg, timeout=10.0):
    """Publish ``msg`` and spin until its node counted it; returns (seconds, future of a query's answer)."""
    stamp = rig.client.new_stamp()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    node = rig.est if topic == "observations" else rig.srv
    before = node.n_received
    future = rig.client.expect(stamp, timeout=timeout) if topic.endswith("query") else None
    t0 = time.monotonic()
    rig.pubs[topic].publish(msg)
    if topic in rig.truth_pubs:
        rig.truth_pubs[topic].publish(msg)
    assert rig.h.spin_until(lambda: node.n_received > before and (future is None or future.done()), timeout), \
        f"{topic}: message not processed within {timeout} s"
    return time.monotonic() - t0, future


def state_of(rig):
    return rig.est.estimator.n_observations, rig.est.latest, rig.srv.model


def assert_rejected_everywhere(rig, msg, budget=5.0):
    """``msg`` on every topic: rejected (an empty answer for a query), in bounded time, nothing changed."""
    before = state_of(rig)
    for topic in TOPICS:
        rejected = (rig.est if topic == "observations" else rig.srv).n_rejected
        took, future = deliver(rig, topic, msg, timeout=budget)
        if future is not None:
            with pytest.raises(QueryRejected):
                future.result()
        else:
            assert rig.srv.wait_idle(budget) and rig.est.wait_idle(budget)
        assert (rig.est if topic == "observations" else rig.srv).n_rejected == rejected + 1, topic
        assert took < budget
    assert state_of(rig) == before


def test_case1_query_far_outside_the_mesh_is_rejected_not_fatal(rig, capfd):
    """A coordinate >= 1e154: the k-d tree's distance is infinite and its index one past the end."""
    loc = Locator(rig.roi.mesh)
    for x in (1e154, 1e200, 1.7e308):
        with pytest.raises(OutsideMeshError, match="outside the ROI mesh"):
            loc.locate([[x, 0.03, 0.05]])
    before = state_of(rig)
    for kind in ("force", "displacement"):
        scanned = rig.scanner.n_received
        msg = query_to_cloud(Header(frame_id="roi"), kind, [[0.0, 0.0, 1e-4]], points=[[1e155, 0.03, 0.05]])
        _, future = deliver(rig, f"{kind}_query", msg)
        with pytest.raises(QueryRejected):
            future.result()
        assert rig.h.spin_until(lambda: rig.scanner.n_received > scanned)
    assert state_of(rig) == before
    err = capfd.readouterr().err
    assert err.count("lies outside the ROI mesh") == 4                 # server and scanner, both queries


def test_case2_empty_cloud_of_2_to_the_32_squared_points_is_rejected(rig):
    """No fields, point_step = row_step = 0, width = height = 2^32 - 1, no data."""
    msg = raw(width=U32, height=U32)
    with pytest.raises(CloudError, match="point_step 0"):
        read_structured(msg)
    assert_rejected_everywhere(rig, msg)


def test_case3_a_field_of_count_2_to_the_32_allocates_nothing(rig):
    """One PointField with count 2^32 - 1, width 0, no data: refused before a name per element is built."""
    msg = raw([("x", 0, PointField.FLOAT64, U32)])
    t0 = time.monotonic()
    with pytest.raises(CloudError, match="count"):
        read_structured(msg)
    assert time.monotonic() - t0 < 1.0
    assert_rejected_everywhere(rig, msg)


def test_case4_duplicate_name_check_is_linear(rig):
    """A field 'a' of count 30000 plus a field named 'a_29999' (about 100 bytes)."""
    msg = raw([("a", 0, PointField.UINT8, 30000), ("a_29999", 30000, PointField.UINT8, 1)])
    assert_rejected_everywhere(rig, msg, budget=2.0)
    # within the caps, a duplicate among many sub-fields is still found (and named)
    dup = raw([("a", 0, PointField.UINT8, 1000), ("a_999", 1000, PointField.UINT8, 1)], point_step=1001)
    with pytest.raises(CloudError, match="duplicate field name 'a_999'"):
        read_structured(dup)


def observation(rig, u):
    return observation_to_cloud(Header(frame_id="roi"), rig.points, u, [5])


def test_case5_absurd_displacements_are_refused_by_the_plausibility_bound(rig, capfd):
    extent = float(np.ptp(rig.points, axis=0).max())
    assert rig.est.bounds.displacement == pytest.approx(extent)
    for scale in (1e300, 1e3, 2 * extent):
        u = np.full(rig.points.shape, scale)
        before, rejected = state_of(rig), rig.est.n_rejected
        deliver(rig, "observations", observation(rig, u))
        assert rig.est.wait_idle(10)
        assert rig.est.n_rejected == rejected + 1 and state_of(rig) == before
    assert "plausibility bound" in capfd.readouterr().err


def test_case5_the_core_refuses_absurd_observations_whatever_the_node_bound(tmp_path):
    """Without the node's bound (set huge), u = 1e299 used to reach the estimator, whose fit then failed
    and was rolled back; the core's own check now refuses it (issue 24, item 6), and the following valid
    observations are fitted as if it had never come."""
    h = Harness()
    try:
        est = isolated(h, "/t5", ComplianceEstimator, state_file=str(tmp_path / "s.json"), max_displacement=1e300)
        pub = plain(h, "/t5").create_publisher(PointCloud2, "observations", RELIABLE)
        h.wait_matched(pub)
        pts = est.roi.mesh.points
        good = np.random.default_rng(1).normal(scale=1e-4, size=pts.shape)
        for u in (np.full(pts.shape, 1e299), good):
            pub.publish(observation_to_cloud(Header(frame_id="roi"), pts, u, [5]))
        assert h.spin_until(lambda: est.n_received == 2 and est.wait_idle(0))
        assert est.n_rejected == 1 and est._loop.n_dropped == 0
        assert est.estimator.n_observations == 1 and est.latest is not None
        ref = state.make_estimator("equation_error", est.roi, "diag", 0.0)
        ref.update(good, [5])
        np.testing.assert_array_equal(est.latest[0].blocks, ref.estimate().blocks)
    finally:
        h.close()


class _Fragile:
    """A toy estimator whose fit fails while a poisoned observation is in its statistics."""

    def __init__(self):
        self.obs = []

    def update(self, u, manipulated):
        self.obs.append(float(u))

    def estimate(self):
        if any(x > 1e200 for x in self.obs):
            raise ValueError("array must not contain infs or NaNs")
        return Compliance(np.arange(1), np.full((1, 1, 1), sum(self.obs)), "diag")

    def state(self):
        return {"obs": list(self.obs)}

    def load_state(self, s):
        self.obs = list(s["obs"])


def test_guard_bisects_a_batch_and_keeps_every_good_observation():
    est = _Fragile()
    batch = [(x, ()) for x in (1.0, 2.0, 1e300, 4.0, 1e300, 8.0)]
    out = guard.apply(est, batch)
    assert [i for i, _ in out.dropped] == [2, 4] and out.accepted == [0, 1, 3, 5]
    assert sorted(est.obs) == [1.0, 2.0, 4.0, 8.0] and out.estimate.blocks[0, 0, 0] == 15.0
    assert "infs or NaNs" in out.dropped[0][1]
    assert guard.apply(est, [(1e300, ())]).estimate is None and sorted(est.obs) == [1.0, 2.0, 4.0, 8.0]


def _fresh_roi():
    from cbc_ros.core.scene.config import scene_from_config
    return scene_from_config({k[6:]: v for k, v in SMALL.items() if k.startswith("scene.")}).roi


def _saved_file(tmp_path, name="s.json"):
    roi = _fresh_roi()
    est = state.make_estimator("equation_error", roi, "diag", 0.0)
    est.update(np.random.default_rng(2).normal(scale=1e-4, size=roi.mesh.points.shape), [5])
    path = tmp_path / name
    state.save(str(path), est.estimate(), est, (3, 4))
    return path, json.loads(path.read_text())


STATE_DAMAGE = {
    "stamp 1e30": lambda d: d["meta"].update(stamp=[1e30, -5]),
    "stamp too large": lambda d: d["meta"].update(stamp=[2**40, 0]),
    "negative nanoseconds": lambda d: d["meta"].update(stamp=[0, -5]),
    "stamp not a list": lambda d: d["meta"].update(stamp="now"),
    "stamp missing": lambda d: d["meta"].pop("stamp"),
    "meta not an object": lambda d: d.update(meta=[1]),
    "estimator_state missing": lambda d: d["meta"].pop("estimator_state"),
    "n_observations negative": lambda d: d["meta"]["estimator_state"].update(n_observations=-1),
    "n_observations a string": lambda d: d["meta"]["estimator_state"].update(n_observations="1"),
    "statistics wrong shape": lambda d: d["meta"]["estimator_state"].update(M=[[1.0]]),
    "nodes negative": lambda d: d.update(nodes=[-1] * len(d["nodes"])),
    "blocks of strings": lambda d: d.update(blocks="x"),
}


@pytest.mark.parametrize("case", list(STATE_DAMAGE) + ["infinity", "not JSON", "a list", "deep"])
def test_case6_every_field_of_the_state_file_is_validated(tmp_path, case):
    path, data = _saved_file(tmp_path)
    if case in STATE_DAMAGE:
        STATE_DAMAGE[case](data)
        path.write_text(json.dumps(data))
    else:
        text = {"infinity": path.read_text().replace("[3, 4]", "[3, 4], \"x\": 1e999"), "not JSON": "{\"meta\": ",
                "a list": "[1, 2]", "deep": "[" * 100000 + "]" * 100000}[case]
        path.write_text(text)
    est = state.make_estimator("equation_error", _fresh_roi(), "diag", 0.0)
    with pytest.raises(ValueError):
        state.load(str(path), est)


def test_case6_estimator_with_a_bad_stamp_in_its_state_file_starts_empty(tmp_path, capfd):
    path, data = _saved_file(tmp_path)
    data["meta"]["stamp"] = [1e30, -5]
    path.write_text(json.dumps(data))
    persist.tmp_path(path)
    open(persist.tmp_path(path), "w").write("{\"partial")        # left by a kill -9 during a save
    h = Harness()
    try:
        est = isolated(h, "/t6", ComplianceEstimator, state_file=str(path))
        assert est.latest is None and est.estimator.n_observations == 0
        assert not os.path.exists(persist.tmp_path(path))
    finally:
        h.close()
    err = capfd.readouterr().err
    assert "ignoring state file" in err and "meta.stamp" in err and "interrupted save" in err


def test_case7_estimate_is_on_disk_before_it_is_published_and_a_failed_save_says_so(tmp_path, capfd,
                                                                                     monkeypatch):
    h = Harness()
    try:
        path = tmp_path / "s.json"
        est = isolated(h, "/t7", ComplianceEstimator, state_file=str(path))
        node = plain(h, "/t7")
        pub = node.create_publisher(PointCloud2, "observations", RELIABLE)
        seen = []
        node.create_subscription(PointCloud2, "compliance", lambda m: seen.append(
            (m.header.stamp.sec, m.header.stamp.nanosec, path.exists() and json.loads(path.read_text())["meta"]
             ["stamp"])), LATCHED)
        h.wait_matched(pub)
        pts = est.roi.mesh.points
        u = np.random.default_rng(3).normal(scale=1e-4, size=pts.shape)
        msg = observation_to_cloud(Header(frame_id="roi"), pts, u, [5])
        msg.header.stamp.sec = 11
        pub.publish(msg)
        assert h.spin_until(lambda: len(seen) == 1)
        assert seen[0] == (11, 0, [11, 0])                      # the file already held what was published
        def full(fd):
            raise OSError(28, "No space left on device")
        monkeypatch.setattr(persist.os, "fsync", full)            # the disk fills up during the next save
        msg.header.stamp.sec = 12
        pub.publish(msg)
        assert h.spin_until(lambda: len(seen) == 2)
        assert "No space left" in est._loop.persist_error
        monkeypatch.undo()
        assert not os.path.exists(persist.tmp_path(path))
        assert est.latest[1] == [12, 0] and json.loads(path.read_text())["meta"]["stamp"] == [11, 0]
        status = json.loads(h.call(node.create_client(Trigger, "/t7/compliance_estimator/status"), Trigger.Request(),
                                   attempts=3).message)
        assert status["persist_error"] == est._loop.persist_error
    finally:
        h.close()
    assert "estimate published but not saved" in capfd.readouterr().err


def test_loss_meter_counts_sequence_gaps_per_writer():
    from cbc_ros.ros.runtime.overload import LossMeter
    warned = []
    log = type("Log", (), {"warning": lambda self, m: warned.append(m)})()
    meter = LossMeter(log)
    seen = []
    cb = meter.wrap("q", seen.append)
    for seq in (1, 2, 5, 6, 10):                                    # one writer: 2 + 3 lost
        cb(seq, {"publication_sequence_number": seq})
    assert seen == [1, 2, 5, 6, 10] and meter.lost["q"] == 5 and meter.received["q"] == 5
    assert len(warned) == 1 and "overloaded" in warned[0]          # throttled: one warning
    for seq in (1, 2, 3):                                           # a second writer starts: no loss
        cb(seq, {"publication_sequence_number": seq})
    cb(0, {"publication_sequence_number": None})                    # an RMW without sequence numbers
    assert meter.lost["q"] == 5 and meter.status()["delivered"]["q"] == 9


def test_case9_queries_dropped_in_dds_are_counted_and_reported(tmp_path, capfd):
    """1,000 queries published faster than the server takes them (its queue holds 100): every one is either
    answered or counted as lost, and the server says it is overloaded."""
    h = Harness()
    try:
        srv = isolated(h, "/t9", DeformationServer, boundary="bottom", executor="single")   # counts losses
        node = plain(h, "/t9")
        pub = node.create_publisher(PointCloud2, "force_query", RELIABLE)
        h.wait_matched(pub)
        msg = query_to_cloud(Header(frame_id="roi"), "force", [[0.0, 0.0, -0.01]], nodes=[60])
        pub.publish(msg)                                            # the server now knows this writer
        assert h.spin_until(lambda: srv.n_received == 1)
        sent = 1001
        for i in range(1, sent):
            msg.header.stamp.sec = i
            pub.publish(msg)
        last = lambda: srv.n_received and srv.meter.received["force_query"] + srv.meter.lost["force_query"]  # noqa
        assert h.spin_until(lambda: last() == sent, 30), (srv.n_received, srv.meter.status())
        assert srv.meter.lost["force_query"] > 0 and srv.n_received == srv.meter.received["force_query"]
        status = json.loads(h.call(node.create_client(Trigger, "/t9/deformation_server/status"), Trigger.Request(),
                                   attempts=3).message)
        assert status["lost"]["force_query"] == srv.meter.lost["force_query"]
    finally:
        h.close()
    assert "overloaded" in capfd.readouterr().err


WRITER = r"""
import sys
import numpy as np
from cbc_ros.ros.runtime import persist
path, k = sys.argv[1], 0
big = np.random.default_rng(0).normal(size=100_000).tolist()       # about 2 MB of JSON per save
while True:
    k += 1
    persist.write_json(path, {"k": k, "payload": big, "check": sum(big[:10]) + k})
    print(k, flush=True)
"""


def test_case7_kill_9_at_any_moment_of_a_save_leaves_the_old_or_the_new_file(tmp_path):
    """SIGKILL loops around the save: afterwards the file is whole (the last or the one before), and the
    temporary file a kill left is what clean_stale removes."""
    import signal
    import subprocess
    import sys
    path = tmp_path / "s.json"
    rng = np.random.default_rng(7)
    last = 0
    for _ in range(8):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True)
        first = proc.stdout.readline()                   # one save done: the kill falls among the later ones
        assert first.strip(), "the writer did not start"
        time.sleep(float(rng.uniform(0.0, 0.3)))        # a random moment of a later save, not a wait
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        data = json.loads(path.read_text())              # whole: never a partial file
        assert data["check"] == pytest.approx(sum(data["payload"][:10]) + data["k"]) and data["k"] >= 1
        persist.clean_stale(path)
        assert not os.path.exists(persist.tmp_path(path))
        last = data["k"]
    assert last >= 1


def test_journal_reads_back_what_was_appended_and_stops_at_a_cut_record(tmp_path):
    from cbc_ros.ros.runtime.journal import Journal
    j = Journal(str(tmp_path / "s.json"))
    rng = np.random.default_rng(4)
    batch = [(rng.normal(size=(5, 3)), [1], (7, k)) for k in range(3)]
    assert j.append(batch[:2]) == 2 and j.append(batch[2:]) == 3
    records, problem = Journal(str(tmp_path / "s.json")).read(5, 3)
    assert problem is None and [r[0] for r in records] == [1, 2, 3]
    for (seq, u, m, stamp, where), (u0, m0, s0) in zip(records, batch):
        assert where is None                                       # full fields
        np.testing.assert_array_equal(u, u0)
        assert m.tolist() == m0 and stamp == s0
    with open(j.path, "ab") as fh:
        fh.write(b"CBJ1\x04\x00")                                   # a kill during an append
    again = Journal(str(tmp_path / "s.json"))
    records, problem = again.read(5, 3, after=1)
    assert [r[0] for r in records] == [2, 3] and "cut short" in problem and again.seq == 3
    assert Journal(str(tmp_path / "s.json")).read(6, 3)[0] == []   # another ROI: nothing replayed


def test_case7_observations_of_an_unfinished_first_fit_are_replayed_after_a_crash(tmp_path):
    """A crash during the first fit: nothing was saved yet, but the journal has the observations; the restart
    replays them, publishes their estimate, saves it and empties the journal.  Records already in a saved
    state file (seq <= meta.journal_seq) are not counted twice."""
    from cbc_ros.ros.runtime.journal import Journal
    roi = _fresh_roi()
    rng = np.random.default_rng(5)
    obs = [(rng.normal(scale=1e-4, size=roi.mesh.points.shape), [5], (20 + k, 0)) for k in range(3)]
    path = tmp_path / "s.json"
    Journal(str(path)).append(obs[:2])
    h = Harness()
    try:
        est = isolated(h, "/t7j", ComplianceEstimator, state_file=str(path))
        assert h.spin_until(lambda: est.latest is not None and est.wait_idle(0))
        assert est.estimator.n_observations == 2 and est.latest[1] == [21, 0]
        ref = state.make_estimator("equation_error", roi, "diag", 0.0)
        for u, m, _ in obs[:2]:
            ref.update(u, m)
        np.testing.assert_array_equal(est.latest[0].blocks, ref.estimate().blocks)
        assert path.exists() and not os.path.exists(Journal(str(path)).path)
        saved = json.loads(path.read_text())["meta"]["journal_seq"]
    finally:
        h.close()
    j = Journal(str(path))                                           # a crash after the rename, before the clear
    j.seq = saved - 2
    j.append(obs)                                                    # seqs saved-1, saved (in the file), saved+1
    h = Harness()
    try:
        est = isolated(h, "/t7k", ComplianceEstimator, state_file=str(path))
        assert h.spin_until(lambda: est.latest is not None and est.latest[1] == [22, 0] and est.wait_idle(0))
        assert est.estimator.n_observations == 3
    finally:
        h.close()
