"""Where to palpate next over ROS: the estimator's ``~/suggest`` and latched ``~/suggestions``, the scanner's
``probe_policy: suggested`` (the loop end to end on the shipped 2D phantom), their start-up checks, and the
scanner's fallback to its grid (cbc_ros.ros.runtime.suggestions, cbc_ros.ros.runtime.probe_policy)."""
from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import yaml
from scipy.spatial import cKDTree
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger

from cbc_ros.core.cbc.compliance import CoupledCompliance
from cbc_ros.core.cbc.suggest import REF_PALPATIONS
from cbc_ros.core.scene.config import scene_from_config
from cbc_ros.demo_loop import site
from cbc_ros.ros.msgs.observation_cloud import observation_from_cloud
from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
from cbc_ros.ros.nodes.scanner_node import PhantomScanner
from cbc_ros.ros.runtime.params import ParameterError, config_file
from cbc_ros.ros.runtime.plumbing import LATCHED, RELIABLE
from cbc_ros.ros.runtime.probe_policy import SUGGESTIONS, SuggestionFollower
from cbc_ros.ros.runtime.suggestions import SuggestConfig, Suggester
from ros_harness import TINY, Harness, overrides

ENTRY_KEYS = {"node", "point", "direction", "reduction", "reduction_forces", "reduction_palpations",
              "reduction_with_force", "force_helps"}
RANKING_KEYS = {"stamp", "frame_id", "n_observations", "trigger", "objective", "objective_palpations", "targets",
                "queries", "palpation_queries", "candidates", "probe_m", "noise_m", "rank", "cost_s", "entries",
                "ranking"}
PALPATIONS = 2          # suggest_palpations of the loop (the default is 8): the parameter reaches the ranking
LOG = logging.getLogger("test_ros_suggest")


def shipped(name: str) -> dict:
    """A shipped parameter file as flat overrides (an empty list is "not set", as rcl reads it from a file)."""
    values = yaml.safe_load(config_file(name).read_text())["/**"]["ros__parameters"]
    values.update({f"scene.{k}": v for k, v in values.pop("scene").items()})
    return {k: (None if v == [] else v) for k, v in values.items()}


P2D = dict(shipped("phantom2d.yaml"), frame_id="roi", persist=False)


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def stamp_of(msg) -> list:
    return [msg.header.stamp.sec, msg.header.stamp.nanosec]


class Loop:
    """Scanner and estimator on the 2D phantom, a tester listening to observations and rankings."""

    def __init__(self, h, scanner=None, estimator=None):
        self.h = h
        self.scanner = h.add(PhantomScanner, P2D, **(scanner or {}))
        self.estimator = h.add(ComplianceEstimator, P2D, **(estimator or {}))
        self.node = h.plain_node("tester")
        self.observed, self.ranked = [], []
        self.node.create_subscription(PointCloud2, "observations", self.observed.append, RELIABLE)
        self.node.create_subscription(String, SUGGESTIONS, lambda m: self.ranked.append(json.loads(m.data)), LATCHED)
        self.scan_client = self.node.create_client(Trigger, "phantom_scanner/scan")
        self.suggest_client = self.node.create_client(Trigger, "compliance_estimator/suggest")

    def scan(self) -> str:
        """One palpation, once the estimator listens; the scanner's response message."""
        n = len(self.observed)
        assert self.h.spin_until(lambda: self.scanner._obs.get_subscription_count() >= 2)
        response = self.h.call(self.scan_client, Trigger.Request())
        assert response.success, response.message
        assert self.h.spin_until(lambda: len(self.observed) > n)
        return response.message

    def estimated(self) -> None:
        """Until the estimator has published the estimate that holds the last scan."""
        want = stamp_of(self.observed[-1])
        assert self.h.spin_until(lambda: self.estimator.latest is not None and self.estimator.latest[1] == want, 60)

    def ranking_of_last_scan(self) -> dict:
        want = stamp_of(self.observed[-1])
        assert self.h.spin_until(lambda: bool(self.ranked) and self.ranked[-1]["stamp"] == want, 90)
        return self.ranked[-1]

    def suggest(self):
        return self.h.call(self.suggest_client, Trigger.Request(), attempts=3)


def check_ranking(msg: dict, roi, top: int, palpations: int = REF_PALPATIONS) -> None:
    """A ranking message's keys and invariants; ``palpations`` the reference palpation sites asked for (fewer
    where the ROI's free skin has fewer nodes)."""
    assert set(msg) == RANKING_KEYS and msg["frame_id"] == "roi"
    ranking = msg["ranking"]
    assert 0 < len(ranking) == min(top, msg["entries"])
    reductions = [e["reduction"] for e in ranking]
    assert reductions == sorted(reductions, reverse=True)
    for e in ranking:
        assert set(e) == ENTRY_KEYS and isinstance(e["force_helps"], bool)
        np.testing.assert_allclose(e["point"], roi.mesh.points[e["node"]], atol=1e-12)     # metres, ROI frame
        assert np.linalg.norm(e["direction"]) == pytest.approx(1.0)
        assert 0.0 <= e["reduction"] <= e["reduction_with_force"] + 1e-9 <= 1.0 + 1e-9
        assert e["reduction"] == pytest.approx(0.5 * (e["reduction_forces"] + e["reduction_palpations"]))
    assert msg["objective"] > 0 and msg["candidates"] >= 1
    assert msg["palpation_queries"] % roi.dim == 0 and 0 < msg["palpation_queries"] <= palpations * roi.dim
    assert msg["objective_palpations"] > 0


def test_the_scanner_follows_the_ranking_and_the_service_answers_it(h):
    loop = Loop(h, scanner={"probe_policy": "suggested", "observe_force": True},
                estimator={"suggest": True, "fit_quality": "quick", "suggest_top": 4, "suggest_palpations": PALPATIONS})
    refused = loop.suggest()
    assert not refused.success and "no estimate yet" in refused.message

    first = loop.scan()                                              # no ranking yet: the grid
    assert "grid (no suggestion yet)" in first
    assert site(first, loop.estimator.roi)[2] == "grid (no suggestion yet)"       # as the demo reads it
    loop.estimated()
    msg = loop.ranking_of_last_scan()
    roi = loop.estimator.roi
    check_ranking(msg, roi, 4, PALPATIONS)
    assert msg["palpation_queries"] == PALPATIONS * roi.dim
    assert msg["trigger"] == "fit" and msg["n_observations"] == 1
    answer = loop.suggest()                                          # the newest ranking, as published
    assert answer.success and json.loads(answer.message) == msg

    for k in (2, 3):                                                 # each scan follows the ranking of the last
        assert h.spin_until(lambda: loop.scanner.follower.newest is not None
                            and list(loop.scanner.follower.newest.stamp) == msg["stamp"])
        text = loop.scan()
        best = msg["ranking"][0]
        assert f"suggested: ROI node {best['node']}" in text
        node, direction, policy = site(text, roi)
        assert (node, policy) == (best["node"], "suggested")
        np.testing.assert_allclose(direction, best["direction"], atol=1e-6)
        obs = observation_from_cloud(loop.observed[-1], roi, cKDTree(roi.mesh.points), "roi", 1e-6)
        assert list(obs.manipulated) == [best["node"]]                                      # the suggested node
        np.testing.assert_allclose(obs.u[best["node"]], P2D["palpation_magnitude"] * np.asarray(best["direction"]),
                                   atol=1e-12)
        assert obs.force is not None and np.isfinite(obs.force).all()                      # observe_force
        # the ranking just used is older than this scan: it is never used again
        s, why = loop.scanner.follower.choose(loop.scanner.last_stamp)
        assert s is None or list(s.stamp) == stamp_of(loop.observed[-1])
        assert s is not None or "older than the last scan" in why
        loop.estimated()
        msg = loop.ranking_of_last_scan()
        assert msg["n_observations"] == k
    assert loop.scanner.n_grid == 1 and loop.scanner.n_scans == 3
    assert loop.estimator.n_rejected == 0


def test_without_suggest_a_request_ranks_and_a_reset_empties_the_topic(h):
    loop = Loop(h, estimator={"fit_quality": "quick"})
    assert "grid" in loop.scan() and loop.scanner.follower is None          # probe_policy grid: no subscription
    loop.estimated()
    asked = loop.suggest()
    assert not asked.success and "computing" in asked.message and not loop.ranked
    msg = loop.ranking_of_last_scan()
    assert msg["trigger"] == "request"
    check_ranking(msg, loop.estimator.roi, 20)
    assert h.spin_until(lambda: loop.suggest().success)
    assert json.loads(loop.suggest().message)["stamp"] == stamp_of(loop.observed[-1])

    reset = loop.node.create_client(Trigger, "compliance_estimator/reset")
    assert h.call(reset, Trigger.Request()).success
    assert h.spin_until(lambda: loop.ranked[-1]["ranking"] == [] and loop.ranked[-1]["stamp"] is None, 30)
    refused = loop.suggest()
    assert not refused.success and "no estimate" in refused.message


def test_bad_parameters_are_refused_at_start_up_naming_them(h):
    roi = scene_from_config({k[len("scene."):]: v for k, v in TINY.items() if k.startswith("scene.")}).roi
    iface = int(roi.interface[0])
    cases = [
        ({"suggest": True, "fit_quality": "off"}, r"'suggest' true needs fit_quality 'quick' or 'full'"),
        ({"suggest": True, "estimator": "equation_error", "model": "diag"}, r"'suggest' true needs model 'padding'"),
        ({"suggest": "maybe"}, r"parameter 'suggest' rejected: .*'maybe'"),
        ({"suggest_targets": [0, 10 ** 6]}, r"'suggest_targets' entry 1 \(value 1000000\) is not a node of the "
                                            r"ROI's 27 nodes"),
        ({"suggest_candidates": [-1]}, r"'suggest_candidates' entry 0 \(value -1\) is not a node"),
        ({"suggest_candidates": [iface]}, rf"'suggest_candidates' entry 0 \(value {iface}\) is on the interface"),
        ({"suggest_max_candidates": 0}, r"'suggest_max_candidates'"),
        ({"suggest_palpations": -1}, r"'suggest_palpations'"),
    ]
    for extra, match in cases:
        with pytest.raises(ParameterError, match=match):
            ComplianceEstimator(context=h.context, parameter_overrides=overrides(TINY, persist=False, **extra))
    with pytest.raises(ParameterError, match=r"'probe_policy' must be one of \['grid', 'suggested'\], got 'next'"):
        PhantomScanner(context=h.context, parameter_overrides=overrides(TINY, probe_policy="next"))


def ranking_text(stamp, frame="roi", point=(0.05, 0.16), direction=(0.0, -1.0)) -> str:
    entry = {"node": 7, "point": list(point), "direction": list(direction), "reduction": 0.5,
             "reduction_with_force": 0.6, "force_helps": True}
    return json.dumps({"stamp": stamp, "frame_id": frame, "objective": 0.01, "ranking": [entry] if stamp else []})


def test_the_follower_uses_a_ranking_while_it_is_as_new_as_the_last_scan_and_refuses_bad_ones():
    f = SuggestionFollower(2, "roi", LOG)
    s, why = f.choose(None)
    assert s is None and why == "no suggestion yet"
    f.receive(String(data=ranking_text([5, 0])))
    assert f.choose(None)[0].node == 7 and f.choose((4, 999))[0] is not None
    assert f.choose((5, 0))[0] is not None                     # the estimate holds the last scan
    s, why = f.choose((5, 1))                                   # the last scan came after it: stale
    assert s is None and "older than the last scan" in why
    for bad in ("not json", ranking_text([6, 0], frame="other"), ranking_text([6, 0], point=(0.05,)),
                ranking_text([6, 0], direction=(0.0, 0.0)), json.dumps({"frame_id": "roi"})):
        f.receive(String(data=bad))
    assert f.n_refused == 5 and f.newest.stamp == (5, 0)        # the previous ranking stays
    f.receive(String(data=ranking_text(None)))                  # a reset: no ranking
    s, why = f.choose(None)
    assert s is None and "no ranking" in why
    f.receive(String(data=ranking_text([6, 0], direction=(0.0, -2.0))))
    np.testing.assert_allclose(f.choose((6, 0))[0].direction, [0.0, -1.0])


class _Estimator:
    n_observations = 1


def test_an_estimate_without_covariance_is_refused_with_the_reason_and_a_request_is_queued_once():
    comp = CoupledCompliance(np.array([0]), np.eye(2), 2)
    queued, published = [], []
    latest = [(comp, [3, 4])]
    sug = Suggester(SuggestConfig(False, None, None, 8, 20), _Estimator(), published.append, LOG,
                    lambda: latest[0], lambda: True, queued.append, "roi")
    ok, text = sug.answer()
    assert not ok and "computing" in text and queued == [("suggest",)]
    sug.wrap(lambda items: None)(queued)                        # the worker: no covariance on this estimate
    ok, text = sug.answer()
    assert not ok and "no parameter covariance" in text and len(queued) == 1 and published == []
    latest[0] = None                                            # a reset: no estimate
    assert sug.answer() == (False, "no estimate yet: nothing to rank from (scan first)")
    off = Suggester(SuggestConfig(False, None, None, 8, 20), _Estimator(), published.append, LOG,
                    lambda: (comp, [3, 4]), lambda: True, queued.append, "roi", padding=False)
    ok, text = off.answer()
    assert not ok and "not 'padding'" in text
