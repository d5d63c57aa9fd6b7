"""The body changes mid-stream (issue 23): the scanner's writable ``exterior_stiffness`` changes what it
observes, and the estimator with ``change_action: drop`` detects it, logs a WARN line, counts it in
``~/status`` and ``/diagnostics`` and starts again from the changed body's observations."""
from __future__ import annotations

import json

import pytest
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
from cbc_ros.ros.nodes.scanner_node import PhantomScanner
from cbc_ros.ros.runtime import diagnostics
from ros_harness import SMALL, Harness

PROBES = [0.02, 0.02, 0.06, 0.04, 0.03, 0.06]       # two probes on the ROI's top face


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def test_scanner_change_is_detected_dropped_and_reported(h, capfd):
    scanner = h.add(PhantomScanner, SMALL, palpation_points=PROBES, snr=20.0, seed=4)
    est = h.add(ComplianceEstimator, SMALL, estimator="output_error", model="diag", persist=False,
                change_action="drop", forget_half_life=0.0)
    tester = h.plain_node("tester")
    scan = tester.create_client(Trigger, "phantom_scanner/scan")
    status = tester.create_client(Trigger, "compliance_estimator/status")
    assert h.spin_until(lambda: scanner._obs.get_subscription_count() >= 1)

    def take(k):                                  # one scan at a time, each fitted before the next
        for _ in range(k):
            assert h.call(scan, Trigger.Request()).success
            assert h.spin_until(lambda: est.n_received >= scanner.n_scans and est.wait_idle(0.01), 30.0)

    take(7)
    before = dict(est.estimator.counts)
    assert before["changes"] == 0 and before["checked"] > 0              # stationary: no false alarm
    assert scanner.set_parameters([Parameter("exterior_stiffness", value=0.02)])[0].successful
    assert scanner.exterior_stiffness == 0.02
    take(3)
    counts = est.estimator.counts
    assert counts["changes"] >= 1 and counts["dropped"] == counts["changes"]
    assert est.estimator.n_observations <= 3                               # the old body's observations gone
    info = json.loads(h.call(status, Trigger.Request(), attempts=3).message)
    assert info["change"]["changes"] == counts["changes"] and info["change"]["action"] == "drop"
    _, _, _, values = diagnostics.estimator_status(est)
    assert values["change_detections"] == counts["changes"]
    assert "change of the body at observation" in capfd.readouterr().err
