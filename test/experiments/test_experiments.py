"""The experiments: small versions of Table I and Fig. 3 asserting the issue's orderings, and the
experiment machinery checked against physics (exact compliance reproduces the full model, the baselines
hold what they say, the pelvis needle load is as defined; directions and noise: test_scene_interactions).

Acceptance orderings (issue 4): noise-free, the paper's ``diag`` beats both conventional baselines in
every row of Table I(A); in (B) its needle-tip error is at most 0.6 x the better baseline's; the
default estimator beats every conventional baseline in every row, noisy rows included.
"""
import json

import numpy as np
import pytest

from cbc_ros.core.cbc.condensation import exact_compliance_matrix
from cbc_ros.core.cbc.registry import DEFAULT
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.scene.interactions import needle_load, segment_distance
from cbc_ros.experiments import coverage, scenes
from cbc_ros.experiments.__main__ import main
from cbc_ros.experiments.evaluation import fit, palpation_error, palpation_rows
from cbc_ros.experiments.fig3 import fig3
from cbc_ros.experiments.table1 import pelvis_table, phantom_table

SMALL = ["paper_diag", DEFAULT]                 # the estimators the acceptance criteria name


@pytest.fixture(scope="module")
def small3d():
    """The 3D phantom at a 20 mm grid (ROI 4 x 4 x 5 nodes), same geometry as the paper's."""
    return scenes.phantom3d(divisions=(7, 7, 8))


@pytest.fixture(scope="module")
def phantom3d():
    """The paper's 3D phantom (10 mm grid, 441 ROI nodes): the orderings are asserted at full size,
    because the coarse one is easier for the estimators (its ROI has 4 x 4 top nodes)."""
    return scenes.phantom3d()


@pytest.fixture(scope="module")
def phantom2d():
    return scenes.phantom2d()


@pytest.fixture(scope="module")
def pelvis():
    return scenes.pelvis()


# -- the machinery -----------------------------------------------------------------------------------
def test_exact_compliance_reproduces_the_full_model_in_every_row(small3d, phantom2d):
    """With the true C the ROI model is exact: validates probes, ground truth and the node maps."""
    for exp, obs, ev in ((small3d, (3, 3), (3, 3)), (phantom2d, (3,), (7,))):
        solver = RoiSolver(exp.roi, exact_compliance_matrix(exp.scene))
        for row, rd in palpation_rows(exp, obs, ev).items():
            assert palpation_error(solver, rd["eval"], exp.d0) < 1e-8, (exp.name, row)
            node, D, U = rd["eval"]
            assert np.allclose(U[:, node], D)                  # the probe moves as prescribed
            assert node in exp.probe_surface and node not in exp.roi.interface


def test_all_fix_baseline_holds_side_faces_in_their_normal_direction(small3d):
    kw = small3d.baselines["all fix"]
    rd = palpation_rows(small3d, (3, 3), (3, 3), ["diff1"])["diff1"]
    node, D, _ = rd["eval"]
    u = RoiSolver(small3d.roi, **kw).solve(nodes=[node], values=D[:, None, :])
    for nodes, normal in kw["normal"]:
        assert np.abs(u[:, nodes] @ normal).max() < 1e-14
        assert np.abs(u[:, nodes]).max() > 1e-6                # tangential motion is free
    assert np.abs(u[:, kw["fixed"][0]]).max() == 0.0


def test_pelvis_needle_load_is_unit_force_along_the_shaft_inversely_weighted(pelvis):
    entry, tip = (np.asarray(p) for p in pelvis.meta["needle_m"])
    free = np.setdiff1d(np.arange(pelvis.roi.mesh.n_nodes), pelvis.roi.fixed)
    load = needle_load(pelvis.roi.mesh, free, entry, tip, 8)
    assert load.nodes.size >= 8 and not np.isin(load.nodes, pelvis.roi.fixed).any()
    assert np.allclose(load.forces.sum(axis=0), [0.0, 0.0, 1.0])
    r = segment_distance(pelvis.roi.mesh.points[load.nodes], entry, tip)
    assert r.max() <= load.R * (1 + 1e-9)
    mag = np.linalg.norm(load.forces, axis=1)
    w = 1 / np.maximum(r, load.R / 4)
    assert np.allclose(mag / mag.sum(), w / w.sum())
    # tip interpolation reproduces a linear field exactly
    lin = pelvis.roi.mesh.points @ np.array([[1.0, 2.0, 3.0], [0.0, 1.0, 0.0], [0.5, 0.0, -1.0]])
    assert np.allclose(load.at_tip(lin), tip @ np.array([[1.0, 2.0, 3.0], [0.0, 1.0, 0.0], [0.5, 0.0, -1.0]]))


# -- small versions of the experiments (the paper's meshes, 2 noise draws) and the acceptance orderings --
def _assert_table_a(res, rows=None):
    for row, r in res["rows"].items():
        if rows is not None and row not in rows:
            continue
        best = min(r["baselines"].values())
        assert r["clean"]["paper_diag"] < best, (row, r["clean"]["paper_diag"], r["baselines"])
        assert r["clean"][DEFAULT] < best, (row, r["clean"][DEFAULT], r["baselines"])
        assert r["noisy"][DEFAULT]["mean"] < best, (row, r["noisy"][DEFAULT]["mean"], r["baselines"])


@pytest.fixture(scope="module")
def table3d(phantom3d):
    return phantom_table(phantom3d, SMALL, trials=2, seed=3)


def _assert_noise_target(res, ratio):
    """Issue 3's target: at SNR 20 on diff1, the default's error is at most ``ratio`` x ``bottom``'s."""
    r = res["rows"]["diff1"]
    assert r["noisy"][DEFAULT]["mean"] <= ratio * r["baselines"]["bottom"], (r["noisy"][DEFAULT], r["baselines"])


def test_table1a_2d_orderings(phantom2d):
    res = phantom_table(phantom2d, SMALL, trials=2, seed=3)
    _assert_table_a(res)
    _assert_noise_target(res, 0.5)


def test_table1a_3d_orderings(table3d):
    _assert_table_a(table3d)
    _assert_noise_target(table3d, 0.6)


def test_table1b_pelvis_orderings(pelvis):
    res = pelvis_table(pelvis, SMALL)
    m = res["methods"]
    assert res["d0_m"] >= 4.5e-3                                 # tip moves 4.5 mm; d0 is the largest
    best = {k: min(m["only bone"][k], m["all"][k]) for k in ("all_pct", "tip_pct")}
    assert m["paper_diag"]["tip_pct"] <= 0.6 * best["tip_pct"], (m["paper_diag"], best)
    for k in best:
        assert m[DEFAULT][k] < best[k], (k, m[DEFAULT], best)
    assert np.isclose(m["all"]["all_mm"], m["all"]["all_pct"] * res["d0_m"] * 10)


def test_fig3_more_observations_do_not_hurt_block_under_noise(phantom2d):
    """Averaging more noisy palpations of one node cannot make the block fit worse (same row)."""
    res = fig3(phantom2d, (2, 8), ["paper_block"], trials=3, seed=5, rows=("same",))
    mean = res["rows"]["same"]["noisy"]["paper_block"]["mean"]
    assert mean[1] < mean[0]


def test_cli_writes_tables_json_and_plots(tmp_path, capsys):
    assert main(["table1", "--scenes", "2D", "--trials", "1", "--estimators", "paper_diag",
                 "--jobs", "1", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "table1.json").read_text())
    assert set(doc["A"]["2D"]["rows"]) == {"same", "diff1", "diff2"}
    assert (tmp_path / "table1.png").stat().st_size > 1000
    out = capsys.readouterr().out
    assert "| 2D | diff1 |" in out and "(19.5)" in out          # paper's figure beside ours
    assert main(["table1", "--estimators", "nope", "--out", str(tmp_path)]) == 2


def test_coverage_full_layout_is_table1s_fit_and_partial_layouts_beat_the_baselines(phantom2d, tmp_path):
    """The coverage experiment's full layout is exactly Table I's fit; the default estimator fitted from the
    surface or 30 markers alone still beats every conventional baseline; the equation-error estimator
    refuses partial layouts (with the reason in the document); the CLI writes its three files."""
    cm = coverage.cases(phantom2d, None, None)
    c = cm["2D diff1"]
    rd = palpation_rows(phantom2d, (3,), (7,), ("diff1",))["diff1"]
    table1 = 100 * palpation_error(RoiSolver(phantom2d.roi, fit(phantom2d, DEFAULT, rd["obs"])), rd["eval"],
                                   phantom2d.d0)
    doc = coverage.coverage(cm, SMALL, ("full", "surface", "markers30"), trials=1)
    case = doc["cases"]["2D diff1"]
    assert abs(case["layouts"]["full"][DEFAULT]["clean"] - table1) <= 1e-9 * table1
    best = min(case["baselines"].values())
    for kind in ("surface", "markers30"):
        e = case["layouts"][kind][DEFAULT]
        assert max(e["clean"], e["noisy_mean"]) < best
        assert "every ROI node" in case["layouts"][kind]["paper_diag"]["refused"]
    assert 0 < case["fraction"]["surface"] < case["fraction"]["markers30"] < 1 == case["fraction"]["full"]
    assert main(["coverage", "--scenes", "2D", "--trials", "1", "--estimators", DEFAULT, "--layouts",
                 "full,markers10", "--jobs", "1", "--out", str(tmp_path)]) == 0
    assert {p.name for p in tmp_path.iterdir()} >= {"coverage.json", "coverage.md", "coverage.png"}


def test_ring_directions_go_round_the_up_axis_and_then_push():
    from cbc_ros.core.scene.interactions import ring_directions
    up = np.array([0.3, -0.2, 0.9])
    D = ring_directions(up, 3, 8)
    u = up / np.linalg.norm(up)
    assert D.shape == (9, 3) and np.allclose(np.linalg.norm(D, axis=1), 1.0)
    assert np.allclose(D[:8] @ u, 0.0, atol=1e-12) and np.allclose(D[8], -u)
    cos = D[:8] @ D[:8].T
    assert np.allclose(np.diag(cos, 1), np.cos(np.pi / 4)) and (cos - 2 * np.eye(8)).max() < 1 - 1e-9  # distinct
    D2 = ring_directions([0.0, 2.0], 2)
    assert np.allclose(D2, [[1.0, 0.0], [-1.0, 0.0], [0.0, -1.0]])
