"""The series floating base (core.cbc.series) and the default fit that uses it (core.cbc.series_fit).

Bodies are built in code at 10 mm: a slender column (the ROI, its top 60 mm, moves almost rigidly under a
palpation: the exterior has soft global modes) and a compact block (it does not).  Ground truth is the exact
condensed compliance, which reproduces the full model on the ROI.
"""
import numpy as np
import pytest

from cbc_ros.core.cbc.condensation import exact_compliance_matrix
from cbc_ros.core.cbc.registry import make_estimator
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.cbc.series import SeriesBase, rigid_basis, series_matrix
from cbc_ros.core.fem.materials import Material
from cbc_ros.core.fem.mesh import box_mesh
from cbc_ros.core.fem.submodel import cells_in_box
from cbc_ros.core.scene.interactions import add_noise, palpation_directions
from cbc_ros.core.scene.model import Scene


def column(size, roi_height, h=0.01, rotation=None):
    full = box_mesh(size, [int(round(s / h)) for s in size])
    mask = cells_in_box(full, (0, 0, size[2] - roi_height), size)
    if rotation is not None:
        full.points[:] = full.points @ rotation.T
    up = None if rotation is None else rotation[:, 2]
    return Scene(full, {1: Material(15e3, 0.45)}, full.node_sets["min2"], mask, up=up)


def top_skin(roi, fractions):
    """ROI surface nodes of the top face nearest the given (x, y) fractions of its extent."""
    pts = roi.mesh.points
    top = np.flatnonzero(np.isclose(pts[:, 2], pts[:, 2].max()))
    top = np.intersect1d(top, roi.classes["surface"])
    lo, hi = pts[top].min(axis=0), pts[top].max(axis=0)
    return [int(top[np.argmin(np.linalg.norm(pts[top, :2] - (lo[:2] + np.array(f) * (hi[:2] - lo[:2])),
                                              axis=1))]) for f in fractions]


def observe(scene, est, probes, d0):
    truth = RoiSolver(scene.roi, exact_compliance_matrix(scene))
    D = d0 * palpation_directions(3, (3, 3))
    for node in probes:
        U = truth.solve(nodes=[node], values=D[:, None, :])
        for k in range(len(D)):
            est.update(U[k], [node])
    return truth


def force_error(scene, truth, comp, sites, rotation=None) -> float:
    """Mean nodal error / max of the true field (%) over forces of 1 mN along the axes (rotated by
    ``rotation``) at ``sites``."""
    n, d = scene.roi.mesh.n_nodes, scene.dim
    F = np.zeros((len(sites) * d, n, d))
    for i, s in enumerate(sites):
        F[i * d:(i + 1) * d, s] = 1e-3 * (np.eye(d) if rotation is None else rotation.T)
    U, V = truth.solve(forces=F), RoiSolver(scene.roi, comp).solve(forces=F)
    return 100 * float(np.mean(np.linalg.norm(V - U, axis=2).mean(axis=1) / np.linalg.norm(U, axis=2).max(axis=1)))


@pytest.fixture(scope="module")
def slender():
    sc = column((0.04, 0.04, 0.30), 0.06)
    return sc, top_skin(sc.roi, [(1 / 3, 1 / 3), (2 / 3, 1 / 6), (1 / 6, 2 / 3)]), top_skin(sc.roi, [(0.5, 0.5), (1, 1)])


def test_series_law_limits_and_psd():
    rng = np.random.default_rng(0)
    pts = rng.uniform(size=(12, 3))
    R = rigid_basis(pts, np.eye(36))
    assert np.allclose(R.T @ R, np.eye(6), atol=1e-12)
    A = rng.standard_normal((36, 36))
    Cp = A @ A.T + 36 * np.eye(36)
    Kb = np.diag(rng.uniform(1, 5, 6))
    C, _ = series_matrix(Cp, R, Kb)
    assert np.linalg.eigvalsh(C).min() > -1e-9 * np.abs(Cp).max()
    RA = R.T @ Cp @ R
    assert np.allclose(R.T @ C @ R, np.linalg.inv(np.linalg.inv(RA) + np.linalg.inv(Kb)), rtol=1e-9)   # in series
    assert np.allclose(series_matrix(Cp, R, 1e12 * np.eye(6))[0], Cp, rtol=1e-6, atol=1e-6)        # stiff: padding
    soft = series_matrix(Cp, R, 1e-9 * np.eye(6))[0]
    assert np.abs(R.T @ soft @ R).max() < 1e-8                                                       # soft: free
    base = SeriesBase(R, 2.0)
    l = rng.standard_normal(base.size)
    assert np.allclose(base.params_of(base.stiffness(l)[1]), l, atol=1e-6)


def check_jacobian(est, x):
    """The fit's analytic Jacobian at x against central differences."""
    _, J = est._evaluate(x, True)
    Jn = np.zeros_like(J)
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = 1e-6 * max(abs(x[i]), 1e-2)
        Jn[:, i] = (est._evaluate(x + e, False)[0] - est._evaluate(x - e, False)[0]) / (2 * e[i])
    assert np.abs(J - Jn).max() <= 1e-5 * np.abs(Jn).max()


def test_jacobian_matches_finite_differences(slender):
    sc, probes, _ = slender
    est = make_estimator("oe_padding", sc.roi)
    observe(sc, est, probes[:2], 1e-3)
    est._prepare()
    k = len(est.basis.labels)
    rng = np.random.default_rng(1)
    for with_base in (False, True):
        est._with_base, est._last = with_base, None
        x = rng.uniform(0.05, 0.3, k)
        if with_base:
            x = np.concatenate([x, 0.2 * rng.standard_normal(est._base.size)])
        check_jacobian(est, x)


def test_slender_body_gets_the_base_and_its_force_answers(slender):
    sc, probes, sites = slender
    plain, series = make_estimator("oe_padding_plain", sc.roi), make_estimator("oe_padding", sc.roi)
    observe(sc, plain, probes, 1e-3)
    truth = observe(sc, series, probes, 1e-3)
    c_plain, c_series = plain.estimate(), series.estimate()
    assert c_series.meta["selected"] == "series" and c_series.meta["loss"] <= 0.3 * c_series.meta["loss_padding"]
    e_plain, e_series = force_error(sc, truth, c_plain, sites), force_error(sc, truth, c_series, sites)
    assert e_plain > 20 and e_series < 0.2 * e_plain        # the padding alone errs by tens of percent
    assert np.linalg.eigvalsh(c_series.coupled).min() > -1e-9 * np.abs(c_series.coupled).max()
    n = sc.roi.mesh.n_nodes                  # the padding alone is far too soft locally; the base lets it be stiff
    trace = {k: float(c.matrix(n).diagonal().sum()) for k, c in (("plain", c_plain), ("series", c_series))}
    exact = float(exact_compliance_matrix(sc).diagonal().sum())
    assert abs(np.log(trace["series"] / exact)) < 0.5 * abs(np.log(trace["plain"] / exact))


def test_compact_body_keeps_the_padding_exactly():
    sc = column((0.10, 0.10, 0.10), 0.04)
    probes = top_skin(sc.roi, [(1 / 3, 1 / 3), (2 / 3, 1 / 6)])
    plain, series = make_estimator("oe_padding_plain", sc.roi), make_estimator("oe_padding", sc.roi)
    observe(sc, plain, probes, 3e-4)
    observe(sc, series, probes, 3e-4)
    c_plain, c_series = plain.estimate(), series.estimate()
    assert c_series.meta["selected"] == "padding" and "series_base_N_per_m" not in c_series.meta
    assert np.allclose(c_series.coupled, c_plain.coupled, rtol=1e-12, atol=1e-12 * np.abs(c_plain.coupled).max())


def test_fit_is_invariant_under_a_rigid_rotation(slender):
    sc, probes, sites = slender
    c, s = np.cos(0.7), np.sin(0.7)
    Q = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, c, s], [0, -s, c]])
    rot = column((0.04, 0.04, 0.30), 0.06, rotation=Q)
    errors = []
    for scene in (sc, rot):
        est = make_estimator("oe_padding", scene.roi)
        D = 1e-3 * palpation_directions(3, (3, 3))
        truth = RoiSolver(scene.roi, exact_compliance_matrix(scene))
        for node in probes:                                   # the same nodes: the rotated mesh keeps numbering
            dirs = D if scene is sc else D @ Q.T
            U = truth.solve(nodes=[node], values=dirs[:, None, :])
            for k in range(len(D)):
                est.update(U[k], [node])
        comp = est.estimate()
        assert comp.meta["selected"] == "series"
        errors.append(force_error(scene, truth, comp, sites, None if scene is sc else Q))
    assert abs(errors[0] - errors[1]) <= 1e-4 * errors[0]


def test_fit_quality_flags_the_plain_padding_and_ranks_models_by_lopo(slender):
    """The padding alone on the slender body: its residual is far above what the series model leaves, so
    ``model_off`` flags it; leave-one-probe-out ranks the two as their true force errors do."""
    from cbc_ros.core.cbc.series_fit import SeriesPaddingEstimator
    sc, probes, sites = slender
    series = make_estimator("oe_padding", sc.roi)
    truth = observe(sc, series, probes, 1e-3)
    comp = series.estimate()
    q = series.quality(comp)
    plain = SeriesPaddingEstimator(sc.roi, base=False)        # the paddings alone, through the same code
    observe(sc, plain, probes, 1e-3)
    c_plain = plain.estimate()
    q_plain = plain.quality(c_plain)
    assert q_plain["model_off"] and not q["model_off"] and comp.meta["fit_quality"] is q
    e = force_error(sc, truth, comp, sites), force_error(sc, truth, c_plain, sites)
    assert (q["lopo_mean"] < q_plain["lopo_mean"]) == (e[0] < e[1])
    assert not q["weak_force"]                                # noise-free: the answers are determined



def noisy_fit(scene, probes, d0, snr, seed=0):
    """The default fit of palpations with Gaussian noise of sigma = max |u| / snr on every node (sigma given)."""
    rng = np.random.default_rng(seed)
    est = make_estimator("oe_padding", scene.roi)
    truth = RoiSolver(scene.roi, exact_compliance_matrix(scene))
    D = d0 * palpation_directions(3, (3, 3))
    for node in probes:
        for u in truth.solve(nodes=[node], values=D[:, None, :]):
            s = np.linalg.norm(u, axis=1).max() / snr
            noisy = u + s * rng.standard_normal(u.shape)
            noisy[node] = u[node]                              # the probe's own displacement is prescribed
            est.update(noisy, [node], sigma=np.full(len(u), s))
    comp = est.estimate()
    return est, comp, est.quality(comp, lopo=False)


def test_weak_force_answers_are_flagged_on_a_noisy_slender_fit_and_not_on_a_compact_body(slender):
    sc, probes, _ = slender
    _, comp, q = noisy_fit(sc, probes, 1e-3, 20)
    assert comp.meta["selected"] == "series" and q["weak_force"] and not q["model_off"]
    block = column((0.10, 0.10, 0.10), 0.04)
    _, comp_b, q_b = noisy_fit(block, top_skin(block.roi, [(1 / 3, 1 / 3), (2 / 3, 1 / 6), (1 / 6, 2 / 3)]),
                               3e-4, 20)
    assert comp_b.meta["selected"] == "padding" and not q_b["weak_force"] and not q_b["model_off"]


def test_selection_compares_the_misfit_above_the_noise_floor(slender):
    """Under heavy noise both losses hold the noise, so a bare ratio of losses would keep the padding; the
    selection compares what the noise does not explain.  The floor is the noise the observations declare (sigma
    given: one per weighted component), and the base it keeps answers forces better than the padding alone."""
    sc, probes, sites = slender
    est, comp, _ = noisy_fit(sc, probes, 1e-3, 10)
    m = comp.meta
    n_u = sum(info[3] for row, info in zip(est._rows, est._row_info) if row[0] == "u")
    assert m["noise_floor"] == pytest.approx(n_u / est._norm, rel=0.05)
    assert m["selected"] == "series" and m["loss_series"] > 0.3 * m["loss_padding"]
    assert m["loss_series"] - m["noise_floor"] <= 0.3 * (m["loss_padding"] - m["noise_floor"])
    plain = make_estimator("oe_padding_plain", sc.roi)
    rng, D = np.random.default_rng(0), 1e-3 * palpation_directions(3, (3, 3))
    truth = RoiSolver(sc.roi, exact_compliance_matrix(sc))
    for node in probes:                                     # the same draws as noisy_fit's
        for u in truth.solve(nodes=[node], values=D[:, None, :]):
            s = np.linalg.norm(u, axis=1).max() / 10
            noisy = u + s * rng.standard_normal(u.shape)
            noisy[node] = u[node]
            plain.update(noisy, [node], sigma=np.full(len(u), s))
    assert force_error(sc, truth, comp, sites) < 0.9 * force_error(sc, truth, plain.estimate(), sites)


def test_the_base_prior_bounds_what_few_noisy_palpations_leave_open(slender, monkeypatch):
    """A scanner's first few single-direction palpations (SNR 20) leave some of the base's directions open;
    the joint fit's weak prior keeps them at the padding's rigid-mode stiffness, so the worst force answer
    over such sequences is much better than the unanchored fit's."""
    import cbc_ros.core.cbc.series_fit as series_fit
    sc, probes, sites = slender
    truth = RoiSolver(sc.roi, exact_compliance_matrix(sc))
    dirs = palpation_directions(3, (3, 3))
    worst = {}
    for prior in (True, False):
        monkeypatch.setattr(series_fit, "BASE_PRIOR", prior)
        errors = []
        for count in (5, 6, 8):
            for seed in (0, 1):
                rng, est = np.random.default_rng(seed), make_estimator("oe_padding", sc.roi)
                for k in range(count):
                    node = probes[k % 3]
                    u = truth.solve(nodes=[node], values=1e-3 * dirs[k % len(dirs)][None, None, :])[0]
                    est.update(add_noise(u, np.append(sc.roi.fixed, node), 20, rng), [node])
                errors.append(force_error(sc, truth, est.estimate(), sites))
        worst[prior] = max(errors)
    assert worst[True] < 0.7 * worst[False]


def test_jacobian_with_probe_force_rows_matches_finite_differences(slender):
    sc, probes, _ = slender
    est = make_estimator("oe_padding", sc.roi)
    truth = RoiSolver(sc.roi, exact_compliance_matrix(sc))
    for node in probes[:2]:
        U = truth.solve(nodes=[node], values=1e-3 * np.eye(3)[:, None, :])
        for u in U:
            est.update(u, [node], force=probe_reaction(sc, truth, node, u))
    est._prepare()
    assert sum(r[0] == "f" for r in est._rows) == 2
    rng = np.random.default_rng(3)
    est._with_base, est._last = True, None
    x = np.concatenate([rng.uniform(0.05, 0.3, len(est.basis.labels)), 0.2 * rng.standard_normal(est._base.size)])
    check_jacobian(est, x)


def probe_reaction(scene, truth, node, u):
    """The exact model's reaction (1, d) at probe ``node`` for the field ``u`` it drives: ``((K + C) u)_m``
    (the condensation is exact, so this is the full body's reaction)."""
    A = scene.roi.K + exact_compliance_matrix(scene)
    d = scene.dim
    return (A @ u.ravel())[node * d:(node + 1) * d][None]


def test_the_probe_force_pins_the_soft_global_modes_when_displacements_are_noisy(slender):
    """At SNR 20 the displacements leave the force answers weakly determined; the probe's measured reaction
    (a force sensor at SNR 200, its own noise) brings the force error down.  The displacements carry the
    same noise with and without the force."""
    sc, probes, sites = slender
    truth = RoiSolver(sc.roi, exact_compliance_matrix(sc))
    D = 1e-3 * palpation_directions(3, (3, 3))
    errs = {}
    for with_force in (False, True):
        est = make_estimator("oe_padding", sc.roi)
        draws, force_draws = np.random.default_rng(7), np.random.default_rng(8)
        for node in probes:
            for u in truth.solve(nodes=[node], values=D[:, None, :]):
                s = np.linalg.norm(u, axis=1).max() / 20
                noisy = u + s * draws.standard_normal(u.shape)
                noisy[node] = u[node]
                kw = {}
                if with_force:
                    f = probe_reaction(sc, truth, node, u)
                    sf = np.abs(f).max() / 200
                    kw = {"force": f + sf * force_draws.standard_normal(f.shape), "sigma_f": sf}
                est.update(noisy, [node], sigma=np.full(len(u), s), **kw)
        errs[with_force] = force_error(sc, truth, est.estimate(), sites)
    assert errs[True] < 0.7 * errs[False]


def test_weak_force_answers_are_flagged_noise_free_where_clustered_probes_leave_them_open():
    """The shipped stalk observed at Table I's three clustered top probes: the series fit explains the
    palpations to round-off, yet its force answers err by tens of percent there (the probes do not pin the
    stalk's bending); the report flags them.  Spread probes on the same body pin them and are not flagged."""
    from cbc_ros.experiments import forces, scenes
    from cbc_ros.experiments.evaluation import observations
    exp = scenes.stalk()
    T = forces.truth(exp)
    spread = [(n, D, U) for n, D, U, _ in T["obs"]]
    reports, errors = [], []
    for obs in (observations(exp), spread):
        est = make_estimator("oe_padding", exp.roi)
        for node, _, U in obs:
            for u in U:
                est.update(u, [node])
        comp = est.estimate()
        reports.append(est.quality(comp, lopo=False))
        errors.append(forces.errors(exp, T, RoiSolver(exp.roi, comp))["skin_force_pct"])
    assert reports[0]["weak_force"] and errors[0] > 5 and not reports[0]["model_off"]
    assert not reports[1]["weak_force"] and errors[1] < 5


def test_a_refit_after_the_base_was_kept(slender):
    """The estimator keeps streaming after a fit that kept the base: the next fit starts from the padding."""
    sc, probes, _ = slender
    est = make_estimator("oe_padding", sc.roi)
    truth = observe(sc, est, probes[:2], 1e-3)
    assert est.estimate().meta["selected"] == "series"
    u = truth.solve(nodes=[probes[2]], values=1e-3 * np.array([[0.0, 0.0, -1.0]]))
    est.update(u, [probes[2]])
    assert est.estimate().meta["selected"] == "series" and est.n_observations == 19
