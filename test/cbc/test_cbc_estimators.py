"""Estimators on ROI models whose exterior really is node-wise springs, so the truth is known exactly.

Observations are noise-free palpations (prescribed probe displacement) solved on the ROI with the true
springs; the equation-error fit must then recover them to round-off, the output-error fit to its
optimiser tolerance.  Under-determined fits must give the paper's pseudo-inverse (minimum-norm) answer
of the stacked eq. (7) rows built here independently, and every estimate must stay PSD whatever the
observations.
"""
import numpy as np
import pytest

from cbc_ros.core.cbc.estimators import EquationErrorEstimator
from cbc_ros.core.cbc.output_error import OutputErrorEstimator
from cbc_ros.core.cbc.roi import RoiSolver
from test_cbc_helpers import (batch_min_norm, fitted, normal_equation_tol, palpations, rel_err, spring_roi,
                              spring_scale, stacked_system, top_nodes)

ROIS = [(2, "top"), (2, "bottom"), (3, "top"), (3, "bottom")]
ROI_IDS = ["2d-floating", "2d-column", "3d-floating", "3d-column"]


def rich_observations(roi, solver, rng):
    """d independent palpations at every other top node (corner ones lie on the interface)."""
    return palpations(rng, solver, top_nodes(roi)[::2], roi.dim)


@pytest.mark.parametrize("model", ["diag", "block"])
@pytest.mark.parametrize("case", ROIS, ids=ROI_IDS)
def test_equation_error_recovers_true_springs(case, model):
    roi, truth, solver, rng = spring_roi(*case, model)
    obs = rich_observations(roi, solver, rng)
    est = fitted(EquationErrorEstimator(roi, model), obs)
    assert np.array_equal(est.nodes, roi.interface)
    assert rel_err(est.blocks, truth.blocks) <= 1e-8
    assert est.meta["rank_deficient_nodes"] == [] and est.meta["psd_clipped_nodes"] == []
    assert est.meta["n_observations"] == len(obs)
    if model == "diag":
        # the richer block model finds the same springs, with zero coupling
        blk = fitted(EquationErrorEstimator(roi, "block"), obs)
        assert rel_err(blk.blocks, truth.blocks) <= 1e-8


@pytest.mark.parametrize("model", ["diag", "block"])
@pytest.mark.parametrize("case", ROIS, ids=ROI_IDS)
def test_output_error_recovers_true_springs_and_predicts_other_palpations(case, model):
    roi, truth, solver, rng = spring_roi(*case, model)
    obs = rich_observations(roi, solver, rng)
    est = fitted(OutputErrorEstimator(roi, model), obs)
    assert np.array_equal(est.nodes, roi.interface)
    assert rel_err(est.blocks, truth.blocks) <= 1e-5
    assert est.min_eigenvalue() >= 0.0
    # palpations at top nodes that were never observed (the paper's diff1)
    pred = RoiSolver(roi, est)
    for u, m in palpations(rng, solver, top_nodes(roi)[1::2], 1):
        assert rel_err(pred.solve(nodes=m, values=u[m]), u) <= 1e-6


# -- under-determined fits: the minimum-norm least-squares answer -----------------------------------

def min_norm_case(name):
    """(roi, observations, model, designed deficient set or None) for one under-determined scenario."""
    if name == "2d-block-one-palpation":
        roi, _, solver, rng = spring_roi(2, "top", "block")
        return roi, palpations(rng, solver, top_nodes(roi)[2:3], 1), "block", set(roi.interface.tolist())
    if name == "2d-block-two-probed-interface-nodes":
        roi, _, solver, rng = spring_roi(2, "top", "block")
        ends = top_nodes(roi)[[0, -1]]                 # the two top corners: interface nodes
        assert np.isin(ends, roi.interface).all()
        return roi, palpations(rng, solver, ends, 1), "block", set(ends.tolist())
    if name == "3d-block-two-palpations":
        # 2 observations give 6 equations but C u1 = C u2 = 0 leaves C = w w^T, w ⟂ u1, u2: rank 5 < 6
        roi, _, solver, rng = spring_roi(3, "bottom", "block")
        return roi, palpations(rng, solver, top_nodes(roi)[4:5], 2), "block", set(roi.interface.tolist())
    if name == "3d-block-three-probed-interface-nodes":
        roi, _, solver, rng = spring_roi(3, "top", "block")
        probes = np.intersect1d(top_nodes(roi), roi.interface)[:3]
        return roi, palpations(rng, solver, probes, 1), "block", set(probes.tolist())
    if name == "2d-diag-planted-zeros":
        # any field is a valid input to the least-squares fit; zeros make chosen nodes deficient
        roi, _, _, rng = spring_roi(2, "bottom", "diag")
        u = rng.standard_normal((roi.mesh.n_nodes, 2))
        i1, i2, i3 = roi.interface[[1, 4, 7]]
        u[i1, 0] = 0.0
        u[i2] = 0.0
        return roi, [(u, np.array([i3]))], "diag", {int(i1), int(i2), int(i3)}
    raise KeyError(name)


MIN_NORM_CASES = ["2d-block-one-palpation", "2d-block-two-probed-interface-nodes", "3d-block-two-palpations",
                  "3d-block-three-probed-interface-nodes", "2d-diag-planted-zeros"]


@pytest.mark.parametrize("name", MIN_NORM_CASES)
def test_underdetermined_fit_is_the_min_norm_least_squares_solution(name):
    roi, obs, model, designed = min_norm_case(name)
    ref, deficient = batch_min_norm(roi, obs, model)
    assert set(deficient) == designed                   # the scenario is what it claims to be
    est = fitted(EquationErrorEstimator(roi, model, psd=False), obs)
    assert sorted(est.meta["rank_deficient_nodes"]) == sorted(deficient)
    assert est.meta["psd_clipped_nodes"] == []
    d = roi.dim
    for k, node in enumerate(roi.interface):
        A, r = stacked_system(roi, obs, int(node), model)
        assert rel_err(est.blocks[k], ref[k]) <= normal_equation_tol(A), int(node)
        # and written as the paper's pseudo-inverse of the stacked eq. (7) matrix
        if A.size:
            theta = np.linalg.pinv(A) @ r
            assert rel_err(est.blocks[k][np.arange(d), np.arange(d)], theta[:d]) <= normal_equation_tol(A)


def node_statistics(roi, obs, node):
    """M = sum u u^T and Q = sum u b^T of one node over the observations that leave it free."""
    d = roi.dim
    M, Q = np.zeros((d, d)), np.zeros((d, d))
    K = roi.K.toarray()
    for u, m in obs:
        if node in set(np.atleast_1d(m).tolist()):
            continue
        b = -(K @ u.ravel()).reshape(u.shape)
        M += np.outer(u[node], u[node])
        Q += np.outer(u[node], b[node])
    return M, Q


def objective(C, M, Q, rr):
    """sum |C u - b|^2 of one node from its statistics (rr = sum |b|^2)."""
    return float(np.trace(C @ C @ M) - 2 * np.trace(C @ Q) + rr)


@pytest.mark.parametrize("name", MIN_NORM_CASES)
def test_underdetermined_psd_fit_keeps_psd_answers_and_improves_on_clipping(name):
    """psd=True: PSD min-norm blocks are kept; the others are PSD and fit the data better than the min-norm
    block with its negative eigenvalues clipped; noise-free data from PD springs is fitted (the truth is
    a PSD exact fit); ``diag`` is separable, so clipping is exactly optimal (KKT of the PSD cone)."""
    roi, obs, model, _ = min_norm_case(name)
    ref, _ = batch_min_norm(roi, obs, model)
    est = fitted(EquationErrorEstimator(roi, model, psd=True), obs)
    scale = np.abs(ref).max()
    assert est.min_eigenvalue() >= -1e-12 * scale
    ref_psd = np.linalg.eigvalsh(ref).min(axis=1) >= -1e-12 * scale
    assert (~ref_psd).any()                              # the scenario exercises the projection
    assert sorted(est.meta["psd_clipped_nodes"]) == sorted(roi.interface[~ref_psd].tolist())
    for k in np.flatnonzero(ref_psd):
        A, _ = stacked_system(roi, obs, int(roi.interface[k]), model)
        assert rel_err(est.blocks[k], ref[k]) <= normal_equation_tol(A)
    physical = name != "2d-diag-planted-zeros"
    for k in np.flatnonzero(~ref_psd):
        C = est.blocks[k]
        M, Q = node_statistics(roi, obs, int(roi.interface[k]))
        A, r = stacked_system(roi, obs, int(roi.interface[k]), model)
        rr = float(r @ r)
        w, v = np.linalg.eigh(ref[k])
        clipped = (v * np.clip(w, 0, None)) @ v.T
        assert objective(C, M, Q, rr) <= objective(clipped, M, Q, rr) + 1e-12 * rr
        if physical:
            assert objective(C, M, Q, rr) <= 1e-6 * rr
        if model == "diag":
            G = np.diag(np.diag(C @ M + M @ C - (Q + Q.T)))   # gradient over diagonal C
            gscale = np.abs(Q).max()
            assert np.diag(G).min() >= -1e-12 * gscale           # dual feasibility
            assert abs(np.trace(C @ G)) <= 1e-12 * gscale * np.abs(C).max()   # complementarity


# -- PSD whatever the observations ------------------------------------------------------------------

def adversarial(kind, roi, solver, rng):
    """Observation lists that break naive fits."""
    top = top_nodes(roi)
    if kind == "random-fields":
        return [(rng.standard_normal((roi.mesh.n_nodes, roi.dim)) * 1e-3, top[[1]]) for _ in range(2)]
    base = palpations(rng, solver, top[[1, -2]], roi.dim)
    if kind == "noisy":
        out = []
        for u, m in base:
            a = np.abs(u).max() / 20.0                  # SNR 20, probe displacement known exactly
            v = u + rng.uniform(-a, a, u.shape)
            v[m] = u[m]
            out.append((v, m))
        return out
    if kind == "zero-displacement":
        node = roi.interface[len(roi.interface) // 2]
        out = [(u.copy(), m) for u, m in base]
        for u, _ in out:
            u[node] = 0.0
        return out + [(np.zeros_like(base[0][0]), top[[1]])]
    if kind == "single":
        return base[:1]
    if kind == "collinear":
        u, m = base[0]
        return [(s * u, m) for s in (1.0, -2.0, 1e-3)]
    if kind == "huge-and-tiny":
        return [(1e3 * u, m) for u, m in base[:2]] + [(1e-12 * u, m) for u, m in base[2:]]
    raise KeyError(kind)


KINDS = ["random-fields", "noisy", "zero-displacement", "single", "collinear", "huge-and-tiny"]


def check_physical(est, roi, model, spring_scale_):
    scale = max(np.abs(est.blocks).max(initial=0.0), spring_scale_)
    assert np.all(np.isfinite(est.blocks))
    assert est.min_eigenvalue() >= -1e-12 * scale
    if model == "diag":
        off = est.blocks * (1 - np.eye(roi.dim))
        assert not off.any()


@pytest.mark.parametrize("model", ["diag", "block"])
@pytest.mark.parametrize("case", ROIS, ids=ROI_IDS)
def test_equation_error_stays_psd_on_adversarial_observations(case, model):
    roi, truth, solver, rng = spring_roi(*case, "block")
    for kind in KINDS:
        est = fitted(EquationErrorEstimator(roi, model), adversarial(kind, roi, solver, rng))
        check_physical(est, roi, model, spring_scale(roi))
        if roi.fixed.size:                               # held by its own fixed nodes: K + C must factorise
            probe = top_nodes(roi)[[2]]
            u = RoiSolver(roi, est).solve(nodes=probe, values=np.full((1, roi.dim), 1e-3))
            assert np.all(np.isfinite(u)), kind


@pytest.mark.parametrize("model", ["diag", "block"])
@pytest.mark.parametrize("case", [ROIS[1], ROIS[2]], ids=[ROI_IDS[1], ROI_IDS[2]])
def test_output_error_stays_psd_and_solvable_on_adversarial_observations(case, model):
    roi, truth, solver, rng = spring_roi(*case, "block")
    for kind in KINDS:
        est = fitted(OutputErrorEstimator(roi, model, max_iter=50), adversarial(kind, roi, solver, rng))
        check_physical(est, roi, model, spring_scale(roi))
        probe = top_nodes(roi)[[2]]
        u = RoiSolver(roi, est).solve(nodes=probe, values=np.full((1, roi.dim), 1e-3))
        assert np.all(np.isfinite(u)), kind


@pytest.mark.parametrize("model", ["diag", "block"])
def test_equation_error_is_invariant_to_displacement_scale(model):
    """C is a property of the body: scaling every observation by s changes nothing.

    Powers of two scale floating-point arithmetic exactly, so the answer must not move at all, from
    picometre to kilometre displacements, through rank-deficient and PSD-projected nodes alike."""
    roi, truth, solver, rng = spring_roi(3, "bottom", model)
    obs = palpations(rng, solver, top_nodes(roi)[[0, 5]], 2)       # rank deficient at some nodes, too
    ref = fitted(EquationErrorEstimator(roi, model), obs)
    if model == "block":
        assert ref.meta["rank_deficient_nodes"] and ref.meta["psd_clipped_nodes"]
    for s in (2.0 ** -40, 2.0 ** -20, 2.0 ** 10):
        est = fitted(EquationErrorEstimator(roi, model), [(s * u, m) for u, m in obs])
        assert rel_err(est.blocks, ref.blocks) <= 1e-13, s
        assert est.meta["rank_deficient_nodes"] == ref.meta["rank_deficient_nodes"]
        assert est.meta["psd_clipped_nodes"] == ref.meta["psd_clipped_nodes"]


def fit_misfit(roi, C, obs):
    """Squared mismatch of the observed fields and the ROI model's response to the same probe moves."""
    S = RoiSolver(roi, C)
    return sum(float(np.sum((S.solve(nodes=m, values=u[m]) - u) ** 2)) for u, m in obs)


@pytest.mark.parametrize("model", ["diag", "block"])
def test_output_error_fits_noisy_fields_at_least_as_well_as_equation_error(model):
    """The output-error estimate minimises the displacement misfit; the paper's fit is one candidate."""
    roi, truth, solver, rng = spring_roi(2, "bottom", model)
    obs = adversarial("noisy", roi, solver, rng)
    oe = fitted(OutputErrorEstimator(roi, model), obs)
    ee = fitted(EquationErrorEstimator(roi, model), obs)
    assert fit_misfit(roi, oe, obs) <= fit_misfit(roi, ee, obs) * (1 + 1e-9)
