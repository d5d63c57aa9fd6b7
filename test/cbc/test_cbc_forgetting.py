"""Forgetting and change detection (issue 23).

With a half-life h the streamed statistics equal the batch sums of the same observations weighted by
lambda^age (lambda = 2^(-1/h), age 0 for the newest), built here from the observations themselves; with
h = 0 they are bit-identical to an estimator made without the argument.  The change detector raises no
alarm on a stationary stream of its own model and raises one on the first observation of a changed body.
"""
import json

import numpy as np
import pytest

from cbc_ros.core.cbc.change import ChangeDetector
from cbc_ros.core.cbc.compliance import Compliance
from cbc_ros.core.cbc.estimators import EquationErrorEstimator
from cbc_ros.core.cbc.padding_fit import PaddingEstimator
from cbc_ros.core.cbc.registry import make_estimator
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.observations.layout import as_observation, informative_rows
from cbc_ros.core.observations.stats import ObservationStats, forget_factor
from test_cbc_helpers import palpations, spring_roi, top_nodes


def stream(dim=2, n=4):
    roi, truth, solver, rng = spring_roi(dim, "bottom", "block", seed=3)
    top = top_nodes(roi)
    obs = palpations(rng, solver, top[[0, len(top) // 2]], n)
    return roi, truth, [(u + rng.uniform(-0.05, 0.05, u.shape) * np.abs(u).max(), m) for u, m in obs], rng


def test_forget_factor_and_its_errors():
    assert forget_factor(0) == 1.0
    assert forget_factor(10.0) == pytest.approx(0.5 ** 0.1)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="forget_half_life"):
            forget_factor(bad)


@pytest.mark.parametrize("h", [3.0, 0.0])
def test_stats_equal_weighted_batch_sums(h):
    roi, _, obs, _ = stream()
    stats = ObservationStats(roi, h)
    for u, m in obs:
        stats.add(as_observation(roi, u, m))
    lam = 2.0 ** (-1.0 / h) if h else 1.0
    for probe, (group,) in stats.by_probe().items():
        G = H = yy = 0.0
        for age, (u, m) in enumerate(reversed(obs)):
            if tuple(m.tolist()) != probe:
                continue
            o = as_observation(roi, u, m)
            y, g = o.u[informative_rows(roi, o)].ravel(), o.g.ravel()
            w = lam ** age
            G, H, yy = G + w * np.outer(g, g), H + w * np.outer(y, g), yy + w * float(y @ y)
        np.testing.assert_allclose(group.G, G, rtol=1e-12, atol=0)
        np.testing.assert_allclose(group.H, H, rtol=1e-12, atol=1e-30)
        assert group.yy == pytest.approx(yy, rel=1e-12)


def test_equation_error_forgetting_weights_and_state():
    roi, _, obs, _ = stream()
    h, est = 2.0, EquationErrorEstimator(roi, "block", forget_half_life=2.0)
    plain = [EquationErrorEstimator(roi, "block") for _ in obs]
    for (u, m), p in zip(obs, plain):
        est.update(u, m)
        p.update(u, m)
    lam = 2.0 ** (-1.0 / h)
    M = sum(lam ** age * p.M for age, p in enumerate(reversed(plain)))
    np.testing.assert_allclose(est.M, M, rtol=1e-12)
    again = EquationErrorEstimator(roi, "block")
    again.load_state(json.loads(json.dumps(est.state())))
    assert again.forget_half_life == h and np.array_equal(again.M, est.M)


@pytest.mark.parametrize("name", ["oe_padding", "oe_diag", "paper_block"])
def test_half_life_zero_is_bit_identical(name):
    roi, _, obs, _ = stream()
    a, b = make_estimator(name, roi), make_estimator(name, roi, forget_half_life=0.0)
    for u, m in obs:
        a.update(u, m)
        b.update(u, m)
    sa, sb = a.state(), b.state()
    assert json.dumps(sa) == json.dumps(sb)
    np.testing.assert_array_equal(a.estimate().matrix(roi.mesh.n_nodes).toarray(),
                                  b.estimate().matrix(roi.mesh.n_nodes).toarray())


def test_padding_state_keeps_the_half_life():
    roi, _, obs, _ = stream()
    est = PaddingEstimator(roi, forget_half_life=5.0)
    for u, m in obs:
        est.update(u, m)
    other = PaddingEstimator(roi)
    other.load_state(json.loads(json.dumps(est.state())))
    assert other.forget_half_life == 5.0 and json.dumps(other.state()) == json.dumps(est.state())


def test_detector_quiet_when_stationary_and_drops_on_a_change():
    roi, truth, _, rng = stream()
    top = top_nodes(roi)
    soft = Compliance(truth.nodes, 0.01 * truth.blocks, truth.model)

    def observe(C, k):
        node = top[[0, len(top) // 2][k % 2]]
        g = rng.standard_normal(roi.dim)
        u = RoiSolver(roi, C).solve(nodes=[node], values=(1e-3 * g / np.linalg.norm(g))[None])
        return u + rng.uniform(-0.05, 0.05, u.shape) * np.abs(u).max(), [node]

    det = ChangeDetector(make_estimator("oe_block", roi), action="drop")
    for k in range(14):
        assert not det.update(*observe(truth, k))["change"]
        det.estimate()
    assert det.counts["checked"] > 0 and det.counts["changes"] == 0
    for k in range(14, 17):                    # the changed body: found within three observations
        decision = det.update(*observe(soft, k))
        if decision["change"]:
            break
        det.estimate()
    assert decision["change"] and decision["action"] == "drop" and decision["r"] > det.threshold
    assert det.estimator.n_observations == 1 and det.estimate().meta["change"]["dropped"] == 1


def test_detector_arguments_are_checked():
    roi, *_ = stream()
    for kwargs, field in (({"action": "forget"}, "change_action"), ({"threshold": 0.5}, "change_threshold"),
                          ({"factor": 1.5}, "change_factor")):
        with pytest.raises(ValueError, match=field):
            ChangeDetector(make_estimator("oe_diag", roi), **kwargs)


def test_detector_stands_in_for_its_estimator_and_round_trips():
    roi, _, obs, _ = stream()
    det = ChangeDetector(make_estimator("oe_diag", roi, forget_half_life=4.0), action="warn")
    for u, m in obs[:4]:
        det.update(u, m)
        det.estimate()
    assert det.n_observations == 4 and det.model == "diag" and det.forget_half_life == 4.0
    saved = json.loads(json.dumps(det.state()))
    assert saved["change"]["counts"] == det.counts and saved["forget_half_life"] == 4.0
    other = ChangeDetector(make_estimator("oe_diag", roi))
    other.load_state(saved)
    assert json.dumps(other.state()) == json.dumps(det.state())
    plain = make_estimator("oe_diag", roi)
    plain.load_state({k: v for k, v in saved.items() if k != "change"})     # a file without detection loads
    other.load_state(plain.state())
    assert other.counts == det.counts
