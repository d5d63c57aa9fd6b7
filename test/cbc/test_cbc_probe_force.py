"""Force-sensed observations: the probe's reaction force in the ground truth, the ROI model's prediction of it,
the output-error fit that uses it, and the checks that keep bad forces out.

Observations come from the full model of the small 3D box scenes (``test_cbc_helpers.scene``) through the
experiments' ground truth (``ExperimentScene.palpate(..., reactions=True)``), against the exact condensed
compliance (``core.cbc.condensation``).
"""
from __future__ import annotations

import json
from functools import lru_cache

import numpy as np
import pytest

from cbc_ros.core.cbc import registry
from cbc_ros.core.cbc.condensation import exact_compliance_matrix
from cbc_ros.core.cbc.probe_force import force_factor, force_misfit
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.linalg.solve import node_dofs
from cbc_ros.core.observations.layout import ObservationError, check_observation
from cbc_ros.core.observations.plausible import force_ceiling, sigma_f_floor
from cbc_ros.experiments.scenes import ExperimentScene
from test_cbc_helpers import rel_err, scene

D0 = 1e-3


@lru_cache(maxsize=None)
def setting(where: str):
    """The scene, its exact solver, 12 noise-free palpations ``(u, [probe], force)`` at three skin nodes and
    the skin nodes no palpation touched."""
    sc = scene(3, where)
    roi = sc.roi
    exp = ExperimentScene("box", sc, {}, roi.classes["surface"], D0)
    rng = np.random.default_rng(11)
    skin = roi.classes["surface"]
    probes = skin[rng.choice(skin.size, 3, replace=False)]
    D = rng.standard_normal((4, 3))
    D *= D0 / np.linalg.norm(D, axis=1)[:, None]
    obs = []
    for p in probes:
        U, F = exp.palpate([p], D[:, None, :], reactions=True)
        obs += [(u, np.array([p]), f) for u, f in zip(U, F)]
    return sc, exp, RoiSolver(roi, exact_compliance_matrix(sc)), obs, np.setdiff1d(skin, probes)


def fitted(name, roi, obs, with_force=True, **kwargs):
    """Estimator ``name`` fed ``obs``, with their probe forces unless ``with_force`` is false."""
    est = registry.make_estimator(name, roi, **kwargs)
    for u, m, f in obs:
        est.update(u, m, force=f if with_force else None)
    return est


@pytest.mark.parametrize("where", ["top", "bottom"])
def test_the_ground_truth_reaction_is_the_probe_force_and_the_exact_model_predicts_it(where):
    sc, exp, exact, obs, _ = setting(where)
    for u, m, f in obs:
        g = u[m]
        assert float(np.sum(f * g)) > 0                              # the probe pushes: it does positive work
        full = np.zeros((sc.full.n_nodes, 3))
        full[sc.sub.node_map] = u                                    # ROI part; the rest from the full solve
        u_full, _ = exp.full_solver.solve(extra_dofs=node_dofs(sc.sub.node_map[m], 3), extra_values=g.ravel())
        K_u = (sc.K_full @ u_full).reshape(-1, 3)
        np.testing.assert_allclose(f, K_u[sc.sub.node_map[m]], rtol=0, atol=1e-12 * np.abs(f).max())
        u_roi = exact.solve(nodes=m, values=g)                        # the ROI solve with the exact C
        assert rel_err(u_roi, u) < 1e-10
        assert rel_err(exact.reactions(u_roi)[m], f) < 1e-10
    u2, f2 = exp.palpate(obs[0][1], 2 * obs[0][0][obs[0][1]][None], reactions=True)
    np.testing.assert_allclose(f2[0], 2 * obs[0][2], rtol=1e-12)     # linear in the probe displacement
    np.testing.assert_array_equal(exp.palpate(obs[0][1], obs[0][0][obs[0][1]][None])[0], u2[0] / 2)


@pytest.mark.parametrize("where", ["top", "bottom"])
def test_the_exact_compliance_leaves_no_force_residual_and_the_streamed_misfit_is_the_sum(where):
    sc, _, _, obs, _ = setting(where)
    roi = sc.roi
    est = fitted("oe_block", roi, obs)
    ff = est.stats.norm_f()
    assert ff > 0 and force_misfit(est.stats, exact_compliance_matrix(sc)) <= 1e-12 * ff
    springs = 0.3 * float(np.median(roi.K.diagonal())) * np.eye(3)    # another compliance: a misfit, streamed ...
    from cbc_ros.core.cbc.compliance import Compliance
    C = Compliance(roi.interface, np.broadcast_to(springs, (roi.interface.size, 3, 3)).copy(), "block").matrix(
        roi.mesh.n_nodes)
    solver = RoiSolver(roi, C)
    direct = sum(float(np.sum((f - solver.reactions(solver.solve(nodes=m, values=u[m]))[m]) ** 2))
                 for u, m, f in obs)                                  # ... equal to the sum over observations
    assert direct > 1e-6 * ff
    assert abs(force_misfit(est.stats, C) - direct) <= 1e-9 * direct


@pytest.mark.parametrize("model", ["diag", "block"])
def test_the_force_term_gradient_matches_finite_differences(model):
    sc, _, _, obs, _ = setting("bottom")
    roi = sc.roi
    est = fitted(f"oe_{model}", roi, obs, force_weight=3.0)
    est.estimate()                                                    # sets up the objective's pieces
    rng = np.random.default_rng(1)
    x = est._x0 * rng.uniform(0.5, 1.5, est._x0.size)
    lam = est._lam_f

    def force_part(y):                       # the objective with the force term minus the one without
        est._lam_f = lam
        loss, grad = est._loss(y)
        est._lam_f = 0.0
        loss0, grad0 = est._loss(y)
        est._lam_f = lam
        return loss - loss0, grad - grad0

    value, grad = force_part(x)
    assert lam > 0 and value > 1e-3 * est._loss(x)[0]               # a real part of the objective
    for _ in range(3):
        v = rng.standard_normal(x.size)
        h = 1e-6 * np.linalg.norm(x) / np.linalg.norm(v)
        fd = (force_part(x + h * v)[0] - force_part(x - h * v)[0]) / (2 * h)
        assert abs(fd - grad @ v) <= 1e-5 * np.linalg.norm(grad) * np.linalg.norm(v)


def force_query_error(roi, exact, C, nodes) -> float:
    """Mean over unit forces at ``nodes`` of the mean nodal error of the field, relative to its largest
    displacement, against the exact compliance."""
    solver = RoiSolver(roi, C)
    errs = []
    for node in nodes:
        F = np.zeros((3, roi.mesh.n_nodes, 3))
        F[:, node] = np.eye(3)
        truth, u = exact.solve(forces=F), solver.solve(forces=F)
        errs += (np.linalg.norm(u - truth, axis=2).mean(axis=1) / np.linalg.norm(truth, axis=2).max(axis=1)).tolist()
    return float(np.mean(errs))


@pytest.mark.parametrize("where", ["top", "bottom"])
def test_forces_make_oe_block_predict_force_queries_at_least_as_well(where):
    sc, _, exact, obs, unprobed = setting(where)
    roi = sc.roi
    errors = {}
    for with_force in (False, True):
        comp = fitted("oe_block", roi, obs, with_force).estimate()
        assert (comp.meta["force_observations"] > 0) == with_force
        errors[with_force] = force_query_error(roi, exact, comp, unprobed)
    assert errors[True] <= errors[False]


def test_force_factor_is_chi2_with_both_sigmas_else_each_term_normalised():
    sc, _, _, obs, _ = setting("top")
    roi = sc.roi
    n = roi.mesh.n_nodes
    plain = fitted("oe_block", roi, obs)
    assert force_factor(plain.stats) == pytest.approx(plain.stats.norm() / plain.stats.norm_f(), rel=1e-14)
    assert force_factor(plain.stats, 2.5) == pytest.approx(2.5 * force_factor(plain.stats), rel=1e-14)
    assert force_factor(fitted("oe_block", roi, obs, False).stats) == 0.0
    both = registry.make_estimator("oe_block", roi)
    half = registry.make_estimator("oe_block", roi)
    for k, (u, m, f) in enumerate(obs):
        both.update(u, m, sigma=np.full(n, 1e-5), force=f, sigma_f=0.01)
        half.update(u, m, sigma=np.full(n, 1e-5), force=f, sigma_f=0.01 if k else None)
    assert force_factor(both.stats, 2.0) == 2.0
    assert force_factor(half.stats) == pytest.approx(half.stats.norm() / half.stats.norm_f(), rel=1e-14)
    with pytest.raises(ValueError, match="force_weight must be a finite number >= 0, got -1"):
        force_factor(plain.stats, -1)
    with pytest.raises(ValueError, match="force_weight"):
        registry.make_estimator("oe_diag", roi, force_weight=float("nan"))


def test_the_equation_error_estimator_ignores_forces_and_padding_keeps_them():
    sc, _, _, obs, _ = setting("top")
    roi = sc.roi
    a, b = (fitted("paper_block", roi, obs, w) for w in (True, False))
    np.testing.assert_array_equal(a.estimate().blocks, b.estimate().blocks)
    pad = fitted("oe_padding", roi, obs)
    again = registry.make_estimator("oe_padding", roi)
    again.load_state(json.loads(json.dumps(pad.state())))
    for est in (pad, again):
        groups = list(est._stats.groups.values())
        assert sum(g.nf for g in groups) == len(obs)
        GF = sum(g.GF for g in groups)
        assert np.allclose(GF, sum(np.outer(u[m].ravel(), u[m].ravel()) for u, m, _ in obs), rtol=1e-12, atol=0)


def bad_forces(roi, p):
    f = np.full((1, 3), 0.1)
    return {
        "force must have shape (1, 3)": dict(force=np.zeros((2, 3))),
        f"force at manipulated node {p} is not finite": dict(force=np.array([[0.1, np.nan, 0.0]])),
        f"force at manipulated node {p} is": dict(force=np.full((1, 3), force_ceiling(roi))),
        "sigma_f must be a positive finite number of newtons, got 0.0": dict(force=f, sigma_f=0.0),
        "sigma_f must be a positive finite number of newtons, got -1.0": dict(force=f, sigma_f=-1.0),
        "below the plausible floor": dict(force=f, sigma_f=0.5 * sigma_f_floor(roi)),
        "sigma_f must be one number": dict(force=f, sigma_f=[0.1, 0.2]),
        "sigma_f 0.1 is given without a force": dict(sigma_f=0.1),
    }


@pytest.mark.parametrize("name", sorted(registry.ESTIMATORS))
def test_a_rejected_force_observation_leaves_the_estimator_unchanged(name):
    sc, _, _, obs, _ = setting("top")
    roi = sc.roi
    est = fitted(name, roi, obs[:2])
    before = json.dumps(est.state())
    u, m, _ = obs[3]
    for words, kwargs in bad_forces(roi, int(m[0])).items():
        with pytest.raises(ObservationError) as err:
            est.update(u, m, **kwargs)
        assert words in str(err.value)
        assert json.dumps(est.state()) == before
    with pytest.raises(ObservationError, match=r"a force \(shape \(0, 3\)\) is given but no node is manipulated"):
        est.update(u, [], force=np.zeros((0, 3)))
    assert json.dumps(est.state()) == before


def test_check_observation_keeps_force_rows_with_their_nodes():
    roi = setting("top")[0].roi
    u = np.zeros((roi.mesh.n_nodes, 3))
    f = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    o = check_observation(roi, u, [9, 2], force=f, sigma_f=0.5)
    np.testing.assert_array_equal(o.manipulated, [2, 9])
    np.testing.assert_array_equal(o.force, f[::-1])
    assert o.sigma_f == 0.5 and isinstance(o.sigma_f, float)
    assert check_observation(roi, u, [2]).force is None


@pytest.mark.parametrize("h", [3.0, 0.0])
def test_force_sums_equal_weighted_batch_sums_and_survive_the_state(h):
    """GF, HF, ff, nf over the force-carrying observations (every other one without a force), each weighted by
    1/sigma_f^2 (1 without) and lambda^age, as built here from the observations; the state round-trips them,
    a state written before forces loads with none, and the byte bound holds them."""
    from cbc_ros.core.observations.stats import ObservationStats
    sc, _, _, obs, _ = setting("top")
    roi = sc.roi
    stats = ObservationStats(roi, h)
    sent = []
    for k, (u, m, f) in enumerate(obs):
        force, sigma_f = (f, (0.02 if k % 4 == 0 else None)) if k % 2 == 0 else (None, None)
        stats.add(check_observation(roi, u, m, force=force, sigma_f=sigma_f))
        sent.append((u, m, force, sigma_f))
    lam = 2.0 ** (-1.0 / h) if h else 1.0
    for probe, (group,) in stats.by_probe().items():
        GF = HF = ff = 0.0
        nf = nf_sigma = 0
        for age, (u, m, f, s) in enumerate(reversed(sent)):
            if tuple(m.tolist()) != probe or f is None:
                continue
            g, w = u[m].ravel(), lam ** age / (1.0 if s is None else s ** 2)
            GF, HF, ff = GF + w * np.outer(g, g), HF + w * np.outer(f.ravel(), g), ff + w * float(f.ravel() @ f.ravel())
            nf, nf_sigma = nf + 1, nf_sigma + (s is not None)
        np.testing.assert_allclose(group.GF, GF, rtol=1e-12, atol=0)
        np.testing.assert_allclose(group.HF, HF, rtol=1e-12, atol=0)
        assert group.ff == pytest.approx(ff, rel=1e-12) and (group.nf, group.nf_sigma) == (nf, nf_sigma)
        assert group.nbytes <= stats.group_bytes_bound(group.layout.k, group.manipulated.size)
    again = ObservationStats(roi, h)
    again.load_state(json.loads(json.dumps(stats.state())), stats.n_observations)
    for key, group in stats.groups.items():
        other = again.groups[key]
        np.testing.assert_array_equal(other.GF, group.GF)
        np.testing.assert_array_equal(other.HF, group.HF)
        assert (other.ff, other.nf, other.nf_sigma) == (group.ff, group.nf, group.nf_sigma)
    old = [{k: v for k, v in e.items() if k not in ("GF", "HF", "ff", "nf", "nf_sigma")} for e in stats.state()]
    again.load_state(old, stats.n_observations)
    assert all(g.nf == 0 and g.ff == 0 and not g.GF.any() and not g.HF.any() for g in again.groups.values())
    bad = stats.state()
    bad[0]["HF"] = [[1.0]]
    with pytest.raises(ValueError, match="entry 0: bad or non-finite GF/HF"):
        again.load_state(bad, stats.n_observations)
    before = [(g.GF, g.HF, g.ff, g.nf) for g in stats.groups.values()]
    stats.discount(0.5)                                               # forgetting scales the force sums too
    for g, (GF, HF, ff, nf) in zip(stats.groups.values(), before):
        np.testing.assert_array_equal(g.GF, 0.5 * GF)
        np.testing.assert_array_equal(g.HF, 0.5 * HF)
        assert g.ff == 0.5 * ff and g.nf == nf


def test_the_change_detector_and_the_guard_pass_forces_through():
    from cbc_ros.core.cbc import guard
    from cbc_ros.core.cbc.change import ChangeDetector
    sc, _, _, obs, _ = setting("top")
    roi = sc.roi
    det = ChangeDetector(registry.make_estimator("oe_diag", roi), "warn")
    for u, m, f in obs[:4]:
        det.update(u, m, force=f, sigma_f=0.05)
    assert sum(g.nf_sigma for g in det.stats.groups.values()) == 4
    est = registry.make_estimator("oe_diag", roi)
    bad = (obs[5][0], obs[5][1], None, None, np.full((1, 3), np.nan), None)
    out = guard.apply(est, [(u, m, None, None, f, None) for u, m, f in obs[:3]] + [bad])
    assert out.accepted == [0, 1, 2] and [i for i, _ in out.dropped] == [3]
    assert "force at manipulated node" in out.dropped[0][1] and out.estimate.meta["force_observations"] == 3
