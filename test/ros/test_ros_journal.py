"""The observation journal across restarts (issue 24): nothing journaled is lost, nothing is replayed twice."""
from __future__ import annotations

import os
from types import SimpleNamespace

import numpy as np
import pytest

from cbc_ros.ros.runtime.journal import Journal

N, D = 441, 3


def record(i=0):
    u = np.zeros((N, D))
    u[i % N, 0] = 1e-4 * (i + 1)
    return u, np.array([224]), (1, i)


def test_records_written_after_a_restart_without_journal_file_are_replayed(tmp_path):
    """Item 2: with no journal file, read used to return before taking seq from the saved journal_seq, so
    the next records got seq 1, 2, ... and the next replay (after journal_seq 5) skipped them."""
    path = str(tmp_path / "state.json")
    j = Journal(path)
    assert j.read(N, D, 5) == ([], None)
    assert j.seq == 5
    assert j.append([record(0)]) == 6
    records, problem = Journal(path).read(N, D, 5)
    assert problem is None and [r[0] for r in records] == [6]


def test_a_record_repeated_in_the_journal_is_replayed_once(tmp_path):
    """Item 4: the same record repeated 200 times was replayed each time; sequence numbers only grow, so a
    record whose seq is not above the previous one's is a copy, skipped and reported."""
    path = str(tmp_path / "state.json")
    j = Journal(path)
    j.append([record(0)])
    with open(j.path, "rb") as fh:
        one = fh.read()
    j.append([record(1)])
    with open(j.path, "ab") as fh:
        fh.write(one * 200)
    records, problem = Journal(path).read(N, D, 0)
    assert [r[0] for r in records] == [1, 2]
    assert "200 record(s) repeat" in problem
    np.testing.assert_array_equal(records[0][1], record(0)[0])


def test_the_first_observation_into_a_new_state_directory_is_journaled(tmp_path):
    """Item 7: the journal's directory did not exist before the first save, so the first append failed
    ("journal: FileNotFoundError"); the journal makes it, and so does the node at start-up."""
    path = str(tmp_path / "new" / "dir" / "state.json")
    j = Journal(path)
    assert j.append([record(0)]) == 1
    assert [r[0] for r in Journal(path).read(N, D, 0)[0]] == [1]


def test_the_estimator_makes_its_state_directory_or_says_why_it_cannot(tmp_path):
    from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
    from cbc_ros.ros.runtime.params import ParameterError
    from ros_harness import SMALL, Harness, overrides
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    h = Harness()
    try:
        make = lambda path: ComplianceEstimator(context=h.context, namespace="/j7",          # noqa: E731
                                                parameter_overrides=overrides(SMALL, state_file=str(path)))
        h.add_node(make(tmp_path / "fresh" / "state.json"))
        assert (tmp_path / "fresh").is_dir()
        with pytest.raises(ParameterError, match=r"state_file'.*a_file/state.json'.*cannot be made"):
            make(blocker / "state.json")
    finally:
        h.close()


def test_diagnostics_warn_while_the_state_file_is_behind_not_for_ever():
    from cbc_ros.ros.runtime.diagnostics import WARN, OK, estimator_status
    node = SimpleNamespace(latest=None, n_persist_errors=1, persist_error="journal: OSError: EIO",
                           estimator=SimpleNamespace(n_observations=1), _path="/x", n_received=1, n_rejected=0,
                           meter=None)
    assert estimator_status(node)[1] == WARN
    node.persist_error = None                          # the next save went through: the file is current
    name, level, message, values = estimator_status(node)
    assert level == OK and values["persistence_errors"] == 1


def _observations(roi, k):
    """``k`` full-field observation clouds stamped 30 s, 31 s, ..."""
    from cbc_ros.ros.msgs.observation_cloud import observation_to_cloud
    from std_msgs.msg import Header
    rng = np.random.default_rng(24)
    out = []
    for i in range(k):
        msg = observation_to_cloud(Header(frame_id="roi"), roi.mesh.points,
                                   rng.normal(scale=1e-4, size=roi.mesh.points.shape), [5])
        msg.header.stamp.sec = 30 + i
        out.append(msg)
    return out


def _estimator(h, ns, path):
    """An equation-error estimator in namespace ``ns`` keeping its state in ``path``, and a publisher to it."""
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2
    from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
    from cbc_ros.ros.runtime.plumbing import RELIABLE
    from ros_harness import SMALL, overrides
    est = h.add_node(ComplianceEstimator(context=h.context, namespace=ns,
                                         parameter_overrides=overrides(SMALL, state_file=str(path))))
    source = h.add_node(Node("src", namespace=ns, context=h.context))
    pub = source.create_publisher(PointCloud2, "observations", RELIABLE)
    h.wait_matched(pub)
    return est, pub


def test_observations_queued_behind_the_worker_are_journaled_when_accepted(tmp_path):
    """Item 3: the journal used to take a batch only when the worker started fitting it, so what waited behind
    the padding warm-up or a fit was in memory only, and a signal lost it."""
    import threading
    from ros_harness import Harness
    path = tmp_path / "s.json"
    h = Harness()
    gate = threading.Event()
    try:
        est, pub = _estimator(h, "/j3a", path)
        est._loop._warm = lambda: gate.wait(30)          # the worker busy (as during the padding warm-up)
        est._worker.put(("warm",))
        for msg in _observations(est.roi, 3):
            pub.publish(msg)
        assert h.spin_until(lambda: est.n_received == 3)
        records, problem = Journal(str(path)).read(est.roi.mesh.n_nodes, 3, 0)
        assert problem is None and [r[0] for r in records] == [1, 2, 3]     # on disk before any fit
        gate.set()
        assert est.wait_idle(30) and est.estimator.n_observations == 3
    finally:
        gate.set()
        h.close()


def test_a_save_names_only_what_its_estimate_includes_and_keeps_the_rest_journaled(tmp_path):
    """Item 3: an observation accepted during a fit is journaled at once; the save of that fit records the
    journal_seq of what its estimate includes, and keeps the later record, so that a crash right after the
    save restores one and replays the other: both, neither lost nor counted twice."""
    import json
    import shutil
    import threading
    from ros_harness import Harness
    path, crash = tmp_path / "s.json", tmp_path / "crash"
    h = Harness()
    gate, inside = threading.Event(), threading.Event()
    try:
        est, pub = _estimator(h, "/j3b", path)
        update, publish = est.estimator.update, est._loop._publish

        def slow_update(*args):                          # the first fit waits until the second observation is in
            inside.set()
            gate.wait(30)
            return update(*args)

        def publish_and_crash(comp, stamp):             # the files as a kill right after the first save leaves them
            if not crash.exists():
                shutil.copytree(tmp_path, crash, ignore=shutil.ignore_patterns("crash"))
            publish(comp, stamp)
        est.estimator.update, est._loop._publish = slow_update, publish_and_crash
        first, second = _observations(est.roi, 2)
        pub.publish(first)
        assert h.spin_until(inside.is_set)
        pub.publish(second)
        assert h.spin_until(lambda: est.n_received == 2)
        gate.set()
        assert h.spin_until(lambda: est.wait_idle(0) and est.estimator.n_observations == 2, 30)
        assert json.loads((crash / "s.json").read_text())["meta"]["journal_seq"] == 1
    finally:
        gate.set()
        h.close()
    h = Harness()
    try:
        again, _ = _estimator(h, "/j3c", crash / "s.json")
        assert h.spin_until(lambda: again.wait_idle(0) and again.latest is not None and again.latest[1] == [31, 0], 30)
        assert again.estimator.n_observations == 2
    finally:
        h.close()


def test_a_save_drops_the_journal_up_to_what_it_includes_only(tmp_path):
    """Item 3: the journal keeps the records after the saved journal_seq (accepted during the fit), and a record
    it cannot parse (a kill during an append) with everything after it; the replay reads them as before."""
    path = str(tmp_path / "state.json")
    j = Journal(path)
    j.append([record(i) for i in range(4)])
    with open(j.path, "ab") as fh:
        fh.write(b"CBJ1\x04\x00")
    j.drop_through(2)
    records, problem = Journal(path).read(N, D, 0)
    assert [r[0] for r in records] == [3, 4] and "cut short" in problem
    np.testing.assert_array_equal(records[0][1], record(2)[0])
    j.drop_through(4)
    assert not (tmp_path / "state.json.journal").exists()


def test_the_worker_fsyncs_the_journal_before_a_fit(tmp_path):
    """Item 3: the callback's append is a write (no fsync: 0.1 ms instead of 3 ms per observation); the worker
    fsyncs the journal once per batch, before the fit."""
    from cbc_ros.ros.runtime.fit_loop import FitLoop
    events = []

    class Spy(Journal):
        def sync(self):
            events.append("sync")
            super().sync()

    class Est:
        n_observations = 0

        def admit(self, obs):
            pass

        def update(self, *args):
            events.append("update")

        def estimate(self):
            raise ValueError("no estimate: this test stops at the fit")

        state = load_state = lambda self, *a: None                 # noqa: E731

    log = SimpleNamespace(info=lambda *a, **k: None, error=lambda *a, **k: None)
    loop = FitLoop(Est(), "", lambda *a: None, log, journal=Spy(str(tmp_path / "s.json")))
    obs = SimpleNamespace(u=record(0)[0], manipulated=np.array([224]), layout=None, sigma=None)
    seq = loop.accept(obs, (1, 0))
    assert seq == 1 and events == [] and os.path.getsize(tmp_path / "s.json.journal") > 0
    loop.handle([("obs", obs, (1, 0), True, seq)])
    assert events[:2] == ["sync", "update"]
