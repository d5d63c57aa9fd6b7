"""The uncertainty experiment on a tiny configuration (the 2D phantom, 2 noise draws, 3 palpations): the
structure of its documents and their invariants, not its numbers (those: ``python -m cbc_ros.experiments
uncertainty``, docs/results/uncertainty.md)."""
import copy
import json

import numpy as np
import pytest

from cbc_ros.core.cbc.registry import DEFAULT
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.cbc.uncertainty import PredictiveStd
from cbc_ros.experiments import forces, probe_policy, scenes, uncertainty
from cbc_ros.experiments.evaluation import fed
from cbc_ros.experiments.__main__ import main

@pytest.fixture(scope="module")
def phantom2d():
    return scenes.phantom2d()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("uncertainty")
    assert main(["uncertainty", "--out", str(out), "--scenes", "2D", "--trials", "2", "--snrs", "20",
                 "--jobs", "1", "--part", "calibration"]) == 0
    return out


def test_calibration_documents(run):
    out = run
    for ext in ("md", "json", "png"):
        assert (out / f"uncertainty.{ext}").stat().st_size > 0
    text = (out / "uncertainty.md").read_text() + (out / "uncertainty.json").read_text()
    assert str(out) not in text                                   # no machine paths
    doc = json.loads((out / "uncertainty.json").read_text())
    k = np.asarray(doc["k_grid"])
    assert doc["snr_keys"] == ["noise-free", "SNR 20"]
    (res,) = doc["scenes"]
    assert res["scene"] == "2D" and set(res["settings"]) == set(uncertainty.SETTINGS)
    for setting, per in res["settings"].items():
        assert set(per) == {"noise-free", "SNR 20"}
        assert per["noise-free"]["draws"] == 1 and per["SNR 20"]["draws"] == 2
        for key, p in per.items():
            assert set(p["kinds"]) == set(uncertainty.KINDS)
            assert p["inflation"]["min"] >= 1.0 - 1e-9
            assert p["std_ms_per_answer"] > 0
            for kind, f in p["kinds"].items():
                w = np.asarray(f["within_k"])
                assert w.shape == k.shape and np.all((w >= 0) & (w <= 1))
                assert np.all(np.diff(w) >= 0)                     # monotone in k
                assert f["cover1"] == pytest.approx(w[np.isclose(k, 1)][0])
                assert 0 <= f["cover1"] <= f["cover2"] <= 1
                assert f["components"] > 0 and f["answers"] > 0
                assert f["rms_sigma"] > 0 and f["rms_error"] > 0    # noise-free too: the coverage is defined
                for s in ("spearman_answers", "spearman_nodes"):
                    assert f[s] is None or -1 <= f[s] <= 1
    assert "## SNR 20" in (out / "uncertainty.md").read_text()


def test_runs_split_by_snr_merge_into_the_whole(run, tmp_path):
    doc = json.loads((run / "uncertainty.json").read_text())
    parts = []
    for key in doc["snr_keys"]:
        part = copy.deepcopy(doc)
        part["snr_keys"] = [key]
        for res in part["scenes"]:
            res["settings"] = {s: {key: per[key]} for s, per in res["settings"].items()}
        parts.append(part)
        (tmp_path / f"{len(parts)}.json").write_text(json.dumps(part))
    assert uncertainty.merge(parts[::-1]) == doc                  # any order: the SNR groups sorted back
    out = tmp_path / "merged"
    out.mkdir()
    assert main(["uncertainty", "--out", str(out), "--merge", str(tmp_path / "1.json"), str(tmp_path / "2.json")]) == 0
    assert json.loads((out / "uncertainty.json").read_text()) == doc
    assert not (out / "timings.json").exists()                    # nothing timed, and no input paths written
    assert (out / "uncertainty.md").read_text() == (run / "uncertainty.md").read_text()


def test_policy_curves_without_suggest(phantom2d):
    """Grid and random, and the suggested loop with a stand-in for ``suggest`` (its first palpation is
    the grid's; every later one what the stand-in returns)."""
    calls = []

    def fake(exp, seq, seed, cand, dirs):
        calls.append(len(seq.obs))
        return int(cand[len(calls) % len(cand)]), dirs[-1], 0.0

    doc = probe_policy.policy(phantom2d, count=3, snrs=(None,), draws=1, random_draws=1, next_site=fake)
    assert calls == [1, 2]                                        # after 1 and 2 palpations
    for key, per in doc["results"].items():
        assert set(per) == set(probe_policy.POLICIES)
        grid, sug = per["grid"]["picks"][0], per["suggested"]["picks"][0]
        assert grid[0] == sug[0]
        sites = [n for n, *_ in forces.truth(phantom2d)["obs"]]
        assert [p[0] for p in grid] == sites[:3]                  # the scanner's k % n_probes
        held = set(doc["sites"][3:])
        assert not held & {p[0] for p in per["random"]["picks"][0]}
        for pol in probe_policy.POLICIES:
            for e in probe_policy.ERROR_KEYS:
                v = np.asarray(per[pol][e])
                assert v.shape == (3,) and np.all(np.isfinite(v)) and np.all(v > 0)
    pol = {"scenes": [doc], "checks": probe_policy.policy_checks({"scenes": [doc]})}
    assert len(pol["checks"]) == len(probe_policy.ERROR_KEYS)
    assert "## Targets" in probe_policy.policy_markdown(pol)


def test_suggested_policy_and_its_documents(phantom2d, tmp_path):
    doc = probe_policy.policy(phantom2d, count=2, snrs=(None,), policies=("grid", "suggested"))
    per = doc["results"]["noise-free"]
    (grid,), (sug,) = per["grid"]["picks"], per["suggested"]["picks"]
    assert sug[0] == grid[0]                                      # the first palpation is the grid's
    T = forces.truth(phantom2d)
    assert sug[1][0] in set(probe_policy.candidates(phantom2d, T).tolist())
    assert np.linalg.norm(sug[1][1]) == pytest.approx(1.0)
    assert per["suggested"]["suggest_s"] > 0 and per["suggested"]["fallback"] == [[]]
    assert all(np.isfinite(per["suggested"][k]).all() for k in probe_policy.ERROR_KEYS)
    pol = {"scenes": [doc], "checks": probe_policy.policy_checks({"scenes": [doc]})}
    probe_policy.policy_plot(pol, tmp_path / "policy.png")
    assert (tmp_path / "policy.png").stat().st_size > 0


def test_palpation_terms_bring_held_out_palpations_nearer_nominal(phantom2d):
    """Noise-free on the 2D phantom the folds find model error (gamma > 1): the estimate carries palpation
    terms, and with them the held-out palpations' 1-sigma coverage is nearer 68 % than under the inflated
    covariance alone (which the force answers keep)."""
    exp = phantom2d
    T = forces.truth(exp)
    est = fed(exp, DEFAULT, [(n, D, U) for n, D, U, _ in T["obs"]], None, None)
    comp = est.estimate()
    est.quality(comp)
    unc = comp.meta["uncertainty"]
    assert unc["lopo_inflation"] > 1.0
    s_a, b = unc["palpation"]
    assert 0 < s_a and 0 < b
    solver = RoiSolver(exp.roi, comp)
    pred = PredictiveStd.of(solver, est.basis, comp)
    plain = PredictiveStd(solver, pred.sens, np.asarray(unc["covariance"]), pred.P)
    cover = []
    for p in (pred, plain):
        inside, count = 0, 0
        for node, D, U in T["held"]:
            u = solver.solve(nodes=[node], values=D[:, None, :])
            s = p.std(u, held=[node])
            m = s > 0
            inside += int(np.sum(np.abs(u - U)[m] <= s[m]))
            count += int(m.sum())
        cover.append(inside / count)
    assert abs(cover[0] - 0.683) < abs(cover[1] - 0.683)
    assert 0.55 <= cover[0] <= 0.85


def test_ranking_ceiling_tells_repeatable_site_errors_from_the_draws_order():
    rng = np.random.default_rng(3)
    sites = np.linspace(1.0, 2.0, 12)
    repeatable = sites * (1.0 + 0.02 * rng.standard_normal((20, 12)))      # each site's error, a little noise
    drawn = np.abs(rng.standard_normal((40, 60)))          # every site alike: the order is chance (95 % below 0.47)
    assert uncertainty.ranking_ceiling(repeatable) > 0.95
    assert uncertainty.ranking_ceiling(drawn) < 0.5
    assert uncertainty.ranking_ceiling(repeatable[:3]) is None                # too few draws to split
    assert uncertainty.ranking_ceiling(repeatable[:, :2]) is None             # too few queries to rank


def test_target_scales_of_a_gaussian_a_wide_one_and_heavy_tails():
    k = uncertainty.K_GRID
    gauss = uncertainty.nominal(k)
    lo, hi = uncertainty.target_scales(gauss)
    assert lo < 1.0 < hi                                              # calibrated: sigma as it is
    assert lo == pytest.approx(0.84, abs=0.01) and hi == pytest.approx(1.163, abs=0.01)    # 60 % and 98 % bind
    lo2, hi2 = uncertainty.target_scales(uncertainty.nominal(k / 1.5))    # sigma 1.5 x too narrow
    assert lo2 == pytest.approx(1.5 * lo, rel=0.01) and hi2 == pytest.approx(1.5 * hi, rel=0.01)
    cauchy = 2.0 / np.pi * np.arctan(k)                               # no scale meets 1 and 2 sigma together
    assert uncertainty.target_scales(cauchy) is None


def test_policy_checks_pair_the_draws_at_the_worst_count():
    """The per-draw curves give the grid's spread over draws and the ratio of draw d of each policy."""
    grid = [[4.0, 2.0, 1.0], [4.0, 4.0, 1.0]]
    sug = [[4.0, 3.0, 1.0], [4.0, 4.0, 1.0]]

    def curves(per_draw):
        return {"palpation_pct": np.mean(per_draw, axis=0).tolist(), "per_draw": {"palpation_pct": per_draw}}
    doc = {"scenes": [{"scene": "toy", "count": 3, "results": {"SNR 20": {"grid": curves(grid),
                                                                         "suggested": curves(sug)}}}]}
    (c,) = probe_policy.policy_checks(doc)
    assert c["worst_at"] == 2 and c["worst_ratio"] == pytest.approx(7.0 / 6.0)
    assert c["paired_ratio"] == pytest.approx(0.5 * (1.5 + 1.0))
    assert c["paired_se"] == pytest.approx(np.std([1.5, 1.0], ddof=1) / np.sqrt(2))
    assert c["grid_spread"] == pytest.approx(np.std([2.0, 4.0], ddof=1) / 3.0)
    one = {"scenes": [{**doc["scenes"][0], "results": {"SNR 20": {"grid": curves(grid[:1]),
                                                                  "suggested": curves(sug[:1])}}}]}
    assert probe_policy.policy_checks(one)[0]["paired_ratio"] is None          # one draw: nothing to pair


def test_policy_checks_tell_a_miss_from_the_draws_noise():
    """With ten or more draws the ratio of mean errors gets a bootstrap interval: a suggested policy erring
    twice the grid in every draw is worse than the rule beyond the noise; one erring as much as the grid on
    average, the draws scattered, is not, though its point ratio may exceed 1.10."""
    rng = np.random.default_rng(3)
    grid = rng.uniform(1.0, 3.0, (12, 2))
    twice = np.column_stack([grid[:, 0], 2.0 * grid[:, 1]])
    scattered = grid * rng.choice([0.5, 1.5], grid.shape)

    def checks(sug):
        per = {p: {"palpation_pct": np.mean(v, axis=0).tolist(), "per_draw": {"palpation_pct": v.tolist()}}
               for p, v in (("grid", grid), ("suggested", sug))}
        return probe_policy.policy_checks({"scenes": [{"scene": "toy", "count": 2, "results": {"SNR 20": per}}]})[0]
    c = checks(twice)
    assert c["worse_beyond_noise"] == [2] and c["ratio_low"][1] == pytest.approx(2.0)
    assert c["ratio_low"][0] == pytest.approx(1.0) and c["ratio_high"][0] == pytest.approx(1.0)
    c = checks(scattered)
    assert c["worse_beyond_noise"] == [] and all(lo <= 1.0 <= hi for lo, hi in zip(c["ratio_low"], c["ratio_high"]))
    few = {p: {"palpation_pct": [1.0, 1.0], "per_draw": {"palpation_pct": [[1.0, 1.0]] * 9}}
           for p in ("grid", "suggested")}
    c = probe_policy.policy_checks({"scenes": [{"scene": "toy", "count": 2, "results": {"SNR 20": few}}]})[0]
    assert c["ratio_low"] is None and c["worse_beyond_noise"] is None        # nine draws: no interval


def test_policy_merge_takes_a_later_run_of_a_scene():
    """Runs split by scene merge into one document: a later run's scene replaces an earlier one's, in the shipped
    order, and the checks are those of the merged scenes."""
    def run(scene, err, draws):
        per = {p: {"palpation_pct": [err, err], "per_draw": {"palpation_pct": [[err, err]] * draws}, "draws": draws,
                   "unanswerable": [0, 0]}
               for p in ("grid", "suggested")}
        res = {"scene": scene, "count": 2, "results": {"SNR 20": per}}
        return {"count": 2, "draws": draws, "scenes": [res], "checks": probe_policy.policy_checks({"scenes": [res]})}
    a, b = run("stalk", 2.0, 3), run("2D", 1.0, 3)
    a["scenes"] += b["scenes"]
    merged = probe_policy.merge([a, run("stalk", 5.0, 12)])
    assert [r["scene"] for r in merged["scenes"]] == ["2D", "stalk"]
    assert merged["scenes"][1]["results"]["SNR 20"]["grid"]["draws"] == 12
    assert [c["grid_last"] for c in merged["checks"]] == [1.0, 5.0]
    assert merged["checks"][1]["ratio_low"] is not None and merged["checks"][0]["ratio_low"] is None
    assert "(noise draws: grid 12, suggested 12)" in probe_policy.policy_markdown(merged)
    assert merged["draws"] == {"2D": 3, "stalk": 12}
    again = probe_policy.merge([merged])                                   # a merged document merges again
    assert again["draws"] == merged["draws"] and again["checks"] == merged["checks"]
    replaced = probe_policy.merge([run("stalk", 2.0, 3), run("stalk", 5.0, 12)])   # every earlier scene replaced
    assert replaced["draws"] == 12


def test_policies_share_the_noise_so_their_common_first_palpation_errs_alike(phantom2d):
    def fake(exp, seq, seed, cand, dirs):
        return int(cand[0]), dirs[0], 0.0
    doc = probe_policy.policy(phantom2d, count=2, snrs=(20.0,), draws=2, random_draws=1,
                             policies=("grid", "suggested"), next_site=fake)
    per = doc["results"]["SNR 20"]
    for k in probe_policy.ERROR_KEYS:
        g, s = np.asarray(per["grid"]["per_draw"][k]), np.asarray(per["suggested"]["per_draw"][k])
        assert np.array_equal(g[:, 0], s[:, 0])                   # the grid's palpation, the same noise
        assert g[0, 0] != g[1, 0]                                  # two draws, two noises
