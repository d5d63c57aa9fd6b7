"""Where to palpate next: candidate probe sites and directions ranked by how much one more palpation there is
expected to reduce the predicted uncertainty of the answers over a target node set.

From the current default estimate and its parameter covariance ``S = L L^T`` (:mod:`.uncertainty`; the
inflation for model error included), linearised:

- **the objective**: reference answers of the two kinds the server gives, each relative to its largest
  displacement: force queries, a unit force along each frame axis at up to ``max_targets`` target nodes spread
  by farthest-point sampling, and palpations, a unit displacement along each frame axis at up to
  ``max_palpations`` skin nodes spread alike (the probe held; 0: force queries only).  Per kind, ``V =
  sum_queries sum_target_nodes |sigma_i|^2 / max |u|^2`` (the predicted variance of its answers over every
  target node); with ``B`` the answers' sensitivities along L's columns at the target nodes, ``V = tr(B^T B)``;
- **one more palpation** at candidate node c in direction g, of the observations' RMS magnitude ``a``,
  observed over the whole ROI with the current noise level ``sigma`` (the fit's residual variance: a
  noise-free fit gives the 1 % resolution floor of :mod:`.fit_quality`; not times the covariance's model-error
  inflation, although a model error that stays would make a new palpation that much less informative: counted
  at the inflated noise the policy's worst error against the grid's at equal count rose from 1.00 to 1.37 x
  on the 2D phantom noise-free, from 1.06 to 1.13 x on the 3D phantom and from 1.08 to 1.16 x on the pelvis,
  ``docs/results.md``): ``A`` its observed field's
  sensitivities along L's columns, ``M = A^T A / sigma^2``, and the expected variance after it ``V' =
  tr(B^T B (I + M)^-1)`` per kind; the ranking is by ``reduction``, the mean over the kinds of ``1 - V' / V``
  (``reduction_forces``, ``reduction_palpations``; a kind with no variance at the targets, None, is left
  out): each kind counts alike, whatever its answers' size (a palpation's answer is normalised at the probe and
  errs less than a force's, 0.03-0.36 x its variance after one palpation on the shipped scenes, so in a plain
  sum of variances the force queries would outweigh them 3-30 x, and force queries alone steer the first
  palpations to one site: on the slender column the held-out palpations then erred up to 3 x the grid's);
- **with the probe force measured**: ``M`` gains the reaction's sensitivities ``A_f^T A_f / sigma_f^2``,
  ``sigma_f = |f| sigma / a`` (the force sensor at the displacement's relative noise);
  ``reduction_with_force``.  ``force_helps`` when it adds more than 10 % of the reduction.

The observed field of a palpation is linear in its direction, so each candidate node costs one palpation
solve and one batched sensitivity solve (d and ``r d`` right-hand sides, r the covariance's rank, at most
the number of parameters); every direction at that node is then a small r x r problem.  A reference
palpation site costs the same, once: where it is also a candidate (by default the first ``max_palpations`` of
the candidates' farthest-point order are the reference sites) its solves serve both.  A reference force site
costs one solve with d and one with ``r d`` right-hand sides.  Memory beside the solver and the padding
dictionary: one site's sensitivities at a time (``r d^2 n`` values), the objective's r x r Gram matrices and
each candidate's ``d^2 r^2`` Gram.  Candidates default to the ROI's skin nodes off the
interface and not held, subsampled to ``max_candidates`` by farthest-point sampling.
"""
from __future__ import annotations

import time

import numpy as np

from ..scene.interactions import distinct_directions
from .roi import RoiSolver
from .uncertainty import PredictiveStd

FORCE_HELPS = 0.1      # the probe force "helps" when it adds this fraction of the displacement-only reduction
REF_PALPATIONS = 8     # reference palpation sites of the objective
DIRECTIONS = {2: [3], 3: [3, 3]}   # the default candidate directions' grid (distinct_directions)


def spread(points: np.ndarray, nodes: np.ndarray, k: int) -> np.ndarray:
    """Up to k of ``nodes`` spread by farthest-point sampling, from the one nearest their centroid."""
    nodes = np.asarray(nodes, np.int64)
    if nodes.size <= k:
        return nodes
    pts = points[nodes]
    chosen = [int(np.argmin(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))]
    dist = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    while len(chosen) < k:
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(pts - pts[chosen[-1]], axis=1))
    return nodes[chosen]


def default_candidates(roi, P, skin: bool = True) -> np.ndarray:
    """The ROI's skin nodes (every node: ``skin`` False) that are neither held nor reached by the compliance
    (``P`` its map from the ROI's DOFs): a probe presses the free skin."""
    nodes = np.asarray(roi.classes["surface"] if skin else np.arange(roi.mesh.n_nodes), np.int64)
    reached = np.unique(np.flatnonzero(np.asarray(abs(P).sum(axis=0)).ravel()) // roi.dim)
    return np.setdiff1d(nodes, np.union1d(roi.fixed, reached))


def probe_scale(est, comp) -> tuple:
    """``(a, sigma)``: the observations' RMS probe displacement (m) and the noise of one observed component
    (m) the fit's residual variance implies (weighted observations: scaled by their median sigma)."""
    groups = list(est._stats.groups.values())
    count = sum(g.count for g in groups)
    a = float(np.sqrt(sum(np.trace(g.G) for g in groups) / max(count, 1)))
    s2 = comp.meta["uncertainty"]["residual_variance"] * est._stats.norm()
    sig = [np.median(g.sigma[g.rows]) for g in groups if g.sigma is not None]
    return a, float(np.sqrt(s2) * (np.median(sig) if sig else 1.0))


def suggest(est, comp, candidates=None, targets=None, directions=None, max_candidates: int = 48,
            max_targets: int = 16, max_palpations: int = REF_PALPATIONS, solver: RoiSolver | None = None) -> dict:
    """The ranking of the module docstring for ``comp``, the last estimate of ``est`` (a
    :class:`~.series_fit.SeriesPaddingEstimator` after :meth:`quality`, so that ``comp.meta['uncertainty']``
    holds the covariance).  candidates / targets: ROI node indices (None: the defaults); directions: (k, d)
    unit vectors (None: the distinct directions of a 3 / 3 x 3 grid).  Returns ``{"objective": sqrt(V / terms)
    of the force queries (their RMS relative sigma over the targets), "objective_palpations" (the same of the
    reference palpations; None without them), "ranking": [{"node", "point" (m), "direction", "reduction",
    "reduction_forces", "reduction_palpations", "reduction_with_force", "force_helps"}, ...] best first,
    "targets", "queries", "palpation_queries", "cost_s"}``; ValueError naming a node outside the ROI or a held
    one."""
    t0 = time.perf_counter()
    roi, d = est.roi, est.roi.dim
    n = roi.mesh.n_nodes
    solver = solver or RoiSolver(roi, comp)
    pred = PredictiveStd.of(solver, est.basis, comp)
    allowed = default_candidates(roi, pred.P, skin=False)
    skin = np.intersect1d(allowed, roi.classes["surface"])
    cand = skin if candidates is None else _nodes(candidates, n, "candidate")
    bad = np.setdiff1d(cand, allowed)
    if bad.size:
        raise ValueError(f"candidate node(s) {bad[:5].tolist()} are held or on the compliance (the ROI's border "
                         f"inside the body): a probe cannot press them")
    cand = spread(roi.mesh.points, cand, max_candidates)
    free = np.setdiff1d(np.arange(n), roi.fixed)
    tgt = free if targets is None else _nodes(targets, n, "target")
    D = distinct_directions(d, DIRECTIONS[d]) if directions is None else np.asarray(directions, float)
    if D.ndim != 2 or D.shape[1] != d or not np.isfinite(D).all() or (np.linalg.norm(D, axis=1) == 0).any():
        raise ValueError(f"directions must be nonzero finite (k, {d}) vectors, got shape {D.shape}")
    D = D / np.linalg.norm(D, axis=1, keepdims=True)
    tgt = np.intersect1d(tgt, free)
    r = pred.L.shape[1]
    blocks = [_force_gram(pred, solver, tgt, spread(roi.mesh.points, tgt, max_targets))]
    palp = spread(roi.mesh.points, skin, int(max_palpations)) if max_palpations > 0 else skin[:0]
    W_palp, per_site = np.zeros((r, r)), []
    is_cand, is_palp = set(cand.tolist()), set(palp.tolist())
    for c in list(cand) + [p for p in palp if p not in is_cand]:          # one unit palpation per site serves both
        U, S = _unit_answers(pred, solver, int(c), palpate=True)          # (d, n, d), (r, d, n, d)
        if c in is_palp:
            B = _relative_rows(S, U, tgt)
            W_palp += B.T @ B
        if c in is_cand:
            A = S.transpose(1, 2, 3, 0).reshape(d, -1, r)                 # per probe component: (n d, r)
            Q = np.einsum("kmi,lmj->klij", A, A)                          # (d, d, r, r)
            R = _probe_rows(solver, S.reshape(-1, n, d), int(c)).reshape(r, d, d).transpose(1, 2, 0)  # (k, f, r)
            per_site.append((int(c), Q, R, _probe_rows(solver, U, int(c))))  # F (d, d): unit component -> force
    if palp.size:
        blocks.append((W_palp, palp.size * d))
    Ws = [W for W, _ in blocks]
    V0 = [float(np.trace(W)) for W in Ws]
    a, sigma = probe_scale(est, comp)
    ranking = []
    for c, Q, R, F in per_site:
        for g in D:
            M = a * a * np.einsum("k,l,klij->ij", g, g, Q) / sigma ** 2
            f = a * g @ F
            Af = a * np.einsum("k,kfr->fr", g, R)
            sf = max(np.linalg.norm(f) * sigma / a, 1e-300)
            red = _reductions(Ws, V0, M)
            red_f = _mean(_reductions(Ws, V0, M + Af.T @ Af / sf ** 2))
            mean = _mean(red)
            ranking.append({"node": int(c), "point": roi.mesh.points[c].tolist(), "direction": g.tolist(),
                            "reduction": mean, "reduction_forces": red[0],
                            "reduction_palpations": red[1] if len(red) > 1 else None, "reduction_with_force": red_f,
                            "force_helps": bool(red_f - mean > FORCE_HELPS * max(mean, 1e-300))})
    ranking.sort(key=lambda e: -e["reduction"])
    objective = [float(np.sqrt(v / max(q * tgt.size, 1))) for v, (_, q) in zip(V0, blocks)]
    return {"objective": objective[0], "objective_palpations": objective[1] if len(objective) > 1 else None,
            "ranking": ranking, "targets": int(tgt.size), "queries": blocks[0][1],
            "palpation_queries": blocks[1][1] if len(blocks) > 1 else 0, "candidates": int(cand.size),
            "probe_m": a, "noise_m": sigma, "rank": r, "cost_s": time.perf_counter() - t0}


def _reductions(Ws: list, V0: list, M: np.ndarray) -> list:
    """Per kind of reference answer, ``1 - tr(W (I + M)^-1) / tr(W)`` (None where the kind has no variance at
    the targets: nothing to reduce)."""
    return [1.0 - _after(W, M) / v if v > 0 else None for W, v in zip(Ws, V0)]


def _mean(reductions: list) -> float:
    """The mean of the kinds that have variance to reduce (0 when none has)."""
    live = [r for r in reductions if r is not None]
    return float(np.mean(live)) if live else 0.0


def _after(W: np.ndarray, M: np.ndarray) -> float:
    """``tr(W (I + M)^-1)`` for PSD W, M (r x r)."""
    r = len(W)
    return float(np.trace(np.linalg.solve(np.eye(r) + 0.5 * (M + M.T), W)))


def _unit_answers(pred, solver, node: int, palpate: bool) -> tuple:
    """``(U, S)``: the answers to a unit palpation (the node held) or a unit force at ``node`` along each frame
    axis, (d, n, d), and their sensitivities along L's columns, (r, d, n, d)."""
    d, n = solver.roi.dim, solver.roi.mesh.n_nodes
    if palpate:
        U = solver.solve(nodes=[node], values=np.eye(d).reshape(d, 1, d))
        return U, pred.sensitivities(U, held=[node])
    F = np.zeros((d, n, d))
    F[:, node] = np.eye(d)
    U = solver.solve(forces=F)
    return U, pred.sensitivities(U)


def _force_gram(pred, solver, targets, sites) -> tuple:
    """``(B^T B, queries)`` of the reference force queries at ``sites`` (:func:`_unit_answers`): B their
    sensitivities at the target nodes (rows) along L's columns, each answer scaled by 1 / its largest
    displacement; summed one site (d answers) at a time, so that at most one site's sensitivities (r d n d
    values) are held."""
    W = np.zeros((pred.L.shape[1],) * 2)
    for node in sites:
        U, S = _unit_answers(pred, solver, int(node), palpate=False)
        B = _relative_rows(S, U, targets)
        W += B.T @ B
    return W, len(sites) * solver.roi.dim


def _relative_rows(S: np.ndarray, U: np.ndarray, targets) -> np.ndarray:
    """Sensitivities S (r, q, n, d) of answers U (q, n, d) at the target nodes, each answer relative to its
    largest displacement: (q * targets * d, r)."""
    scale = 1.0 / np.maximum(np.linalg.norm(U, axis=2).max(axis=1), 1e-300)
    S = S[:, :, targets] * scale[None, :, None, None]
    return S.reshape(S.shape[0], -1).T


def _probe_rows(solver, U: np.ndarray, node: int) -> np.ndarray:
    """``(q, d)``: the probe node's rows of ``(K + C) u`` for every field u of U (q, n, d): its reaction to a
    palpation, and a sensitivity's change of it (the load term ``dC u`` vanishes off the compliance)."""
    d = U.shape[2]
    AU = np.asarray(solver.A @ U.reshape(len(U), -1).T)                   # (n d, q)
    return AU[node * d:(node + 1) * d].T


def _nodes(nodes, n: int, name: str) -> np.ndarray:
    a = np.unique(np.asarray(nodes, np.int64).ravel())
    bad = a[(a < 0) | (a >= n)]
    if bad.size:
        raise ValueError(f"{name} node(s) {bad[:5].tolist()} outside the ROI's {n} nodes")
    return a
