"""Smoke test of the query-path benchmark on a tiny phantom: structure and accuracy, no timings."""
import json

import pytest

from cbc_ros.bench import __main__ as bench
from cbc_ros.bench.queries import TARGET_OF, check_targets, exponents, needle_path, parse_args, run_size, write
from cbc_ros.core.cbc.registry import DEFAULT
from cbc_ros.experiments.scenes import phantom3d


@pytest.fixture(scope="module")
def tiny():
    return phantom3d(lengths=(0.09, 0.09, 0.08), divisions=(9, 9, 8), roi_box=((0.02, 0.02, 0.04), (0.07, 0.07, 0.08)))


@pytest.fixture(scope="module", params=["bottom", DEFAULT])
def row(tiny, request):
    args = parse_args(["--queries", "8", "--solves", "3", "--check", "2", "--model", request.param])
    return run_size(tiny, 10.0, args, log=lambda *a, **k: None)


def test_every_path_is_reported_and_equals_the_sparse_solve(row, tiny):
    assert set(TARGET_OF) <= set(row["paths"]) and "undeclared interior force (fallback)" in row["paths"]
    for name, p in row["paths"].items():
        assert 0 < p["median_s"] <= p["p99_s"] and p["n"] > 0, name
        assert p["max_rel_diff"] <= 1e-9 and p["max_rel_diff_float32"] <= 1e-6, name
    assert row["counts"]["solve"] > 0 and row["counts"]["columns"] > 0
    assert row["loadable_nodes"] == len(set(tiny.roi.classes["surface"]) | set(needle_path(tiny, 0.01)))
    assert row["float32"]["bytes"] < row["float64"]["bytes"] <= row["float64"]["peak_traced_bytes"]
    assert row["targets"] == {}                                       # no target at 10 mm


def test_targets_exponents_and_files(row, tmp_path, capsys):
    fake = dict(row, h_mm=5.0)
    t = check_targets(fake)
    assert set(t) == set(TARGET_OF) | {"columns build", "columns memory"}
    assert all(ok == (got <= want) for got, want, ok in t.values())
    rows = [dict(row, roi_dofs=row["roi_dofs"] * s) for s in (1, 2, 4)]
    assert set(exponents(rows)) >= {"columns build", "columns bytes"} and exponents(rows[:2]) == {}
    assert write(rows, "cmd", tmp_path) == 0
    data = json.loads((tmp_path / "queries.json").read_text())
    assert data["command"] == "cmd" and len(data["rows"]) == 3
    md = (tmp_path / "queries.md").read_text()
    assert md.count("| skin force 1 node |") == 1 and "Growth exponents" in md and md in capsys.readouterr().out


def test_dispatcher_lists_queries(capsys):
    assert bench.main(["--help"]) == 0
    assert "queries" in capsys.readouterr().out
