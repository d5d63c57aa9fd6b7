"""Smoke test of ``python -m cbc_ros.bench ros`` on a 27-node ROI with tiny counts: structure, no timings.

Runs the installed executables (as the benchmark does) with a parameter file of the tiny box scene.
"""
import json
import os
from pathlib import Path

import pytest
import yaml

from cbc_ros.bench import __main__ as bench

ROOT = Path(__file__).resolve().parents[2]
LIB = ROOT / "install" / "cbc_ros" / "lib" / "cbc_ros"

pytestmark = pytest.mark.skipif(not (LIB / "deformation_server").exists(),
                                reason="no colcon install space: run `make setup`")

# 40 mm cube at 10 mm, bottom fixed; ROI a 20 mm cube at the top centre (27 nodes).
PARAMS = {"frame_id": "roi", "position_tolerance": 1.0e-6,
          "scene": {"box_lengths": [0.04, 0.04, 0.04], "box_divisions": [4, 4, 4],
                    "roi_box": [0.01, 0.01, 0.02, 0.03, 0.03, 0.04]},
          "palpation_points": [0.02, 0.02, 0.04], "palpation_grid": [2, 2], "palpation_magnitude": 1.0e-4}


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench_ros")
    params = out / "tiny.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": PARAMS}}))
    code = bench.main(["ros", "--out", str(out), "--params-file", str(params), "--queries", "20", "--warmup", "5",
                       "--duration", "1", "--obs-seconds", "0.5", "--fits", "1",
                       "--combined-seconds", "1"])
    assert code == 0
    return json.loads((out / "ros.json").read_text())


def test_round_trip_has_both_sides_and_a_ratio(result):
    rt = result["round_trip"]
    for side in ("server", "echo"):
        assert rt[side]["n"] == 20
        assert rt[side]["median_ms"] <= rt[side]["p99_ms"] <= rt[side]["max_ms"]
    assert rt["rejected"] == 0
    assert rt["ratio_median"] == pytest.approx(rt["server"]["median_ms"] / rt["echo"]["median_ms"])
    assert rt["met"] == (rt["ratio_median"] <= rt["target_ratio"])


def test_sustained_load_counts_add_up(result):
    s = result["sustained"]
    assert s["sent"] > 0 and s["received"] + s["lost"] == s["sent"]
    assert s["latency"]["n"] == s["received"]
    assert s["vmrss_kib_start"] > 0 and s["vmrss_kib_end"] > 0
    assert s["met"] == (s["lost"] == 0 and s["out_of_order"] == 0 and s["rejected"] == 0)


def test_estimator_takes_every_observation_and_fits_the_last(result):
    e = result["estimator_ros"]
    assert e["sent"] == 50 and e["received"] == e["sent"] and e["rejected"] == 0
    assert e["last_observation_fitted"] and 1 <= e["compliance_messages"] <= e["sent"]
    assert result["estimator_core"]["update"]["n"] > 0 and result["estimator_core"]["estimate"]["n"] == 1
    # The server ended up serving the estimate of the last observation.
    assert result["server_model"]["stamp"] == [3, e["sent"] - 1]


def test_every_process_exited_on_sigint(result):
    assert result["exit_codes"] == {"deformation_server": 0, "compliance_estimator": 0, "echo": 0}
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"


def test_combined_load_accounts_for_every_message(result):
    c = result["combined"]
    for topic in ("observations", "force_query"):
        t = c[topic]
        assert t["sent"] > 0 and t["received"] + t["lost_counted"] + t["unaccounted"] == t["sent"]
        assert t["answered"] + t["rejected"] <= t["received"]
    q = c["force_query"]
    assert q["answered"] + q["rejected"] + q["no_answer"] == q["sent"]
