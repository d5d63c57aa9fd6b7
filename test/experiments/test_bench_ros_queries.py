"""Smoke test of ``python -m cbc_ros.bench ros --scenario queries`` on a 27-node ROI with tiny counts: structure,
no timings.  Runs the installed executables, as the benchmark does."""
import json
from pathlib import Path

import pytest
import yaml

from cbc_ros.bench import __main__ as bench

ROOT = Path(__file__).resolve().parents[2]
LIB = ROOT / "install" / "cbc_ros" / "lib" / "cbc_ros"

pytestmark = pytest.mark.skipif(not (LIB / "deformation_server").exists(),
                                reason="no colcon install space: run `make setup`")

PARAMS = {"frame_id": "roi", "position_tolerance": 1.0e-6,
          "scene": {"box_lengths": [0.04, 0.04, 0.04], "box_divisions": [4, 4, 4],
                    "roi_box": [0.01, 0.01, 0.02, 0.03, 0.03, 0.04]},
          "palpation_points": [0.02, 0.02, 0.04], "palpation_grid": [2, 2], "palpation_magnitude": 1.0e-4}


def test_both_executors_are_measured_and_every_answer_is_accounted_for(tmp_path):
    params = tmp_path / "tiny.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": PARAMS}}))
    code = bench.main(["ros", "--scenario", "queries", "--out", str(tmp_path), "--params-file", str(params),
                       "--queries", "10", "--warmup", "2", "--duration", "0.5", "--batch-queries", "3"])
    assert code == 0
    res = json.loads((tmp_path / "ros_queries.json").read_text())
    assert [r["executor"] for r in res["runs"]] == ["single", "events"]
    for r in res["runs"]:
        assert r["round_trip"]["server"]["n"] == 10 and r["round_trip"]["echo"]["n"] == 10
        s = r["sustained"]
        assert s["sent"] == 500 and s["received"] + s["lost"] == s["sent"] and s["rejected"] == 0
        assert s["server_delivered"] >= s["received"] and s["server_cpu_fraction"] > 0
        e = r["echo_sustained"]                       # the echo's own soak: the floor of a bare rclpy node
        assert e["sent"] == 500 and e["received"] + e["lost"] == e["sent"] and e["echo_cpu_fraction"] > 0
        assert e["echo_cpu_ms_per_message"] > 0
        assert r["batch"]["contact"]["n"] == 3 and r["batch"]["full"]["n"] == 3
        assert r["batch"]["contact"]["rejected"] == 0 and r["batch"]["full"]["rejected"] == 0
        assert r["exit_codes"] and all(c == 0 for c in r["exit_codes"].values()), r["exit_codes"]
