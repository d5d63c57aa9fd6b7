"""Smoke test of the speed/accuracy benchmark on a tiny phantom: structure and consistency, no timings."""
import json

import numpy as np
import pytest

from cbc_ros.bench import __main__ as bench
from cbc_ros.bench.tradeoff import (EQUAL_LATENCY, GROWTH, LATENCY_TIE, NEEDLE_TIP_DISPLACEMENT, TARGETS, cheapest,
                                    needle_queries, pareto, phantom_needle, run)
from cbc_ros.bench.tradeoff_report import write
from cbc_ros.core.cbc.registry import ESTIMATORS
from cbc_ros.experiments.scenes import phantom3d


@pytest.fixture(scope="module")
def tiny():
    return phantom3d(lengths=(0.06, 0.06, 0.08), divisions=(6, 6, 8), roi_box=((0.02, 0.02, 0.04), (0.04, 0.04, 0.08)))


@pytest.fixture(scope="module")
def result(tiny):
    return run([(tiny, *phantom_needle(tiny))], queries=25, log=lambda *a: None)[tiny.name]


def test_needle_is_scaled_to_the_tip_displacement(tiny):
    nd = needle_queries(tiny, *phantom_needle(tiny), count=5)
    assert np.linalg.norm(nd["load"].at_tip(nd["truth"])) == pytest.approx(NEEDLE_TIP_DISPLACEMENT, rel=1e-9)
    assert nd["scales"].shape == (5,) and all(np.abs(F).sum() > 0 for F in nd["pool"])


def test_every_model_is_present_and_exact_models_match_the_full_one(result, tiny):
    by = {r["model"]: r for r in result["rows"]}
    expected = {"full", "exact C", *(f"cbc {n}" for n in ESTIMATORS), *(f"conv {n}" for n in tiny.baselines),
                *(f"grown {s:g} fixed" for s in GROWTH)}
    assert expected <= set(by)
    # Exact condensation and an ROI grown to the whole mesh reproduce the full model (round-off only).
    assert by["exact C"]["err_all"] < 1e-8 and by[f"grown {GROWTH[-1]:g} fixed"]["err_all"] < 1e-8
    assert by["full"]["err_all"] < 1e-10
    kinds = [k for k in ("skin", "interior") if by["full"][f"err_{k}_force"] is not None]
    assert "interior" in kinds                        # (this ROI's probe surface is one node: no skin site)
    for kind in kinds:                                # force queries at unobserved sites: exact models, too
        assert by["exact C"][f"err_{kind}_force"] < 1e-8 and by["full"][f"err_{kind}_force"] < 1e-10
    # A conventional ROI is not exact.
    assert min(by[f"conv {n}"]["err_all"] for n in tiny.baselines) > 1e-3
    assert min(by[f"conv {n}"]["err_interior_force"] for n in tiny.baselines) > 1e-3
    grown = [by[f"grown {s:g} fixed"]["dofs"] for s in GROWTH]
    assert grown == sorted(grown) and grown[-1] == by["full"]["dofs"]


def test_costs_are_consistent(result):
    for r in result["rows"]:
        assert r["queries"] == 25
        assert 0 < r["query_median_s"] <= r["query_p99_s"]
        assert r["setup_s"] == pytest.approx(r["setup_assembly_s"] + r["setup_factorisation_s"] + r["setup_estimation_s"])
        assert r["factor_nnz"] >= r["dofs"] and r["factor_bytes"] > 0


def test_the_default_without_its_response_matrix_is_the_same_model(result, tiny):
    by = {r["model"]: r for r in result["rows"]}
    default = result["targets"]["default"]
    pre, sparse = by[f"cbc {default}"], by[f"cbc {default} sparse"]
    assert sparse["err_all"] == pytest.approx(pre["err_all"], rel=1e-9, abs=1e-12)
    assert sparse["response_bytes"] == 0 and by["full"]["response_bytes"] == 0
    assert pre["response_bytes"] == (tiny.roi.mesh.n_dofs) ** 2 * 8
    t = result["targets"]
    assert t["speedup_sparse"] == pytest.approx(by["full"]["query_median_s"] / sparse["query_median_s"])


def test_cheapest_and_pareto_are_consistent(result):
    rows = result["rows"]
    for t in TARGETS:
        c = cheapest(rows, t)
        assert c["model"] == result["cheapest"][f"{t:g}"] and c["err_all"] <= t
        ok = [r for r in rows if r["err_all"] <= t]
        fastest = min(r["query_median_s"] for r in ok)
        assert c["query_median_s"] <= LATENCY_TIE * fastest
        assert all(r["setup_s"] >= c["setup_s"] for r in ok if r["query_median_s"] <= LATENCY_TIE * fastest)
    front = pareto(rows)
    errs = [r["err_all"] for r in front]
    assert errs == sorted(errs, reverse=True) and len(set(errs)) == len(errs)
    for r in rows:            # nothing off the front dominates a front member
        assert not any(r["query_median_s"] < f["query_median_s"] and r["err_all"] < f["err_all"] for f in front)
    by = {r["model"]: r for r in rows}
    t = result["targets"]
    assert t["speedup"] == pytest.approx(by["full"]["query_median_s"] / by[f"cbc {t['default']}"]["query_median_s"])
    cbc = by[f"cbc {t['default']}"]
    # the conventional models as fast as the default (within EQUAL_LATENCY): on a loaded machine there may be none
    conv = [r for r in rows
            if r["kind"] in ("conv", "grown") and r["query_median_s"] <= EQUAL_LATENCY * cbc["query_median_s"]]
    if conv:
        best = min(conv, key=lambda r: r["err_all"])
        assert t["best_conventional"] == best["model"]
        assert t["error_ratio"] == pytest.approx(cbc["err_all"] / best["err_all"])
    else:
        assert t["best_conventional"] is None and np.isnan(t["error_ratio"]) and not t["error_ratio_met"]


def test_report_files(result, tiny, tmp_path):
    md = write({tiny.name: result}, tmp_path)
    assert (tmp_path / "tradeoff.png").stat().st_size > 1000
    assert json.loads((tmp_path / "tradeoff.json").read_text())[tiny.name]["pareto"] == result["pareto"]
    assert md == (tmp_path / "tradeoff.md").read_text()
    assert md.count("| cbc ") == len(ESTIMATORS) + 2 and "tradeoff.png" in md      # + the default: sparse, + probe force


def test_dispatcher_lists_tradeoff(capsys):
    assert bench.main(["--help"]) == 0
    assert "tradeoff" in capsys.readouterr().out


def test_scaling_benchmark_structure():
    from cbc_ros.bench.scaling import SOLVERS, _fit, report, run
    res = run(divisions=(2, 3), rtol=1e-10, step_limit=1e9, log=lambda *a: None)
    assert [r["dofs"] for r in res["sizes"]] == [3 * 3 ** 3, 3 * 4 ** 3]
    for r in res["sizes"]:
        assert r["free_dofs"] == r["dofs"] - 3 * (r["n"] + 1) ** 2          # bottom face held
        for s in SOLVERS:
            v = r["solvers"][s]
            assert v["residual"] < 1e-8 and v["setup_s"] >= 0 and v["query_s"] > 0 and v["memory_nnz"] >= r["free_dofs"]
    assert "cg jacobi" in report(res)
    skipped = run(divisions=(2, 3, 4), solvers=("cg jacobi",), step_limit=0.0, log=lambda *a: None)
    assert "skipped" in skipped["sizes"][2]["solvers"]["cg jacobi"]
    x = np.array([3e3, 1e4, 3e4, 1e5])
    assert _fit(x, 2e-7 * x ** 1.5) == pytest.approx(1.5)


def test_fresh_pairs_never_repeat_a_loaded_set():
    from cbc_ros.bench.tradeoff import fresh_pairs
    nodes = np.arange(10, 40)
    pairs = fresh_pairs(nodes, 300)
    assert pairs.shape == (300, 2) and np.isin(pairs, nodes).all()
    assert np.all(pairs[:, 0] != pairs[:, 1])
    assert len({tuple(sorted(p)) for p in pairs.tolist()}) == 300
    with pytest.raises(ValueError):
        fresh_pairs(nodes, 30 * 29 // 2 + 1)                  # more queries than distinct pairs
