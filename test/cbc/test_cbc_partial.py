"""Observations of part of the ROI, at nodes or between them (core/observations/layout.py): layouts interpolate
exactly, the output-error estimators fit partial data of a representable exterior exactly, the equation-
error ones refuse it by name, sigma weighs points, and rejected observations change nothing."""
import json

import numpy as np
import pytest

from cbc_ros.core.cbc.compliance import Compliance
from cbc_ros.core.cbc.estimators import EquationErrorEstimator, ObservationError
from cbc_ros.core.cbc.output_error import OutputErrorEstimator
from cbc_ros.core.cbc.registry import ESTIMATORS, accepts_partial, make_estimator
from cbc_ros.core.observations.layout import check_observation, full_layout, make_layout, random_markers, surface_nodes
from test_cbc_helpers import palpations, rel_err, spring_roi, top_nodes
from test_cbc_padding import padded_roi


def probe_fields(roi, solver, rng, per_node=None):
    """Palpations at the first top node that is neither interface nor fixed: (u (n, d), manipulated)."""
    top = top_nodes(roi)
    top = top[~np.isin(top, np.union1d(roi.interface, roi.fixed))]
    return palpations(rng, solver, top[:1], per_node or roi.dim)


def at(layout, u, m, roi):
    """The observation of nodal field u at the layout's points (node rows exact, others interpolated)."""
    return check_observation(roi, layout.W @ u, m, layout)


def with_probe(roi, layout_nodes, m, points=None):
    """A layout of ``layout_nodes`` (plus the probe nodes ``m``) and of off-node ``points``."""
    nodes = np.union1d(np.asarray(layout_nodes, np.int64), m)
    node = np.concatenate([nodes, np.full(0 if points is None else len(points), -1)])
    pts = np.zeros((node.size, roi.dim))
    if points is not None:
        pts[nodes.size:] = points
    return make_layout(roi.mesh, node, pts)


@pytest.mark.parametrize("dim", [2, 3])
def test_a_layout_interpolates_linear_fields_exactly_and_a_node_point_is_that_node(dim):
    roi, _, _, rng = spring_roi(dim, "bottom", "diag")
    pts = random_markers(roi.mesh, 40, rng)
    A, b = rng.standard_normal((dim, dim)), rng.standard_normal(dim)
    u = roi.mesh.points @ A.T + b
    lay = make_layout(roi.mesh, points=pts)
    assert np.allclose(lay.W @ u, pts @ A.T + b, atol=1e-12)
    assert np.allclose(lay.W.sum(axis=1), 1.0) and lay.W.min() >= 0 and (lay.node == -1).all()
    assert np.abs(lay.W).max(axis=1).toarray().max() < 1.0 - 1e-3            # strictly between nodes
    at_nodes = make_layout(roi.mesh, points=roi.mesh.points[[4, 9]])           # located points on nodes
    assert np.allclose(at_nodes.W.toarray(), make_layout(roi.mesh, [4, 9]).W.toarray(), atol=1e-9)
    assert full_layout(roi.mesh).full and not make_layout(roi.mesh, [0, 1]).full
    assert make_layout(roi.mesh, [3, 5]).key == make_layout(roi.mesh, [3, 5]).key != make_layout(roi.mesh, [5, 3]).key


@pytest.mark.parametrize("case", [(2, "top", "markers"), (2, "top", "mixed"), (3, "top", "surface"),
                                  (3, "top", "markers"), (3, "bottom", "mixed")],
                         ids=["2d-markers", "2d-mixed", "3d-surface", "3d-markers", "3d-column-mixed"])
def test_padding_fits_partial_observations_of_its_own_exterior_exactly(case):
    *case, observe = case
    roi, est, truth, solver, rng = padded_roi(*case)
    obs = probe_fields(roi, solver, rng)
    m = obs[0][1]
    surf = surface_nodes(roi)
    assert surf.size and not np.isin(surf, roi.interface).all()
    markers = random_markers(roi.mesh, 60, np.random.default_rng(1))
    layout = {"surface": lambda: with_probe(roi, surf, m),
              "markers": lambda: with_probe(roi, [], m, markers),
              "mixed": lambda: with_probe(roi, surf[::3], m, markers[:20])}[observe]()
    assert not layout.full
    for u, mm in obs:
        est.update(at(layout, u, mm, roi))
    C = est.estimate()
    assert rel_err(C.coupled, truth.coupled) <= 1e-3
    assert C.meta["converged"]


def test_node_wise_output_error_stays_at_an_exact_fit_of_partial_observations():
    """Partial fields of the true springs add no residual at the truth: the fit started there (from one
    full field's prior) stays there.  (Without any full field the node-wise fit starts from uniform springs
    and converges slowly: docs/results.md, coverage.)"""
    roi, truth, solver, rng = spring_roi(2, "bottom", "diag")
    keep = np.setdiff1d(np.arange(roi.mesh.n_nodes), np.arange(0, roi.mesh.n_nodes, 3))   # two nodes in three
    obs = palpations(rng, solver, top_nodes(roi)[[1, 3, 4]], 3)
    est = OutputErrorEstimator(roi, "diag")
    est.update(*obs[0])
    for u, m in obs[1:]:
        est.update(at(with_probe(roi, keep, m), u, m, roi))
    assert est._prior.n_observations == 1 and len(est.stats.groups) == 4
    assert rel_err(est.estimate().blocks, truth.blocks) <= 1e-9


def test_an_observation_in_another_node_order_is_the_same_observation():
    roi, est, truth, solver, rng = padded_roi(2, "top")
    ref = make_estimator("oe_padding", roi, thicknesses=(0.5, 1.0))
    order = np.random.default_rng(0).permutation(roi.mesh.n_nodes)
    lay = make_layout(roi.mesh, order)
    for u, m in probe_fields(roi, solver, rng):
        ref.update(u, m)
        est.update(u[order], m, lay)
    assert rel_err(est.estimate().coupled, ref.estimate().coupled) <= 1e-9


def test_sigma_weighs_points_and_a_common_scale_changes_nothing():
    roi, est, truth, solver, rng = padded_roi(2, "top")
    obs = probe_fields(roi, solver, rng)
    lay = make_layout(roi.mesh, np.arange(roi.mesh.n_nodes)[::-1])
    bad = np.flatnonzero(~np.isin(lay.node, np.union1d(obs[0][1], roi.fixed)))[::4]   # a quarter corrupted
    sigma = np.full(lay.k, 1e-5)
    sigma[bad] = 1e3
    plain = make_estimator("oe_padding", roi, thicknesses=(0.5, 1.0))
    scaled = make_estimator("oe_padding", roi, thicknesses=(0.5, 1.0))
    for u, m in obs:
        y = lay.W @ u
        y[bad] += 5e-3 * np.random.default_rng(2).standard_normal((bad.size, roi.dim))
        est.update(y, m, lay, sigma)
        scaled.update(y, m, lay, 7.0 * sigma)
        plain.update(y, m, lay)
    weighted, unweighted = est.estimate().coupled, plain.estimate().coupled
    assert rel_err(weighted, truth.coupled) <= 1e-3 < rel_err(unweighted, truth.coupled)
    assert rel_err(scaled.estimate().coupled, weighted) <= 1e-6


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_rejected_partial_observations_change_nothing(name):
    roi, truth, solver, rng = spring_roi(2, "bottom", "diag")
    est = make_estimator(name, roi)
    obs = palpations(rng, solver, top_nodes(roi)[[1, 3]], 2)
    for u, m in obs[:2]:
        est.update(u, m)
    before = json.dumps(est.state())
    u, m = obs[2]
    n = roi.mesh.n_nodes
    half = with_probe(roi, np.arange(0, n, 2), m)
    only_probe = make_layout(roi.mesh, np.union1d(m, roi.fixed))
    few = with_probe(roi, [], m, random_markers(roi.mesh, 2, rng))
    if accepts_partial(name):
        cases = [(only_probe, "on the probe or on fixed nodes"), (few, "fewer than the"),
                 (make_layout(roi.mesh, np.setdiff1d(np.arange(n), m)), "not node points")]
    else:
        cases = [(half, rf"every ROI node's displacement.*{n} nodes, {n - half.k} missing"),
                 (make_layout(roi.mesh, np.arange(n)[::-1]), "in node order")]
    for lay, pattern in cases:
        with pytest.raises(ObservationError, match=pattern):
            est.update(lay.W @ u, m, lay)
    with pytest.raises(ObservationError, match="sigma of point 3"):
        est.update(u, m, None, np.r_[np.ones(3), -1.0, np.ones(n - 4)])
    with pytest.raises(ObservationError, match="outside the ROI mesh"):
        make_layout(roi.mesh, points=roi.mesh.points.max(axis=0)[None] + 1.0)
    with pytest.raises(ObservationError, match="repeats"):
        make_layout(roi.mesh, [1, 2, 1])
    assert json.dumps(est.state()) == before and est.n_observations == 2


def test_partial_statistics_survive_the_state_file():
    roi, est, truth, solver, rng = padded_roi(2, "top")
    obs = probe_fields(roi, solver, rng)
    m = obs[0][1]
    lay = with_probe(roi, surface_nodes(roi), m, random_markers(roi.mesh, 15, rng))
    sigma = rng.uniform(1e-5, 2e-5, lay.k)
    for u, mm in obs:
        est.update(lay.W @ u, mm, lay, sigma)
    est.update(obs[0][0], m)                                   # and one full field
    other = make_estimator("oe_padding", roi, thicknesses=(0.5, 1.0))
    other.load_state(json.loads(json.dumps(est.state())))
    assert other.n_observations == est.n_observations == len(obs) + 1
    assert rel_err(other.estimate().coupled, est.estimate().coupled) <= 1e-9
    broken = json.loads(json.dumps(est.state()))
    broken["sets"][0]["layout"]["node"][0] = 10 ** 6
    with pytest.raises(ValueError, match="entry 0"):
        other.load_state(broken)


def test_equation_error_weighs_node_equations_by_sigma():
    roi, truth, solver, rng = spring_roi(2, "bottom", "diag")
    obs = palpations(rng, solver, top_nodes(roi)[[1, 3]], 2)
    a, b = EquationErrorEstimator(roi, "diag"), EquationErrorEstimator(roi, "diag")
    for u, m in obs:
        a.update(u, m)
        b.update(u, m, None, np.full(roi.mesh.n_nodes, 3e-4))
    assert rel_err(a.estimate().blocks, b.estimate().blocks) <= 1e-9
    assert isinstance(a.estimate(), Compliance)


def test_the_reduction_caches_stay_within_their_byte_budget(monkeypatch):
    """Probe sets beyond the byte budget are evicted (least recently used first) and rebuilt when needed:
    the estimate does not change."""
    from cbc_ros.core.cbc import padding_fit
    roi, est, truth, solver, rng = padded_roi(2, "top")
    top = top_nodes(roi)
    top = top[~np.isin(top, roi.interface)]
    obs = palpations(rng, solver, top[:3], 2)
    for u, m in obs:
        est.update(u, m)
    ref = est.estimate().coupled
    one = padding_fit._nbytes(next(iter(est._geometry_cache.values())))
    monkeypatch.setattr(padding_fit, "_GEOMETRY_BYTES", int(1.5 * one))
    small = make_estimator("oe_padding", roi, thicknesses=(0.5, 1.0))
    for u, m in obs:
        small.update(u, m)
    assert rel_err(small.estimate().coupled, ref) <= 1e-9
    assert len(small._geometry_cache) == 1 and len(est._geometry_cache) == 3


def test_a_state_file_of_the_full_field_form_still_loads():
    """The statistics' earlier form (one entry per probe set, H over every ROI DOF, 'uu'; the padding
    estimator's under 'stats') loads into the same estimate."""
    from cbc_ros.core.observations.layout import informative_rows
    from cbc_ros.core.linalg.solve import node_dofs
    roi, est, truth, solver, rng = padded_roi(2, "top")
    for u, m in probe_fields(roi, solver, rng):
        est.update(u, m)
    state = json.loads(json.dumps(est.state()))
    old = []
    for e in state["sets"]:
        m = np.asarray(e["manipulated"])
        rows = informative_rows(roi, check_observation(roi, np.zeros((roi.mesh.n_nodes, 2)), m))
        H = np.zeros((roi.mesh.n_dofs, 2 * m.size))
        H[node_dofs(rows, 2)] = e["H"]
        old.append({"manipulated": e["manipulated"], "G": e["G"], "H": H.tolist(), "uu": e["yy"], "count": e["count"]})
    legacy = {"estimator": "padding", "thicknesses": state["thicknesses"],
              "stats": {"estimator": "output_error", "n_observations": state["n_observations"], "sets": old}}
    other = make_estimator("oe_padding", roi, thicknesses=(0.5, 1.0))
    other.load_state(legacy)
    assert other.n_observations == est.n_observations
    assert rel_err(other.estimate().coupled, est.estimate().coupled) <= 1e-9
