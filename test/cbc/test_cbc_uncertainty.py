"""Predictive uncertainty (core.cbc.uncertainty, the covariance of core.cbc.fit_quality) and where to palpate
next (core.cbc.suggest).

Bodies are built in code at 10 mm: the slender column of test_cbc_series (its ROI on top) observed by noisy
palpations.  The derivatives are checked against central differences, the spread against its definitions
(zero where displacement is prescribed, larger under more noise, the same in any pose), the calibration rule
against a sample whose spread is known.
"""
import numpy as np
import pytest

from cbc_ros.core.cbc.condensation import exact_compliance_matrix
from cbc_ros.core.cbc.fit_quality import COVERAGE, inflation, palpation_model
from cbc_ros.core.cbc.padding import label_key
from cbc_ros.core.cbc.registry import make_estimator
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.cbc.series import rigid_basis, series_compliance, series_matrix
from cbc_ros.core.cbc.suggest import suggest
from cbc_ros.core.cbc.uncertainty import PredictiveStd, SeriesSensitivity, interface_rms
from cbc_ros.core.scene.interactions import add_noise, palpation_directions
from test_cbc_series import column, top_skin


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def fitted(scene, probes, snr, seed=0, d0=1e-3):
    """The default estimator fed 9 palpations per probe (noise U(-a, a), a = max |u| / snr), estimated and
    with its quality report (the covariance) made."""
    truth = RoiSolver(scene.roi, exact_compliance_matrix(scene))
    est = make_estimator("oe_padding", scene.roi)
    rng = np.random.default_rng(seed)
    D = d0 * palpation_directions(3, (3, 3))
    for node in probes:
        U = truth.solve(nodes=[node], values=D[:, None, :])
        for u in U:
            known = np.append(scene.roi.fixed, node)
            est.update(u if snr is None else add_noise(u, known, snr, rng), [node])
    comp = est.estimate()
    est.quality(comp)
    return est, comp


@pytest.fixture(scope="module")
def column_fit():
    sc = column((0.04, 0.04, 0.20), 0.05)
    probes = top_skin(sc.roi, [(1 / 3, 1 / 3), (2 / 3, 1 / 6), (1 / 6, 2 / 3)])
    return sc, probes, fitted(sc, probes, 20.0)


def test_sensitivity_matches_finite_differences():
    rng = np.random.default_rng(0)
    k, c = 3, 24
    mats = []
    for _ in range(k):
        A = rng.standard_normal((c, c))
        mats.append(A @ A.T / c + np.eye(c))
    mats = np.stack(mats)
    w = rng.uniform(1.0, 2.0, k)
    R = rigid_basis(rng.uniform(size=(c // 3, 3)), np.eye(c))
    G = rng.standard_normal((6, 6))
    Kb = G @ G.T + np.eye(6)
    Y = rng.standard_normal((c, 2))
    tril = np.tril_indices(6)
    for base in (False, True):
        sens = SeriesSensitivity(mats, w, R if base else None, Kb if base else None)
        D = sens.times(Y)
        q = np.concatenate([w, Kb[tril] if base else []])

        def C(q):
            Cp = np.tensordot(q[:k], mats, 1)
            if not base:
                return Cp
            K = np.zeros((6, 6))
            K[tril] = q[k:]
            K = K + np.tril(K, -1).T
            return series_matrix(Cp, R, K)[0]
        assert sens.size == q.size == len(D)
        for j in range(q.size):
            e = np.zeros(q.size)
            e[j] = 1e-6 * max(abs(q[j]), 1.0)
            num = (C(q + e) - C(q - e)) @ Y / (2 * e[j])
            assert np.abs(D[j] - num).max() <= 1e-6 * max(np.abs(num).max(), 1e-12 * np.abs(D).max())


def test_spread_is_the_linearised_answer_change(column_fit):
    """Moving the estimate's parameters along one covariance column moves a force answer and a palpation
    by the sensitivities PredictiveStd computes (central differences through series_compliance)."""
    sc, probes, (est, comp) = column_fit
    roi = sc.roi
    solver = RoiSolver(roi, comp)
    pred = PredictiveStd.of(solver, est.basis, comp)
    labels = est.basis.labels
    w = np.array([comp.meta["weights_Pa"][label_key(lb)] for lb in labels])
    Kb = np.asarray(comp.meta.get("series_base_N_per_m")) if "series_base_N_per_m" in comp.meta else None
    n, d = roi.mesh.n_nodes, 3
    F = np.zeros((1, n, d))
    F[0, probes[0], 2] = -1e-3
    site = top_skin(roi, [(0.5, 0.5)])[0]
    cases = [(solver.solve(forces=F), None, lambda s: s.solve(forces=F)),
             (solver.solve(nodes=[site], values=1e-3 * np.array([[[0.0, 0.3, -1.0]]])), [site],
              lambda s: s.solve(nodes=[site], values=1e-3 * np.array([[[0.0, 0.3, -1.0]]])))]
    tril = np.tril_indices(6)
    S = pred.sensitivities(cases[0][0])
    j = int(np.argmax(np.abs(S).reshape(len(S), -1).max(axis=1)))           # the column that moves the answer most
    col = pred.L[:, j]
    h = 1e-2

    def answer(t, solve):
        ww = w + t * col[:len(w)]
        K = None
        if Kb is not None:
            K = Kb.copy()
            K[tril] += t * col[len(w):]
            K[tril[1], tril[0]] = K[tril]
        c = series_compliance(est.basis, roi.mesh.points, ww, K, d, {}, est._frame)
        return solve(RoiSolver(roi, c))
    for U, held, solve in cases:
        dU = pred.sensitivities(U, held)[j]
        num = (answer(h, solve) - answer(-h, solve)) / (2 * h)
        assert np.abs(dU - num).max() <= 1e-4 * np.abs(num).max()


def test_spread_vanishes_where_prescribed_and_grows_with_noise(column_fit):
    sc, probes, (est, comp) = column_fit
    roi = sc.roi
    solver = RoiSolver(roi, comp)
    site = top_skin(roi, [(0.5, 0.5)])[0]
    u = solver.solve(nodes=[site], values=1e-3 * np.array([[0.0, 0.0, -1.0]]))
    s = PredictiveStd.of(solver, est.basis, comp).std(u, held=[site])
    assert s.shape == u.shape and np.isfinite(s).all()
    assert s.max() > 0
    assert np.abs(s[site]).max() <= 1e-9 * s.max() and np.abs(s[roi.fixed]).max(initial=0.0) <= 1e-9 * s.max()
    spreads = []
    for snr in (100.0, 10.0):
        e, c = fitted(sc, probes, snr)
        sv = RoiSolver(roi, c)
        spreads.append(np.linalg.norm(PredictiveStd.of(sv, e.basis, c).std(sv.solve(nodes=[site], values=1e-3 * np.array(
            [[0.0, 0.0, -1.0]])), held=[site]), axis=1).mean() / c.meta["uncertainty"]["inflation"])
    assert spreads[1] > 2 * spreads[0]          # the noise's part (the model-error factor taken out) grows with it


def test_spread_is_the_same_in_any_pose():
    """A rigid rotation of the scene (noise-free fits: the covariance at the resolution floor) leaves each
    node's spread norm unchanged, to within what the fit itself moves (its moduli are not unique: the two
    poses' fits differ in moduli the answers hardly see, and the spread follows them by about 1 %)."""
    Q = rotation([1.0, 2.0, 0.5], 0.7)
    out = []
    for rot in (None, Q):
        sc = column((0.04, 0.04, 0.12), 0.04, rotation=rot)
        probes = top_skin(sc.roi, [(1 / 3, 1 / 3), (2 / 3, 1 / 6)]) if rot is None else out[0][1]
        est, comp = fitted(sc, probes, None)
        solver = RoiSolver(sc.roi, comp)
        F = np.zeros((1, sc.roi.mesh.n_nodes, 3))
        F[0, probes[0]] = 1e-3 * (np.array([0.0, 0.3, -1.0]) if rot is None else Q @ np.array([0.0, 0.3, -1.0]))
        s = PredictiveStd.of(solver, est.basis, comp).std(solver.solve(forces=F))
        out.append((np.linalg.norm(s, axis=-1), probes))
    assert np.allclose(out[0][0], out[1][0], rtol=0.05)
    assert out[1][0].mean() == pytest.approx(out[0][0].mean(), rel=0.02)


def test_inflation_matches_the_coverage_of_a_known_spread():
    rng = np.random.default_rng(3)
    e = np.abs(3.0 * rng.standard_normal(20000))
    folds = [{"calibration": (e, np.ones_like(e), np.zeros_like(e))}]
    assert inflation(folds) == pytest.approx(3.0, rel=0.03)
    assert inflation([{"calibration": (0.5 * e / 3.0, np.ones_like(e), np.zeros_like(e))}]) == 1.0   # over-covered
    noisy = [{"calibration": (e, np.ones_like(e), np.full_like(e, 2.0))}]
    assert 1.0 < inflation(noisy) < 3.0                        # noise explains part of the error
    assert np.mean(e <= np.sqrt((inflation(folds) * 1.0) ** 2)) == pytest.approx(COVERAGE, abs=0.01)
    assert inflation([]) == 1.0


def test_uniform_noise_alone_is_not_read_as_model_error():
    """Uniform noise puts only 1/sqrt(3) = 58 % of the components within one sigma: a coverage rule alone would
    inflate; the errors' mean square says the noise explains them.  A model error on top still inflates."""
    rng = np.random.default_rng(4)
    sigma = 2.0
    e = np.abs(rng.uniform(-np.sqrt(3.0) * sigma, np.sqrt(3.0) * sigma, 5000))
    sp, sn = np.full_like(e, 0.1), np.full_like(e, sigma)
    assert np.mean(e <= np.sqrt(sp ** 2 + sn ** 2)) < 0.6
    assert inflation([{"calibration": (e, sp, sn)}]) == 1.0
    biased = np.abs(e + 3.0 * rng.standard_normal(e.size))      # a model error 30 x the predicted spread
    assert inflation([{"calibration": (biased, sp, sn)}]) > 10.0


def test_palpation_model_recovers_known_variance_components():
    """Errors drawn with variance a sp^2 + b m^2 + sn^2 (sp and m varying independently): the maximum
    likelihood split gives a and b back; errors the spread alone explains give b near 0."""
    rng = np.random.default_rng(5)
    n = 40000
    sp, m, sn = rng.uniform(0.2, 2.0, n), rng.uniform(0.1, 3.0, n), np.full(n, 0.3)
    e = np.abs(np.sqrt(4.0 * sp ** 2 + 0.09 * m ** 2 + sn ** 2) * rng.standard_normal(n))
    a, b = palpation_model([{"calibration": (e, sp, sn, m)}])
    assert a == pytest.approx(4.0, rel=0.08) and b == pytest.approx(0.09, rel=0.08)
    e1 = np.abs(np.sqrt(2.0 * sp ** 2 + sn ** 2) * rng.standard_normal(n))
    a1, b1 = palpation_model([{"calibration": (e1, sp, sn, m)}])
    assert a1 == pytest.approx(2.0, rel=0.08) and b1 * np.mean(m ** 2) < 0.02 * a1 * np.mean(sp ** 2)
    assert palpation_model([]) == (1.0, 0.0)


def test_palpation_terms_widen_palpations_only(column_fit):
    """With palpation terms (s_a, b) a palpation's sigma is sqrt((s_a sigma)^2 + (b m)^2) off the held node and 0
    on it (m its interface RMS motion); a force answer's sigma is the covariance's alone; bad terms are refused."""
    sc, probes, (est, comp) = column_fit
    roi = sc.roi
    solver = RoiSolver(roi, comp)
    plain = PredictiveStd.of(solver, est.basis, comp)
    assert plain.palpation is None                       # this fit's folds found no model error
    pred = PredictiveStd(solver, plain.sens, np.asarray(comp.meta["uncertainty"]["covariance"]), plain.P, (0.5, 0.03))
    site = top_skin(roi, [(0.5, 0.5)])[0]
    u = solver.solve(nodes=[site], values=1e-3 * np.array([[[0.0, 0.0, -1.0]], [[0.3, 0.0, -1.0]]]))
    s0, s = plain.std(u, held=[site]), pred.std(u, held=[site])
    m = 0.03 * interface_rms(u, roi)
    assert m.min() > 0
    live = np.ones(s.shape, bool)
    live[:, np.append(roi.fixed, site)] = False
    want = np.sqrt((0.5 * s0) ** 2 + m[:, None, None] ** 2)
    np.testing.assert_allclose(s[live], want[live], rtol=1e-12)
    assert (s[:, site] == 0).all()
    F = np.zeros((1, roi.mesh.n_nodes, 3))
    F[0, probes[0], 2] = -1e-3
    f = solver.solve(forces=F)
    np.testing.assert_array_equal(pred.std(f), plain.std(f))
    for bad in ((0.5,), (0.5, np.nan), (-0.1, 0.02)):
        with pytest.raises(ValueError, match="palpation terms must be two finite values >= 0"):
            PredictiveStd(solver, plain.sens, np.asarray(comp.meta["uncertainty"]["covariance"]), plain.P, bad)


def test_suggest_ranks_and_the_force_never_hurts(column_fit):
    sc, probes, (est, comp) = column_fit
    out = suggest(est, comp, max_candidates=6)
    ranks = out["ranking"]
    assert len(ranks) == out["candidates"] * 7 and out["objective"] > 0
    red = np.array([r["reduction"] for r in ranks])
    assert np.all(np.diff(red) <= 0) and red.min() >= 0 and red.max() <= 1
    assert all(r["reduction_with_force"] >= r["reduction"] - 1e-12 for r in ranks)
    assert all(np.isclose(np.linalg.norm(r["direction"]), 1.0) for r in ranks)
    with pytest.raises(ValueError, match="on the compliance"):
        suggest(est, comp, candidates=[int(est.basis.nodes[0])])
    with pytest.raises(ValueError, match="outside"):
        suggest(est, comp, candidates=[10 ** 6])
    with pytest.raises(ValueError, match="directions"):
        suggest(est, comp, directions=np.zeros((2, 3)), max_candidates=2)


def test_suggest_weighs_force_and_palpation_answers_alike(column_fit):
    """The reduction is the mean of the two kinds' relative reductions; without reference palpations it is the
    force queries' alone, and their ranking is unchanged by the palpations' (each kind its own variance)."""
    sc, probes, (est, comp) = column_fit
    both = suggest(est, comp, max_candidates=4)
    forces_only = suggest(est, comp, max_candidates=4, max_palpations=0)
    d = sc.roi.dim
    assert both["palpation_queries"] == 8 * d and both["objective_palpations"] > 0
    assert forces_only["palpation_queries"] == 0 and forces_only["objective_palpations"] is None
    assert np.isclose(both["objective"], forces_only["objective"])
    for e in both["ranking"]:
        assert 0.0 <= e["reduction_palpations"] <= 1.0
        assert np.isclose(e["reduction"], 0.5 * (e["reduction_forces"] + e["reduction_palpations"]))
    key = lambda e: (e["node"], tuple(np.round(e["direction"], 9)))                  # noqa: E731
    by_site = {key(e): e["reduction_forces"] for e in both["ranking"]}
    for e in forces_only["ranking"]:
        assert e["reduction_palpations"] is None and e["reduction"] == e["reduction_forces"]
        assert np.isclose(by_site[key(e)], e["reduction_forces"])


def test_a_kind_with_nothing_to_reduce_is_left_out_of_the_reduction():
    """A kind of reference answer without variance at the targets (None) does not halve the other's."""
    from cbc_ros.core.cbc.suggest import _mean, _reductions
    W = np.diag([2.0, 1.0])
    M = np.diag([1.0, 3.0])
    red = _reductions([W, np.zeros((2, 2))], [3.0, 0.0], M)
    assert red[1] is None and red[0] == pytest.approx(1.0 - (2.0 / 2.0 + 1.0 / 4.0) / 3.0)
    assert _mean(red) == red[0] and _mean([None, None]) == 0.0


def test_the_suggested_palpation_lowers_the_objective(column_fit):
    """Taking the top suggestion (noise-free truth, the current noise level) lowers the predicted objective;
    targets restrict it to a node set."""
    sc, probes, _ = column_fit
    est, comp = fitted(sc, probes[:1], 20.0)
    targets = top_skin(sc.roi, [(0.9, 0.9), (0.8, 0.9)])
    before = suggest(est, comp, targets=targets, max_candidates=8)
    top = before["ranking"][0]
    truth = RoiSolver(sc.roi, exact_compliance_matrix(sc))
    u = truth.solve(nodes=[top["node"]], values=before["probe_m"] * np.array([[top["direction"]]]))[0]
    rng = np.random.default_rng(5)
    est.update(add_noise(u, np.append(sc.roi.fixed, top["node"]), 20.0, rng), [top["node"]])
    comp2 = est.estimate()
    est.quality(comp2)
    after = suggest(est, comp2, targets=targets, max_candidates=8)
    assert after["targets"] == len(targets) and after["objective"] < before["objective"]
