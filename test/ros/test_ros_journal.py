"""The observation journal across restarts (issue 24): nothing journaled is lost, nothing is replayed twice."""
from __future__ import annotations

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
