"""Query paths at haptic rate: ``python -m cbc_ros.bench queries [--sizes 10 6.667 5] [--out DIR]``.

In process, on the 3D phantom at each mesh size h (10 mm: the shipped scene; ``scenes.phantom3d`` with
finer divisions), with the default estimate (fitted on palpations the ROI answers with its bottom held, as
``bench resolution`` does where the full model is not solved) or a conventional baseline (``--model``).
The loadable set is the ROI's free skin plus a declared needle path (the free nodes within 1.5 h of the
phantom's needle); the response columns (:class:`~cbc_ros.core.cbc.responses.Responses`) are built in
float64 and float32 by one multi-right-hand-side solve of the sparse factor (build time, bytes, peak
traced memory; where the solver also holds the whole response matrix, the time to take its rows instead).
The solve paths (fallback, before) use the sparse factor too.  Per path, ``--queries`` queries at new load
sets (nodes drawn at random; the undeclared interior force and the sparse solve: ``--solves`` distinct
interior nodes each, the solve's never queried before, so that the solver's cache of response columns
per load set answers none of them): median and p99 latency, and the answers' largest difference against
the sparse solve (max |u - u_ref| / max |u_ref| over the first ``--check`` queries; one batch of each batch
path).  The growth exponents are fitted over the sizes run.
"""
from __future__ import annotations

import argparse
import json
import time
import tracemalloc
from pathlib import Path

import numpy as np

from cbc_ros.bench.resolution import _estimate, _roi_observations, phantom_at
from cbc_ros.core.cbc.registry import DEFAULT
from cbc_ros.core.cbc.responses import RESPONSE_BUDGET, Responses, loadable_nodes
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.scene.interactions import needle_load, segment_distance
from cbc_ros.experiments.evaluation import phantom_needle

SIZES_MM = (10.0, 20.0 / 3.0, 5.0)
BATCH = 100
#: issue 21's targets (seconds, bytes) per mesh size (mm)
TARGETS = {5.0: {"full": 0.5e-3, "contact": 0.05e-3, "batch": 20e-3, "build_s": 2.0, "bytes": 256 * 2**20},
           2.5: {"full": 5e-3, "contact": 0.1e-3, "build_s": 30.0, "bytes": 2 * 2**30}}
#: path -> the target key it is held against
TARGET_OF = {"skin force 1 node": "full", "skin force 10 nodes": "full", "contact 1 node": "contact",
             "contact 10 nodes": "contact", "batch 100 full field": "batch"}


def needle_path(exp, h: float) -> np.ndarray:
    """Free ROI nodes within 1.5 h of the phantom's needle shaft: a declared loadable path."""
    entry, tip = phantom_needle(exp)
    free = np.setdiff1d(np.arange(exp.roi.mesh.n_nodes), exp.roi.fixed)
    return free[segment_distance(exp.roi.mesh.points[free], entry, tip) <= 1.5 * h]


def _latency(fn, args) -> dict:
    fn(args[0])                                         # warm-up
    t = []
    for a in args:
        t0 = time.perf_counter()
        fn(a)
        t.append(time.perf_counter() - t0)
    return {"median_s": float(np.median(t)), "p99_s": float(np.percentile(t, 99)), "n": len(t)}


def _rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.abs(a - b).max() / np.abs(b).max())


def _dense(n, d, nodes, f):
    F = np.zeros((n, d))
    np.add.at(F, nodes, f)
    return F


def _build(solver, nodes, dtype, budget):
    """(Responses, traced peak bytes) of a build timed without tracing, then traced once more."""
    R = Responses(solver, nodes, dtype, budget)
    tracemalloc.start()
    Responses(solver, nodes, dtype, budget)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return R, peak


def cases(exp, R, ref_solver, count, solves, seed=0):
    """path -> (function of (responses, one argument), arguments, the sparse answer to an argument)."""
    rng = np.random.default_rng(seed)
    roi, n, d = exp.roi, exp.roi.mesh.n_nodes, exp.roi.dim
    skin = loadable_nodes(roi, "skin")
    sets = lambda k: [rng.choice(skin, min(k, skin.size), replace=False) for _ in range(count)]  # noqa: E731
    f = lambda k: rng.standard_normal((k, d)) * 1e-2                                   # noqa: E731
    one = [(s, f(s.size)) for s in sets(1)]
    ten = [(s, f(s.size)) for s in sets(10)]
    disp = [(s, 1e-3 * f(1)) for s in sets(1)]
    entry, tip = phantom_needle(exp)
    jitter = 0.02 * np.linalg.norm(tip - entry)
    free = np.setdiff1d(np.arange(n), roi.fixed)
    needles = [needle_load(roi.mesh, free, entry + rng.uniform(-jitter, jitter, 3) * [1, 1, 0],
                           tip + rng.uniform(-jitter, jitter, 3)) for _ in range(max(8, count // 25))]
    needles = [(ld.nodes, 1e-2 * ld.forces) for ld in needles] * (count // len(needles) + 1)
    inner = np.setdiff1d(roi.classes["interior"], R.nodes)
    picks = rng.choice(inner, min(2 * solves, inner.size), replace=False)
    off = [(np.array([i]), f(1)) for i in picks[:solves]]
    fresh = [(np.array([i]), f(1)) for i in picks[solves:]]     # never queried before: no cached columns
    batches = [(rng.choice(skin, (BATCH, 1)), rng.standard_normal((BATCH, 1, d)) * 1e-2)
               for _ in range(max(5, count // 20))]
    ref = lambda a: ref_solver.solve(forces=_dense(n, d, *a))                             # noqa: E731
    batch_ref = lambda a: np.stack([ref_solver.solve(forces=_dense(n, d, s, g)) for s, g in zip(*a)])  # noqa: E731
    return {
        "skin force 1 node": (lambda R, a: R.forces(*a), one, ref),
        "skin force 10 nodes": (lambda R, a: R.forces(*a), ten, ref),
        "contact 1 node": (lambda R, a: R.contact(*a), one, lambda a: ref(a)[a[0]]),
        "contact 10 nodes": (lambda R, a: R.contact(*a), ten, lambda a: ref(a)[a[0]]),
        "skin displacement 1 node, field + reaction": (lambda R, a: R.displace(*a)[0], disp,
                                                       lambda a: ref_solver.solve(nodes=a[0], values=a[1])),
        "skin displacement 1 node, reaction only": (
            lambda R, a: R.displace(*a, field=False)[1], disp,
            lambda a: ref_solver.reactions(ref_solver.solve(nodes=a[0], values=a[1]))[a[0]]),
        "needle path force": (lambda R, a: R.forces(*a), needles[:count], ref),
        "undeclared interior force (fallback)": (lambda R, a: R.forces(*a), off, ref),
        "batch 100 full field": (lambda R, a: R.forces(*a), batches, batch_ref),
        "batch 100 contact-only": (lambda R, a: R.contact(*a), batches,
                                   lambda a: batch_ref(a)[np.arange(BATCH)[:, None], a[0]]),
        "sparse solve 1 interior node (before)": (lambda R, a: ref(a), fresh or off, ref),
    }


def run_size(exp, h: float, args, log=print) -> dict:
    """Every figure for one scene (``h`` mm: its mesh size, for the needle path and the targets)."""
    roi = exp.roi
    t0 = time.perf_counter()
    if args.model == DEFAULT:
        C, _, _ = _estimate(exp, DEFAULT, _roi_observations(exp))
        kw = {"compliance": C}
    else:
        kw = exp.baselines[args.model]
    fit_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    solver = RoiSolver(roi, **kw)
    solver_s = time.perf_counter() - t0
    ref = solver if solver.response is None else RoiSolver(roi, **kw, precompute_bytes=0)
    loadable = np.union1d(loadable_nodes(roi, "skin"), needle_path(exp, h * 1e-3))
    row = {"h_mm": h, "roi_nodes": roi.mesh.n_nodes, "roi_dofs": roi.mesh.n_dofs, "loadable_nodes": loadable.size,
           "skin_nodes": int(roi.classes["surface"].size), "model": args.model, "fit_s": fit_s,
           "solver_build_s": solver_s, "dense_response": solver.response is not None, "paths": {}}
    if solver.response is not None:            # what a server with the whole response matrix does: its rows
        row["columns_from_dense_response_s"] = Responses(solver, loadable, budget=args.budget).build_s
    built = {}
    for dtype in ("float64", "float32"):       # one multi-right-hand-side solve of the sparse factor
        built[dtype], peak = _build(ref, loadable, dtype, args.budget)
        row[dtype] = {"build_s": built[dtype].build_s, "bytes": built[dtype].nbytes, "peak_traced_bytes": peak}
    R64, R32 = built["float64"], built["float32"]
    log(f"h = {h:.3g} mm: {roi.mesh.n_dofs} DOFs, {loadable.size} loadable nodes, columns "
        f"{R64.nbytes / 2**20:.1f} MiB in {R64.build_s:.2f} s", flush=True)
    for name, (fn, qs, answer) in cases(exp, R64, ref, args.queries, args.solves).items():
        lat = _latency(lambda a: fn(R64, a), qs)
        refs = [answer(a) for a in qs[:1 if name.startswith("batch") else args.check]]
        lat["max_rel_diff"] = max(_rel(fn(R64, a), r) for a, r in zip(qs, refs))
        lat["max_rel_diff_float32"] = max(_rel(fn(R32, a), r) for a, r in zip(qs, refs))
        row["paths"][name] = lat
        log(f"  {name:<44} {lat['median_s'] * 1e3:8.4f} ms  p99 {lat['p99_s'] * 1e3:8.4f} ms  "
            f"diff {lat['max_rel_diff']:.1e} (float32 {lat['max_rel_diff_float32']:.1e})", flush=True)
    row["counts"] = dict(R64.counts)
    row["targets"] = check_targets(row)
    return row


def check_targets(row) -> dict:
    """Target name -> (measured, target, met) for the sizes issue 21 names."""
    t = TARGETS.get(round(row["h_mm"], 3))
    if t is None:
        return {}
    out = {p: (row["paths"][p]["median_s"], t[k], row["paths"][p]["median_s"] <= t[k])
           for p, k in TARGET_OF.items() if k in t}
    out["columns build"] = (row["float64"]["build_s"], t["build_s"], row["float64"]["build_s"] <= t["build_s"])
    peak = max(row["float64"]["bytes"], row["float64"]["peak_traced_bytes"])
    out["columns memory"] = (peak, t["bytes"], peak <= t["bytes"])
    return out


def exponents(rows) -> dict:
    """p of cost ~ (ROI DOFs)^p, least squares over the sizes run (three or more)."""
    if len(rows) < 3:
        return {}
    x = np.log([r["roi_dofs"] for r in rows])
    keys = {"columns build": lambda r: r["float64"]["build_s"], "columns bytes": lambda r: r["float64"]["bytes"],
            **{p: (lambda r, p=p: r["paths"][p]["median_s"]) for p in ("skin force 10 nodes", "contact 1 node",
                                                                        "batch 100 full field",
                                                                        "undeclared interior force (fallback)")}}
    return {k: float(np.polyfit(x, np.log([f(r) for r in rows]), 1)[0]) for k, f in keys.items()}


def report(rows, expo, command: str) -> str:
    """The Markdown page of a run."""
    lines = [f"# Query paths: `{command}`", "", "In process, single-threaded BLAS; latencies in ms (median / p99); "
             "diff: max |u - u_sparse| / max |u_sparse| (float64 columns; float32 in brackets).", "",
             "| h (mm) | ROI DOFs | loadable nodes | columns float64 (MiB) | build (s) | traced peak (MiB) | "
             "float32 (MiB) | build (s) | solver build (s) |", "|" + "---|" * 9]
    for r in rows:
        a, b = r["float64"], r["float32"]
        lines.append(f"| {r['h_mm']:.3g} | {r['roi_dofs']} | {r['loadable_nodes']} | {a['bytes'] / 2**20:.1f} | "
                     f"{a['build_s']:.3f} | {a['peak_traced_bytes'] / 2**20:.1f} | {b['bytes'] / 2**20:.1f} | "
                     f"{b['build_s']:.3f} | {r['solver_build_s']:.2f} |")
    lines += [f"\nAt {r['h_mm']:.3g} mm the solver holds the whole response matrix: taking the columns from its rows "
              f"takes {r['columns_from_dense_response_s'] * 1e3:.2f} ms." for r in rows
              if "columns_from_dense_response_s" in r]
    lines += ["", "| path | " + " | ".join(f"{r['h_mm']:.3g} mm" for r in rows) + " |", "|" + "---|" * (len(rows) + 1)]
    for p in rows[0]["paths"]:
        cells = [f"{x['median_s'] * 1e3:.4f} / {x['p99_s'] * 1e3:.4f}, diff {x['max_rel_diff']:.0e} "
                 f"[{x['max_rel_diff_float32']:.0e}]" for x in (r["paths"][p] for r in rows)]
        lines.append(f"| {p} | " + " | ".join(cells) + " |")
    for r in rows:
        if r["targets"]:
            lines += ["", f"Targets at {r['h_mm']:.3g} mm (issue 21):", "", "| what | measured | target | met |",
                      "|---|---|---|---|"]
            for k, (got, want, ok) in r["targets"].items():
                unit = (lambda v: f"{v / 2**20:.0f} MiB") if "memory" in k else (lambda v: f"{v * 1e3:.4g} ms")
                lines.append(f"| {k} | {unit(got)} | {unit(want)} | {'yes' if ok else 'no'} |")
    if expo:
        lines += ["", "Growth exponents p (cost ~ ROI DOFs^p, least squares over the sizes):", "",
                  "| " + " | ".join(expo) + " |", "|" + "---|" * len(expo),
                  "| " + " | ".join(f"{v:.2f}" for v in expo.values()) + " |"]
    return "\n".join(lines) + "\n"


def parse_args(argv=None) -> argparse.Namespace:
    """The benchmark's options (``--help`` lists them)."""
    p = argparse.ArgumentParser(prog="python -m cbc_ros.bench queries", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="queries", help="output directory")
    p.add_argument("--sizes", type=float, nargs="+", default=list(SIZES_MM), help="phantom mesh sizes (mm)")
    p.add_argument("--model", default=DEFAULT, help=f"'{DEFAULT}' (fitted) or a phantom baseline ('bottom', 'all fix')")
    p.add_argument("--queries", type=int, default=500, help="queries per path")
    p.add_argument("--solves", type=int, default=30, help="queries of the solve paths")
    p.add_argument("--check", type=int, default=5, help="queries per path checked against the sparse solve")
    p.add_argument("--budget", type=int, default=2 * RESPONSE_BUDGET,
                   help="bytes allowed for the columns (default 2 GiB, issue 21's limit at 2.5 mm)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    """Parse options, run every size, write queries.json and queries.md to --out."""
    args = parse_args(argv)
    rows = [run_size(phantom_at(h), h, args) for h in sorted(args.sizes, reverse=True)]
    return write(rows, "python -m cbc_ros.bench queries " + " ".join(argv if argv is not None else []), Path(args.out))


def write(rows, command: str, out: Path) -> int:
    """queries.json and queries.md in ``out``; prints the Markdown."""
    expo = exponents(rows)
    out.mkdir(parents=True, exist_ok=True)
    (out / "queries.json").write_text(json.dumps({"command": command, "rows": rows, "exponents": expo}, indent=1))
    md = report(rows, expo, command)
    (out / "queries.md").write_text(md)
    print(md)
    return 0
