"""Estimator persistence (cbc_ros.ros.runtime.state, no rclpy.init): save, load, continue, refuse a mismatch."""
from __future__ import annotations

import json

import numpy as np
import pytest

from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
from cbc_ros.core.scene.config import scene_from_config
from cbc_ros.ros.runtime import state

SCENE = scene_from_config({"box_lengths": [0.04, 0.04, 0.04], "box_divisions": [4, 4, 4],
                           "roi_box": [0.01, 0.01, 0.02, 0.03, 0.03, 0.04]})


def palpations(k):
    """k full-model palpations at the top centre, as (ROI displacement, manipulated ROI nodes)."""
    solver = LinearSolver(SCENE.K_full, node_dofs(SCENE.fixed, 3))
    probe = int(np.linalg.norm(SCENE.full.points - [0.02, 0.02, 0.04], axis=1).argmin())
    out = []
    for v in np.eye(3)[:k] * 4.8e-4:
        u = solver.solve(extra_dofs=node_dofs([probe], 3), extra_values=v)[0].reshape(-1, 3)
        out.append((u[SCENE.sub.node_map], [int(SCENE.sub.full_to_sub[probe])]))
    return out


@pytest.mark.parametrize("kind, model", [("equation_error", "block"), ("output_error", "diag"),
                                         ("output_error", "padding")])
def test_saved_statistics_restore_exactly_and_the_stream_continues(tmp_path, kind, model):
    obs = palpations(3)
    a = state.make_estimator(kind, SCENE.roi, model, 0.0)
    for u, m in obs[:2]:
        a.update(u, m)
    path = tmp_path / "s.json"
    state.save(str(path), a.estimate(), a, (5, 7))
    b = state.make_estimator(kind, SCENE.roi, model, 0.0)
    comp = state.load(str(path), b)
    assert comp.meta["stamp"] == [5, 7] and b.n_observations == 2
    assert json.dumps(state.estimator_state(b), sort_keys=True) == json.dumps(state.estimator_state(a), sort_keys=True)
    if model == "padding":                          # the coupled matrix itself is kept, not only its blocks
        np.testing.assert_array_equal(comp.coupled, a.estimate().coupled)
        np.testing.assert_array_equal(comp.nodes, a.basis.nodes)
    for est in (a, b):
        est.update(*obs[2])
    assert json.dumps(state.estimator_state(b), sort_keys=True) == json.dumps(state.estimator_state(a), sort_keys=True)


def test_state_of_another_estimator_or_roi_is_refused(tmp_path):
    a = state.make_estimator("equation_error", SCENE.roi, "diag", 0.0)
    for u, m in palpations(1):
        a.update(u, m)
    path = tmp_path / "s.json"
    state.save(str(path), a.estimate(), a, (0, 0))
    other = state.make_estimator("output_error", SCENE.roi, "diag", 0.0)
    with pytest.raises(ValueError, match="'equation_error'"):
        state.load(str(path), other)
    assert other.n_observations == 0
    small = scene_from_config({"box_lengths": [0.04, 0.04, 0.04], "box_divisions": [4, 4, 4],
                               "roi_box": [0.0, 0.0, 0.02, 0.03, 0.03, 0.04]})
    with pytest.raises(ValueError, match="another interface node set"):
        state.load(str(path), state.make_estimator("equation_error", small.roi, "diag", 0.0))
    with pytest.raises(ValueError, match="estimator must be one of"):
        state.make_estimator("kalman", SCENE.roi, "diag", 0.0)
    with pytest.raises(ValueError, match="model 'padding' needs estimator 'output_error'"):
        state.make_estimator("equation_error", SCENE.roi, "padding", 0.0)


def test_padding_state_is_refused_by_a_node_wise_estimator_and_the_other_way_round(tmp_path):
    pad = state.make_estimator("output_error", SCENE.roi, "padding", 0.0)
    diag = state.make_estimator("output_error", SCENE.roi, "diag", 0.0)
    for est in (pad, diag):
        for u, m in palpations(1):
            est.update(u, m)
        state.save(str(tmp_path / f"{est.model}.json"), est.estimate(), est, (0, 0))
    for est, other in ((pad, "diag"), (diag, "coupled")):
        fresh = state.make_estimator("output_error", SCENE.roi, "padding" if est is pad else "diag", 0.0)
        with pytest.raises(ValueError, match=f"holds a '{other}' compliance; this estimator makes '{est.model}'"):
            state.load(str(tmp_path / f"{other}.json"), fresh)
        assert fresh.n_observations == 0
