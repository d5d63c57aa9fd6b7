"""Speed against accuracy: ``python -m cbc_ros.bench tradeoff --out DIR [--queries Q]``.

On the 3D phantom, the synthetic pelvis and the slender and stalk bodies, in one run, every model answers the
same needle load, and force queries at sites no observation touched (:func:`force_queries`: 1 mN along each
axis at three skin sites and two interior nodes; ``err_skin_force``, ``err_interior_force``: mean nodal error
over the true field's largest nodal displacement per query, averaged):

- ``full``: the full model (ground truth, :class:`~cbc_ros.core.linalg.solve.LinearSolver` on ``K_full``);
- ``exact C``: the paper's ROI with the exactly condensed compliance (``exact_compliance_matrix``);
- ``cbc <name>``: the ROI with each registered CBC estimator, fitted from the experiments' observation
  palpations (phantom: Table I row ``diff2``; pelvis: the three skin palpations of Table I(B)), and
  ``cbc <default> sparse``: the default estimator's model without the precomputed response matrix, and
  ``cbc <default> + probe force``: the default fitted from the same palpations with the probe's reaction
  force measured too (a force sensor on the probe, noise-free);
- ``conv <name>``: the ROI with each of the paper's conventional boundary conditions;
- ``grown s <bc>``: the paper's ROI grown towards the full model's bounding box by a fraction s (its
  bounding box moves s of the way to the full one; s = 1 is the whole mesh), with a conventional
  condition on the grown ROI's cut faces (its interface nodes): ``fixed`` (held) or ``sliding`` (zero
  displacement normal to the bounding-box face they lie on; interface nodes on no face are held).

The needle (:func:`needle_load` on the paper's ROI; pelvis: the suggested needle, phantom: a vertical
needle from near the ROI's top centre to 60 % of its depth) is scaled so the full model's tip moves
4.5 mm.  Errors are over the paper's ROI nodes only, relative to d0 = the largest true nodal
displacement there (Table I(B)'s normalisation): ``all`` = mean nodal error / d0, ``tip`` = error of
the interpolated tip point / d0.

Costs: set-up = assembly (``stiffness`` of the model's mesh) + factorisation (solver construction) +
estimation (fitting, or the exact condensation); query latency = wall time of one public solve
(``RoiSolver.solve(forces=...)``, ``LinearSolver.solve``) for one force vector, median and p99 over
``--queries`` needle loads (jittered needles, random magnitudes), the models taking turns in blocks of
100 queries (each block after a short warm-up) so that other load on the machine affects all alike.
Two regimes: *new* loads, each query adding a negligible load (1e-9 of the needle's) at two ROI nodes
drawn so that no query repeats another's loaded DOF set, so no cache of earlier queries can answer:
every query is one sparse solve, or, for a ``RoiSolver`` whose response matrix fits its budget
(:data:`~cbc_ros.core.cbc.roi.PRECOMPUTE_BYTES`, built at set-up: every ROI model here, not the full model
nor the larger grown ROIs), one product with the loaded rows of that matrix (the latency used for the
targets, the Pareto front and "cheapest"); and *repeated* loads, the eight needles
of the pool again and again, which ``RoiSolver`` answers from cached response columns from the second
use of a DOF set on (``LinearSolver`` of the full model has no such cache; ``grown 1 fixed`` is the
whole mesh through ``RoiSolver``, the like-for-like reference there); memory = nonzeros and bytes of
the sparse LU factor (L + U, SuperLU, MMD_AT_PLUS_A, symmetric mode; the core's factorisation of 3D
matrices from 3000 DOFs, the supernodal Cholesky, stores fewer: ``bench cholesky``) and bytes of the
precomputed response matrix; its construction counts as factorisation time.

Written to DIR: ``tradeoff.md`` (tables, cheapest model per accuracy target, the two target ratios),
``tradeoff.png`` (error against query latency with the Pareto front) and ``tradeoff.json``.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from cbc_ros.core.cbc.condensation import exact_compliance_matrix
from cbc_ros.core.cbc.registry import DEFAULT, ESTIMATORS
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.fem.assembly import stiffness
from cbc_ros.core.fem.submodel import cells_in_box
from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
from cbc_ros.core.scene.interactions import NEEDLE_TIP_DISPLACEMENT, needle_load
from cbc_ros.core.scene.model import Scene
from cbc_ros.experiments.evaluation import fit, observations, phantom_needle  # noqa: F401  (re-exported)
from cbc_ros.experiments.forces import FORCE_N, interior_sites, spread_sites
from .tradeoff_report import write

TARGETS = (0.05, 0.10, 0.20)          # accuracy targets on the all-node error (fractions of d0)
GROWTH = (0.25, 0.5, 0.75, 1.0)       # fractions of the way from the ROI's bounding box to the full one
SPEEDUP_TARGET, ERROR_RATIO_TARGET = 20.0, 0.6
EQUAL_LATENCY = 1.5                   # "equal latency": conventional models no slower than this x the CBC's
LATENCY_TIE = 1.25                    # "cheapest": latencies within this factor are equal, set-up time decides


def needle_queries(exp, entry, tip, count: int, pool: int = 8, seed: int = 0):
    """The reference needle (scaled, with its truth), a pool of jittered needle force fields (full
    numbering) and ``count`` query magnitudes (query k: pool field k mod pool times scales[k])."""
    roi, full_n = exp.roi, exp.scene.full.n_nodes
    free = np.setdiff1d(np.arange(roi.mesh.n_nodes), roi.fixed)
    to_full = exp.scene.sub.node_map
    rng = np.random.default_rng(seed)
    jitter = 0.02 * np.linalg.norm(tip - entry)
    loads = [needle_load(roi.mesh, free, entry, tip)]
    loads += [needle_load(roi.mesh, free, entry + rng.uniform(-jitter, jitter, 3) * [1, 1, 0],
                          tip + rng.uniform(-jitter, jitter, 3)) for _ in range(pool - 1)]
    fields = []
    for ld in loads:
        F = np.zeros((full_n, 3))
        F[to_full[ld.nodes]] = ld.forces
        fields.append(F)
    unit = exp.roi_part(exp.load(fields[0])[0])
    scale = loads[0].scale_for(unit, NEEDLE_TIP_DISPLACEMENT)
    return {"load": loads[0], "F": scale * fields[0], "truth": scale * unit, "pool": [scale * F for F in fields],
            "scales": rng.uniform(0.5, 1.5, count), "force_N": scale}


def force_queries(exp, observed) -> dict:
    """Force queries at sites no observation touched (:mod:`cbc_ros.experiments.forces`): ``{kind: (F, U)}``
    with 1 mN along each axis at three skin sites spread over the probe surface off the ``observed`` probes
    (``skin``) and at two interior nodes (``interior``): F (q, n_full, d) full numbering, U (q, n_roi, d) truth."""
    roi, d = exp.roi, exp.dim
    skin = spread_sites(roi.mesh.points, np.setdiff1d(exp.probe_surface, observed), 3)
    out = {}
    for kind, nodes in (("skin", skin), ("interior", interior_sites(roi))):
        F = np.zeros((len(nodes) * d, exp.scene.full.n_nodes, d))
        for i, node in enumerate(nodes):
            F[i * d:(i + 1) * d, exp.scene.sub.node_map[node]] = FORCE_N * np.eye(d)
        out[kind] = (F, exp.roi_part(exp.load(F)) if len(F) else np.zeros((0, roi.mesh.n_nodes, d)))
    return out


def force_errors(exp, model, queries) -> dict:
    """``err_<kind>_force``: mean over the queries of the mean nodal error / the true field's max (fractions)."""
    at = _positions(model.nodes_full, exp.scene.sub.node_map)
    out = {}
    for kind, (F, U) in queries.items():
        rel = [np.linalg.norm(model.solve(f[model.nodes_full])[at] - u, axis=1).mean() / np.linalg.norm(u, axis=1).max()
               for f, u in zip(F, U)]
        out[f"err_{kind}_force"] = float(np.mean(rel)) if rel else None
    return out


def factor_memory(A) -> tuple[int, int]:
    """Nonzeros and bytes of the SuperLU factor L + U of the SPD matrix A (the core's SuperLU options)."""
    lu = spla.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                   options={"SymmetricMode": True})
    mats = (lu.L, lu.U)
    return sum(m.nnz for m in mats), sum(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes for m in mats)


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def cut_conditions(roi, kind: str) -> dict:
    """RoiSolver keywords for a conventional condition on the cut faces (interface) of a grown ROI."""
    cut = roi.interface
    if kind == "fixed" or cut.size == 0:
        return {"fixed": [cut]}
    pts = roi.mesh.points
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    tol = 1e-6 * float(np.max(hi - lo))
    normal, on_face = [], np.zeros(len(pts), bool)
    for a in range(roi.dim):
        for end in (lo[a], hi[a]):
            nodes = cut[np.abs(pts[cut, a] - end) <= tol]
            on_face[nodes] = True
            if nodes.size:
                normal.append((nodes, a))
    return {"fixed": [cut[~on_face[cut]]], "normal": normal}


def grown_scene(exp, s: float) -> Scene:
    """The paper's ROI grown a fraction s of the way to the full model's bounding box (s = 1: everything)."""
    full, roi_pts = exp.scene.full, exp.roi.mesh.points
    flo, fhi = full.points.min(axis=0), full.points.max(axis=0)
    lo, hi = roi_pts.min(axis=0), roi_pts.max(axis=0)
    mask = np.asarray(exp.scene.roi_cells, bool) | cells_in_box(full, lo - s * (lo - flo), hi + s * (fhi - hi))
    sc = exp.scene
    return Scene(full, sc.materials, sc.fixed, mask, sc.plane, sc.thickness)


class _Model:
    """One model under test: its solve, the full-node numbers of its nodes, and its costs."""

    def __init__(self, name, kind, solve, nodes_full, setup, memory, meta=None):
        self.name, self.kind, self.solve, self.nodes_full = name, kind, solve, nodes_full
        self.setup, self.memory, self.meta = setup, memory, meta or {}


def _roi_model(name, kind, scene, compliance, bc, assembly_s, estimation_s=0.0, **options):
    roi = scene.roi
    solver, fact = _timed(lambda: RoiSolver(roi, compliance, **bc, **options))
    mem = (*factor_memory(solver.T.T @ solver.A @ solver.T), 0 if solver.response is None else solver.response.nbytes)
    setup = {"assembly": assembly_s, "factorisation": fact, "estimation": estimation_s}
    return _Model(name, kind, lambda F: solver.solve(forces=F), scene.sub.node_map, setup, mem,
                  {"dofs": int(solver.T.shape[1])})


def build_models(exp, estimators, obs=None) -> list:
    """Every model of the module docstring for one experiment scene (``obs``: its observation palpations,
    :func:`observations` when None)."""
    sc, roi = exp.scene, exp.roi
    _, asm_full = _timed(lambda: stiffness(sc.full, sc.materials, sc.plane, sc.thickness))
    sc.K_full  # noqa: B018  (cached; its assembly is timed above)
    fixed = node_dofs(sc.fixed, exp.dim)
    full, fact = _timed(lambda: LinearSolver(sc.K_full, fixed, points=sc.full.points))
    n = sc.full.n_nodes
    models = [_Model("full", "full", lambda F: full.solve(F.ravel())[0].reshape(n, -1), np.arange(n),
                     {"assembly": asm_full, "factorisation": fact, "estimation": 0.0},
                     (*factor_memory(sc.K_full[full.free][:, full.free]), 0), {"dofs": int(full.free.size)})]
    _, asm = _timed(lambda: stiffness(roi.mesh, roi.materials, roi.plane, roi.thickness))
    roi.K  # noqa: B018
    C, est = _timed(lambda: exact_compliance_matrix(sc))
    models.append(_roi_model("exact C", "exact", sc, C, {}, asm, est))
    obs = observations(exp) if obs is None else obs
    for name in estimators:
        C, est = _timed(lambda: fit(exp, name, obs))
        models.append(_roi_model(f"cbc {name}", "cbc", sc, C, {}, asm, est))
        if name == DEFAULT:
            models.append(_roi_model(f"cbc {name} sparse", "cbc", sc, C, {}, asm, est, precompute_bytes=0))
            sensed = [(node, D, *exp.palpate([node], D[:, None, :], reactions=True)) for node, D, *_ in obs]
            C, est = _timed(lambda: fit(exp, name, sensed))
            models.append(_roi_model(f"cbc {name} + probe force", "cbc", sc, C, {}, asm, est))
    for name, bc in exp.baselines.items():
        models.append(_roi_model(f"conv {name}", "conv", sc, None, bc, asm))
    for s in GROWTH:
        g = grown_scene(exp, s)
        _, asm_g = _timed(lambda: stiffness(g.roi.mesh, g.roi.materials, g.roi.plane, g.roi.thickness))
        g.roi.K  # noqa: B018
        for bc in (("fixed",) if g.roi.interface.size == 0 else ("fixed", "sliding")):
            models.append(_roi_model(f"grown {s:g} {bc}", "grown", g, None, cut_conditions(g.roi, bc), asm_g))
    return models


def evaluate(exp, model, needle) -> dict:
    """Costs and errors on the paper's ROI nodes of one model (latency is added by :func:`latencies`)."""
    u = model.solve(needle["F"][model.nodes_full])[_positions(model.nodes_full, exp.scene.sub.node_map)]
    d, load = needle["truth"], needle["load"]
    d0 = float(np.linalg.norm(d, axis=1).max())
    return {"model": model.name, "kind": model.kind, "dofs": model.meta["dofs"],
            "err_all": float(np.linalg.norm(u - d, axis=1).mean()) / d0,
            "err_tip": float(np.linalg.norm(load.at_tip(u) - load.at_tip(d))) / d0,
            **{f"setup_{k}_s": v for k, v in model.setup.items()}, "setup_s": sum(model.setup.values()),
            "factor_nnz": int(model.memory[0]), "factor_bytes": int(model.memory[1]),
            "response_bytes": int(model.memory[2])}


def fresh_pairs(nodes, count: int, seed: int = 1) -> np.ndarray:
    """``count`` distinct unordered pairs of ``nodes`` (count, 2): one per query and warm-up, so that no
    two queries load the same DOF set."""
    rng = np.random.default_rng(seed)
    n = nodes.size
    codes = rng.choice(n * (n - 1) // 2, size=count, replace=False)
    i = (np.floor((1 + np.sqrt(1 + 8 * codes)) / 2)).astype(np.int64)   # codes -> (i > j) pairs
    j = codes - i * (i - 1) // 2
    return np.stack([nodes[i], nodes[j]], axis=1)


def latencies(models, needle, fresh=None, block: int = 100, warmup: int = 3) -> np.ndarray:
    """Seconds (models, queries) of single force-vector solves.  The models take turns in blocks of
    ``block`` consecutive queries (each after ``warmup`` untimed ones), so load from other processes is
    spread over every model alike while each block runs with its own factor warm in the cache, as in a
    server that holds one model.  ``fresh``: (queries + warm-ups, 2) full-model node pairs given a
    1e-9 relative load in their query (new loaded DOF sets: no response-column cache can answer)."""
    pools = [[F[m.nodes_full] for F in needle["pool"]] for m in models]
    scales = needle["scales"]
    lat = np.empty((len(models), scales.size))
    tiny = 1e-9 * np.abs(needle["F"]).max()
    for start in range(0, scales.size, block):
        for i, m in enumerate(models):
            pos = None if fresh is None else _positions(m.nodes_full, fresh)
            for k in range(start - warmup, min(start + block, scales.size)):
                F = pools[i][k % len(pools[i])] * scales[k % scales.size]
                if pos is not None:                     # query k of block b: pair k + warmup (b + 1)
                    F[pos[(start // block + 1) * warmup + k], 2] += tiny
                t0 = time.perf_counter()
                m.solve(F)
                if k >= start:
                    lat[i, k] = time.perf_counter() - t0
    return lat


def _positions(nodes_full, full_nodes):
    """Positions of full-model nodes in a model's node list."""
    where = np.full(int(nodes_full.max()) + 1, -1)
    where[nodes_full] = np.arange(nodes_full.size)
    return where[full_nodes]


def cheapest(rows, target: float):
    """Among rows whose all-node error is at most ``target``: those within ``LATENCY_TIE`` x the smallest
    median query latency (equal to within timing noise: every ROI model with a precomputed response
    matrix answers in the same product time), and of those the one with the least set-up time."""
    ok = [r for r in rows if r["err_all"] <= target]
    if not ok:
        return None
    fastest = min(r["query_median_s"] for r in ok)
    return min((r for r in ok if r["query_median_s"] <= LATENCY_TIE * fastest), key=lambda r: r["setup_s"])


def pareto(rows) -> list:
    """Rows on the error/latency Pareto front, by increasing latency."""
    front, best = [], np.inf
    for r in sorted(rows, key=lambda r: (r["query_median_s"], r["err_all"])):
        if r["err_all"] < best:
            front.append(r)
            best = r["err_all"]
    return front


def targets(rows, default=DEFAULT) -> dict:
    """The issue's two ratios: full / default-CBC median latency, and default-CBC error / best
    conventional error among conventional models (paper ROI or grown) no slower than EQUAL_LATENCY x."""
    by = {r["model"]: r for r in rows}
    cbc, full = by[f"cbc {default}"], by["full"]
    conv = [r for r in rows if r["kind"] in ("conv", "grown")
            and r["query_median_s"] <= EQUAL_LATENCY * cbc["query_median_s"]]
    best = min(conv, key=lambda r: r["err_all"]) if conv else None
    speedup = full["query_median_s"] / cbc["query_median_s"]
    sparse = by.get(f"cbc {default} sparse")
    ratio = cbc["err_all"] / best["err_all"] if best else float("nan")
    return {"default": default, "speedup": speedup, "speedup_met": bool(speedup >= SPEEDUP_TARGET),
            "speedup_sparse": full["query_median_s"] / sparse["query_median_s"] if sparse else float("nan"),
            "best_conventional": best["model"] if best else None, "error_ratio": ratio,
            "error_ratio_met": bool(ratio <= ERROR_RATIO_TARGET)}


def run(scenes, queries: int = 1000, estimators=None, log=print) -> dict:
    """``{scene name: {"rows", "pareto", "cheapest", "targets", "needle"}}`` for (exp, entry, tip) triples."""
    estimators = list(ESTIMATORS) if estimators is None else list(estimators)
    out = {}
    for exp, entry, tip in scenes:
        t0 = time.perf_counter()
        needle = needle_queries(exp, np.asarray(entry, float), np.asarray(tip, float), queries)
        obs = observations(exp)
        models = build_models(exp, estimators, obs)
        sites = force_queries(exp, [node for node, *_ in obs])
        rows = [{**evaluate(exp, m, needle), **force_errors(exp, m, sites)} for m in models]
        roi_free = exp.scene.sub.node_map[np.setdiff1d(np.arange(exp.roi.mesh.n_nodes), exp.roi.fixed)]
        fresh = fresh_pairs(roi_free, queries + 3 * (-(-queries // 100)) + 3)
        for r, lat, rep in zip(rows, latencies(models, needle, fresh), latencies(models, needle)):
            r.update(query_median_s=float(np.median(lat)), query_p99_s=float(np.percentile(lat, 99)), queries=lat.size,
                     query_repeat_median_s=float(np.median(rep)), query_repeat_p99_s=float(np.percentile(rep, 99)))
        out[exp.name] = {"rows": rows, "pareto": [r["model"] for r in pareto(rows)],
                         "cheapest": {f"{t:g}": (c["model"] if (c := cheapest(rows, t)) else None) for t in TARGETS},
                         "latency_tie": LATENCY_TIE,
                         "targets": targets(rows, DEFAULT if DEFAULT in estimators else estimators[0]),
                         "needle": {"entry_m": np.asarray(entry).tolist(), "tip_m": np.asarray(tip).tolist(),
                                    "force_N": needle["force_N"], "nodes": int(needle["load"].nodes.size)},
                         "seconds": time.perf_counter() - t0}
        log(f"tradeoff {exp.name}: {len(rows)} models in {out[exp.name]['seconds']:.1f} s")
    return out


def default_scenes():
    """The 3D phantom, the pelvis and the slender and stalk bodies with their needles (the phantoms' and
    the bodies': vertical, from near the ROI's top centre to 60 % of its depth)."""
    from cbc_ros.experiments.scenes import pelvis, phantom3d, slender, stalk
    ph, pv, sl, st = phantom3d(), pelvis(), slender(), stalk()
    return [(ph, *phantom_needle(ph)), (pv, *(np.asarray(p) for p in pv.meta["needle_m"])),
            (sl, *phantom_needle(sl)), (st, *phantom_needle(st))]


def main(argv=None) -> int:
    """Command-line entry: run both scenes, write the report, table and plot to --out."""
    parser = argparse.ArgumentParser(prog="python -m cbc_ros.bench tradeoff", description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, type=Path, help="directory for tradeoff.md / .png / .json")
    parser.add_argument("--queries", type=int, default=1000, help="needle queries per model (default 1000)")
    args = parser.parse_args(argv)
    if args.queries < 1:
        parser.error("--queries must be >= 1")
    res = run(default_scenes(), args.queries)
    print(write(res, args.out))
    return 0
