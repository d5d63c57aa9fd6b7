"""``python -m cbc_ros.bench ros --scenario budget``: the rate search on a fake soak (no ROS), and a smoke run on a
27-node ROI with two tiny soaks per search: structure of the output, no timings."""
import json
from pathlib import Path

import pytest
import yaml

from cbc_ros.bench import __main__ as bench
from cbc_ros.bench.ros_budget import search

ROOT = Path(__file__).resolve().parents[2]
LIB = ROOT / "install" / "cbc_ros" / "lib" / "cbc_ros"

PARAMS = {"frame_id": "roi", "position_tolerance": 1.0e-6,
          "scene": {"box_lengths": [0.04, 0.04, 0.04], "box_divisions": [4, 4, 4],
                    "roi_box": [0.01, 0.01, 0.02, 0.03, 0.03, 0.04]},
          "palpation_points": [0.02, 0.02, 0.04], "palpation_grid": [2, 2], "palpation_magnitude": 1.0e-4}


def fake(limit):
    """A soak that loses nothing up to ``limit`` /s."""
    return lambda rate: {"ok": rate <= limit}


@pytest.mark.parametrize("start, limit", [(400.0, 1000.0), (400.0, 90.0), (100.0, 100.0)])
def test_the_search_brackets_the_limit_within_the_resolution(start, limit):
    res = search(fake(limit), start, steps=20, resolution=1.2)
    assert res["sustained_hz"] <= limit < res["first_failure_hz"] <= 1.2 * res["sustained_hz"] + 1e-9
    assert res["at_sustained"]["rate_hz"] == res["sustained_hz"]


def test_the_search_stops_after_its_steps_and_at_its_bounds():
    assert len(search(fake(1000.0), 400.0, steps=3, resolution=1.2)["steps"]) == 3
    nothing = search(fake(0.0), 40.0, steps=20, resolution=1.2, lo_bound=5.0)
    assert nothing["sustained_hz"] is None and nothing["at_sustained"] is None
    assert [h["rate_hz"] for h in nothing["steps"]] == [40.0, 20.0, 10.0, 5.0]
    everything = search(fake(1e9), 400.0, steps=20, resolution=1.2, hi_bound=1000.0)
    assert everything["sustained_hz"] == 1000.0 and everything["first_failure_hz"] is None


def test_a_search_whose_other_stream_always_loses_gives_up():
    res = search(lambda r: {"ok": False, "other": True}, 400.0, steps=20, resolution=1.2, hopeless=lambda h: h["other"])
    assert res["gave_up"] and len(res["steps"]) == 2 and res["sustained_hz"] is None
    res = search(lambda r: {"ok": r <= 100.0, "other": True}, 400.0, steps=20, resolution=1.2,
                 hopeless=lambda h: False)
    assert not res["gave_up"] and res["sustained_hz"] is not None


def test_a_failure_below_the_limit_lowers_the_answer_and_is_kept():
    res = search(lambda r: {"ok": r <= 1000.0 and r != 800.0}, 400.0, steps=20, resolution=1.2)
    assert res["first_failure_hz"] == 800.0 and 400.0 <= res["sustained_hz"] < 800.0
    assert [h["rate_hz"] for h in res["steps"]][:2] == [400.0, 800.0]


@pytest.mark.skipif(not (LIB / "deformation_server").exists(), reason="no colcon install space: run `make setup`")
def test_a_tiny_budget_run_reports_every_soak_and_stops_its_nodes(tmp_path):
    params = tmp_path / "tiny.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": PARAMS}}))
    code = bench.main(["ros", "--scenario", "budget", "--out", str(tmp_path), "--params-file", str(params),
                       "--searches", "server_contact", "combined_50", "--steps", "2", "--soak", "0.3",
                       "--settle", "0", "--start", "server_contact=50", "combined_50=50"])
    assert code == 0
    res = json.loads((tmp_path / "ros_budget.json").read_text())
    assert "DIR" in res["command"] and str(tmp_path) not in json.dumps(res)      # no absolute path
    assert set(res["searches"]) == {"server_contact", "combined_50"}
    for name, s in res["searches"].items():
        assert 1 <= len(s["steps"]) <= 2 and s["steps"][0]["rate_hz"] == 50.0
        for h in s["steps"]:
            q = h["query"]
            assert q["sent"] == round(0.3 * h["rate_hz"])
            assert q["answered"] + q["rejected"] + q["no_answer"] == q["sent"]
            assert q["lost"] == q["sent"] - q["answered"]
            assert q["server_delivered"] + q["server_queue_lost"] == q["sent"]
            assert h["ok"] == (q["ok"] and h.get("observations", {"ok": True})["ok"] and not h["bench_behind"])
            assert h["cpu_cores"]["server"] >= 0 and len(h["loadavg_start"]) == 3
        if s["sustained_hz"] is not None:
            assert s["at_sustained"]["ok"] and s["at_sustained"]["rate_hz"] == s["sustained_hz"]
    o = res["searches"]["combined_50"]["steps"][0]["observations"]
    assert o["sent"] == 15 and o["taken_in"] + o["lost"] == o["sent"] and "estimator" in \
        res["searches"]["combined_50"]["steps"][0]["cpu_cores"]
    assert "estimator" not in res["searches"]["server_contact"]["steps"][0]["cpu_cores"]   # the server alone
    assert res["exit_codes"] and all(c == 0 for c in res["exit_codes"].values()), res["exit_codes"]
    md = (tmp_path / "ros_budget.md").read_text()
    assert "server alone: contact_query" in md and "combined: force_query with 50 observations/s" in md
