"""Streaming estimators: after N updates they hold exactly the batch fit of the same N observations.

The batch reference stacks the paper's per-node least-squares rows (eq. 6/7) of all N observations and
solves them with np.linalg.lstsq, independently of the estimator's sufficient statistics.  Order of
arrival, reset, and saving / restoring the state must not change the answer.
"""
import json

import numpy as np
import pytest

from cbc_ros.core.cbc.estimators import EquationErrorEstimator
from cbc_ros.core.cbc.output_error import OutputErrorEstimator
from cbc_ros.core.cbc.roi import RoiSolver
from test_cbc_helpers import (batch_min_norm, fitted, normal_equation_tol, palpations, rel_err, spring_roi,
                              stacked_system, top_nodes)


def stream(dim, model, noise=0.0):
    """Observations at several nodes, some on the interface, optionally with uniform noise."""
    roi, truth, solver, rng = spring_roi(dim, "bottom", model, seed=11)
    top = top_nodes(roi)
    obs = palpations(rng, solver, top[[0, 2, len(top) // 2, -1]], 2)
    if noise:
        obs = [(u + rng.uniform(-noise, noise, u.shape) * np.abs(u).max(), m) for u, m in obs]
    return roi, obs


def assert_matches_batch(roi, est, obs, model):
    ref, deficient = batch_min_norm(roi, obs, model)
    assert sorted(est.meta["rank_deficient_nodes"]) == sorted(deficient)
    for k, node in enumerate(roi.interface):
        A, _ = stacked_system(roi, obs, int(node), model)
        assert rel_err(est.blocks[k], ref[k]) <= normal_equation_tol(A), (len(obs), int(node))


@pytest.mark.parametrize("model", ["diag", "block"])
@pytest.mark.parametrize("dim", [2, 3])
def test_streaming_equals_batch_after_every_update(dim, model):
    roi, obs = stream(dim, model, noise=0.05)           # noisy: the fit is a genuine least-squares one
    est = EquationErrorEstimator(roi, model, psd=False)
    for n, (u, m) in enumerate(obs, start=1):
        est.update(u, m)
        if n in (1, 2, 3, len(obs)):
            fit = est.estimate()
            assert fit.meta["n_observations"] == n
            assert_matches_batch(roi, fit, obs[:n], model)


@pytest.mark.parametrize("psd", [False, True])
@pytest.mark.parametrize("model", ["diag", "block"])
def test_order_of_observations_does_not_matter(model, psd):
    roi, obs = stream(3, model, noise=0.05)
    a = fitted(EquationErrorEstimator(roi, model, psd=psd), obs)
    order = np.random.default_rng(0).permutation(len(obs))
    b = fitted(EquationErrorEstimator(roi, model, psd=psd), [obs[i] for i in order])
    assert rel_err(b.blocks, a.blocks) <= 1e-9
    assert a.meta == b.meta


def oe_order_pair(model, noise):
    roi, obs = stream(2, model, noise=noise)
    obs = obs[::2]                                      # 4 palpations at 4 nodes keep the fit quick
    a = fitted(OutputErrorEstimator(roi, model), obs)
    b = fitted(OutputErrorEstimator(roi, model), obs[::-1])
    probe = top_nodes(roi)[[1]]                         # a palpation that was never observed
    g = np.full((1, roi.dim), 1e-3)
    ua = RoiSolver(roi, a).solve(nodes=probe, values=g)
    ub = RoiSolver(roi, b).solve(nodes=probe, values=g)
    assert a.meta["n_observations"] == b.meta["n_observations"] == len(obs)
    return rel_err(ub, ua)


@pytest.mark.parametrize("model", ["diag", "block"])
def test_output_error_order_of_noise_free_observations_does_not_matter(model):
    assert oe_order_pair(model, 0.0) <= 1e-6


@pytest.mark.parametrize("model", ["diag", "block"])
def test_output_error_order_of_noisy_observations_does_not_matter(model):
    # the same statistics summed in another order: the same fit, up to the optimiser's tolerance
    assert oe_order_pair(model, 0.05) <= 1e-6


@pytest.mark.parametrize("cls", [EquationErrorEstimator, OutputErrorEstimator], ids=["ee", "oe"])
@pytest.mark.parametrize("model", ["diag", "block"])
def test_reset_returns_to_empty(cls, model):
    roi, obs = stream(2, model)
    fresh = cls(roi, model).estimate()
    assert not fresh.blocks.any() and fresh.meta["n_observations"] == 0
    est = cls(roi, model)
    fitted(est, obs)
    est.reset()
    empty = est.estimate()
    assert np.array_equal(empty.blocks, fresh.blocks) and empty.meta == fresh.meta
    # and it streams afresh: the same as a new estimator fed the same observations
    again = fitted(est, obs[:3])
    ref = fitted(cls(roi, model), obs[:3])
    assert np.array_equal(again.blocks, ref.blocks)
    assert again.meta["n_observations"] == 3


@pytest.mark.parametrize("model", ["diag", "block"])
def test_state_round_trips_exactly_through_json(model):
    roi, obs = stream(3, model, noise=0.05)
    est = EquationErrorEstimator(roi, model)
    fitted(est, obs[:4])
    state = json.loads(json.dumps(est.state()))
    other = EquationErrorEstimator(roi, model)
    other.load_state(state)
    a, b = est.estimate(), other.estimate()
    assert np.array_equal(a.blocks, b.blocks) and a.meta == b.meta
    # streaming continues from the restored state exactly as from the original
    assert np.array_equal(fitted(est, obs[4:]).blocks, fitted(other, obs[4:]).blocks)


def test_state_for_another_estimator_is_rejected_and_changes_nothing():
    roi, obs = stream(2, "block")
    est = EquationErrorEstimator(roi, "block")
    fitted(est, obs[:3])
    before = est.estimate()
    good = est.state()
    bad_cases = {
        "model": dict(good, model="diag"),
        "nodes": dict(good, nodes=good["nodes"][:-1]),
        "'M'": dict(good, M=np.asarray(good["M"])[:, :1].tolist()),
        "'Q'": dict(good, Q=np.full_like(np.asarray(good["Q"]), np.nan).tolist()),
        "n_observations": {k: v for k, v in good.items() if k != "n_observations"},
    }
    for word, state in bad_cases.items():
        with pytest.raises(ValueError) as err:
            est.load_state(state)
        assert word.strip("'") in str(err.value) or "another model" in str(err.value), word
        after = est.estimate()
        assert np.array_equal(after.blocks, before.blocks) and after.meta == before.meta


def test_output_error_state_round_trips():
    roi, obs = stream(2, "diag")
    est = OutputErrorEstimator(roi, "diag")
    for u, m in obs[:4]:
        est.update(u, m)
    other = OutputErrorEstimator(roi, "diag")
    other.load_state(json.loads(json.dumps(est.state())))
    assert np.array_equal(est.estimate().blocks, other.estimate().blocks)
