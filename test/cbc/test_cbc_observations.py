"""Observation validation: bad input raises ObservationError naming what is wrong, and a rejected update
leaves the estimate exactly as it was (both estimators)."""
import numpy as np
import pytest

from cbc_ros.core.cbc.estimators import EquationErrorEstimator, ObservationError, check_observation
from cbc_ros.core.cbc.output_error import OutputErrorEstimator
from test_cbc_helpers import palpations, spring_roi, top_nodes


@pytest.fixture(scope="module")
def setting():
    roi, truth, solver, rng = spring_roi(2, "bottom", "diag")
    obs = palpations(rng, solver, top_nodes(roi)[[1, 3]], 2)
    return roi, obs


def bad_inputs(roi, u):
    n, d = roi.mesh.n_nodes, roi.dim
    nan_u, inf_u = u.copy(), u.copy()
    nan_u[7, 1] = np.nan
    inf_u[12, 0] = -np.inf
    return {
        "rows": (u[:-1], [3], r"shape \(%d, %d\)" % (n, d)),
        "columns": (np.hstack([u, u[:, :1]]), [3], "shape"),
        "flat": (u.ravel(), [3], "shape"),
        "nan": (nan_u, [3], "node 7"),
        "inf": (inf_u, [3], "node 12"),
        "index-high": (u, [n], r"\[0, %d\)" % n),
        "index-negative": (u, [-1], r"\[0, %d\)" % n),
        "index-float": (u, [2.5], "integers"),
        "repeated": (u, [4, 2, 4], "4.*repeat"),
        "all-manipulated": (u, np.arange(n), "every node"),
    }


@pytest.mark.parametrize("case", ["rows", "columns", "flat", "nan", "inf", "index-high", "index-negative",
                                  "index-float", "repeated", "all-manipulated"])
def test_check_observation_rejects_with_a_clear_message(setting, case):
    roi, obs = setting
    u, m, pattern = bad_inputs(roi, obs[0][0])[case]
    with pytest.raises(ObservationError, match=pattern):
        check_observation(roi, u, m)
    assert issubclass(ObservationError, ValueError)


def test_check_observation_normalises_a_good_one(setting):
    roi, obs = setting
    u = obs[0][0]
    o = check_observation(roi, u.tolist(), [9, 2])
    assert np.array_equal(o.u, u) and o.u.dtype == float
    assert o.manipulated.tolist() == [2, 9] and o.manipulated.dtype == np.int64
    assert check_observation(roi, u, ()).manipulated.size == 0


def fed(cls, roi, model, obs):
    est = cls(roi, model)
    for u, m in obs:
        est.update(u, m)
    return est


def test_rejected_update_leaves_the_equation_error_estimate_unchanged(setting):
    roi, obs = setting
    for model in ("diag", "block"):
        est = fed(EquationErrorEstimator, roi, model, obs[:3])
        before = est.estimate()
        for name, (u, m, _) in bad_inputs(roi, obs[0][0]).items():
            with pytest.raises(ObservationError):
                est.update(u, m)
            after = est.estimate()
            assert np.array_equal(after.blocks, before.blocks) and after.meta == before.meta, name


@pytest.mark.parametrize("cls", [EquationErrorEstimator, OutputErrorEstimator], ids=["ee", "oe"])
@pytest.mark.parametrize("model", ["diag", "block"])
def test_rejected_updates_are_as_if_never_offered(setting, cls, model):
    """Bad updates between good ones: the same estimates, bit for bit, as a twin that never saw them.

    (The output-error estimate warm-starts from the previous fit, so both twins call estimate() alike.)"""
    roi, obs = setting
    est, twin = fed(cls, roi, model, obs[:3]), fed(cls, roi, model, obs[:3])
    for u, m, _ in bad_inputs(roi, obs[0][0]).values():
        with pytest.raises(ObservationError):
            est.update(u, m)
    assert est.n_observations == twin.n_observations == 3
    a, b = est.estimate(), twin.estimate()
    assert np.array_equal(a.blocks, b.blocks) and a.meta == b.meta
    est.update(*obs[3])
    twin.update(*obs[3])
    assert np.array_equal(est.estimate().blocks, twin.estimate().blocks)


@pytest.mark.parametrize("tiny", [1e-300, 1e-160, 1e-30])
def test_implausibly_small_sigma_is_refused_naming_the_field_and_the_value(setting, tiny):
    """Issue 24, item 1: a sigma of 1e-300 m made every weight overflow and poisoned the estimator (and its
    saves); sigma below SIGMA_MIN_RELATIVE times the ROI's extent is refused, and the estimators unchanged."""
    from cbc_ros.core.observations.plausible import SIGMA_MIN_RELATIVE, roi_extent
    roi, obs = setting
    u, m = obs[0]
    sigma = np.full(roi.mesh.n_nodes, 1e-4)
    sigma[5] = tiny
    with pytest.raises(ObservationError, match=r"sigma of point 5 is %g m" % tiny):
        check_observation(roi, u, m, sigma=sigma)
    floor = SIGMA_MIN_RELATIVE * roi_extent(roi)
    sigma[5] = floor
    assert check_observation(roi, u, m, sigma=sigma).sigma[5] == floor
    sigma[5] = tiny
    for cls in (EquationErrorEstimator, OutputErrorEstimator):
        est, twin = fed(cls, roi, "diag", obs[:3]), fed(cls, roi, "diag", obs[:3])
        with pytest.raises(ObservationError, match="sigma"):
            est.update(u, m, None, sigma)
        assert est.state() == twin.state()


@pytest.mark.parametrize("cls", [EquationErrorEstimator, OutputErrorEstimator], ids=["ee", "oe"])
def test_absurd_displacements_are_refused_by_the_core_and_leave_the_estimator_as_it_was(setting, cls):
    """Issue 24, item 6: u = 1e300 passed check_observation and poisoned a core estimator for every later
    fit; the core refuses any displacement beyond 1000 times the ROI's extent (the node's bound, 1 times by
    default, guards the physics; the core's the numbers), whether given
    as arrays or as an Observation built by hand, and the estimator is exactly as before."""
    from cbc_ros.core.observations.layout import Observation, full_layout
    from cbc_ros.core.observations.plausible import displacement_ceiling
    roi, obs = setting
    u, m = obs[0]
    big = u.copy()
    big[11] = [1e300, 0.0]
    with pytest.raises(ObservationError, match=r"displacement of node 11 is 1e\+300 m, beyond"):
        check_observation(roi, big, m)
    edge = u.copy()
    edge[11] = [displacement_ceiling(roi), 0.0]
    check_observation(roi, edge, m)
    est, twin = fed(cls, roi, "diag", obs[:3]), fed(cls, roi, "diag", obs[:3])
    forged = Observation(np.full_like(u, 1e300), m, full_layout(roi.mesh), np.full_like(u, 1e300)[m])
    for bad in ((big, m), (forged,)):
        with pytest.raises(ObservationError, match="beyond"):
            est.update(*bad)
        assert est.state() == twin.state()
    est.update(*obs[3])
    twin.update(*obs[3])
    np.testing.assert_array_equal(est.estimate().blocks, twin.estimate().blocks)


def test_an_update_that_fails_half_way_leaves_the_estimator_as_it_was(setting, monkeypatch):
    """Issue 24, item 6: an update is all or nothing.  The output-error estimator takes a full field into its
    equation-error prior and then into its statistics; a failure of the second leaves the first undone."""
    from cbc_ros.core.observations.stats import ObservationStats
    roi, obs = setting
    est, twin = fed(OutputErrorEstimator, roi, "diag", obs[:3]), fed(OutputErrorEstimator, roi, "diag", obs[:3])

    def fail(*args, **kwargs):
        raise MemoryError("injected")
    monkeypatch.setattr(ObservationStats, "add", fail)
    with pytest.raises(MemoryError):
        est.update(*obs[3])
    monkeypatch.undo()
    assert est.state() == twin.state()
    est.update(*obs[3])
    twin.update(*obs[3])
    assert est.state() == twin.state()
