"""Stamps and sequence numbers (issue 24, item 5): the estimate's stamp is the newest stamp taken in and
never moves back; negative stamps are refused; a state file's journal_seq is an integer in [0, 2^63)."""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from std_msgs.msg import Header

from cbc_ros.core.cbc.compliance import Compliance
from cbc_ros.ros.msgs.rules import MessageError, observation_stamp
from cbc_ros.ros.runtime import state
from cbc_ros.ros.runtime.fit_loop import FitLoop
from cbc_ros.ros.runtime.journal import replay_items
from ros_harness import SMALL


class _Sum:
    """A toy estimator: the estimate is the sum of the observations."""

    def __init__(self):
        self.obs = []

    n_observations = property(lambda self: len(self.obs))

    def admit(self, obs):
        pass

    def update(self, u, manipulated):
        self.obs.append(float(u))

    def estimate(self):
        return Compliance(np.arange(1), np.full((1, 1, 1), sum(self.obs)), "diag")

    def state(self):
        return {"obs": list(self.obs)}

    def load_state(self, s):
        self.obs = list(s["obs"])

    def reset(self):
        self.obs = []


class _Log:
    def info(self, *a, **k):
        pass

    error = warning = info


def _item(x, stamp):
    return ("obs", SimpleNamespace(u=x, manipulated=(), layout=None, sigma=None), stamp, True)


def test_the_estimate_stamp_is_the_newest_taken_in_and_never_moves_back():
    published = []
    loop = FitLoop(_Sum(), "", lambda comp, stamp: published.append(stamp), _Log(), stamp=(10, 0))
    loop.handle([_item(1.0, (5, 0))])                  # older than the restored estimate's stamp
    loop.handle([_item(1.0, (20, 7)), _item(1.0, (12, 0))])
    loop.handle([_item(1.0, (19, 0))])
    assert published == [(10, 0), (20, 7), (20, 7)]
    loop.handle([("reset",)])
    loop.handle([_item(1.0, (3, 0))])                  # after a reset the stamps start again
    assert published[-2:] == [None, (3, 0)]


def _header(sec, nsec=0):
    h = Header(frame_id="roi")
    h.stamp.sec, h.stamp.nanosec = sec, nsec
    return h


def test_negative_observation_stamps_are_refused():
    assert observation_stamp(_header(0)) == (0, 0)
    assert observation_stamp(_header(7, 5)) == (7, 5)
    with pytest.raises(MessageError, match=r"stamp -2147483648 s .*negative"):
        observation_stamp(_header(-2**31))
    u = np.zeros((3, 3))
    items, bad = replay_items([(1, u, np.array([0]), (-5, 0), None), (2, u, np.array([0]), (5, 0), None)])
    assert bad == 1 and [it[2] for it in items] == [(5, 0)]


def _saved(tmp_path):
    from cbc_ros.core.scene.config import scene_from_config
    roi = scene_from_config({k[6:]: v for k, v in SMALL.items() if k.startswith("scene.")}).roi
    est = state.make_estimator("equation_error", roi, "diag", 0.0)
    est.update(np.random.default_rng(2).normal(scale=1e-4, size=roi.mesh.points.shape), [5])
    path = tmp_path / "s.json"
    state.save(str(path), est.estimate(), est, (3, 4))
    return path, json.loads(path.read_text()), est


@pytest.mark.parametrize("field, value, words", [
    ("journal_seq", 10**30, "journal_seq must be an integer in"),
    ("journal_seq", 2**63, "journal_seq must be an integer in"),
    ("journal_seq", 1e30, "journal_seq must be an integer in"),
    ("stamp", [-2**31, 0], "not a ROS time"),
    ("stamp", [-1, 0], "not a ROS time"),
])
def test_state_file_stamp_and_journal_seq_are_bounded(tmp_path, field, value, words):
    path, data, est = _saved(tmp_path)
    data["meta"][field] = value
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=words):
        state.load(str(path), est)
    data["meta"][field] = 2**63 - 1 if field == "journal_seq" else [0, 0]
    path.write_text(json.dumps(data))
    assert state.load(str(path), est) is not None
