"""The observation journal across restarts (issue 24): nothing journaled is lost, nothing is replayed twice."""
from __future__ import annotations

import numpy as np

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
