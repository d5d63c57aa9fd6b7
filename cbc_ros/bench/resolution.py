"""The models at real resolution: ``python -m cbc_ros.bench resolution --out DIR [--sizes ...]``.

The 3D phantom (same body, same 60 x 60 x 80 mm ROI) meshed at ``--sizes`` h (mm; the ROI box must be
whole cells: 10, 6.67, 5, 4, 3.33, 2.5 mm), and the synthetic pelvis at its shipped and, where
``meshes/pelvis_fine.vtu`` exists, its refined resolution.  Per scene and model:

- *estimate*: wall time (the updates and the first fit, timed directly; *refit*: the fit after one more
  observation) and peak memory added (RSS high-water mark of a forked worker above its RSS at the
  start) of the estimator's fit from the observations: phantom, one top-surface probe with the 2 x 2
  palpation directions of Table I; pelvis, the three skin palpations of ``bench tradeoff``;
- *build*: construction of the ROI model (``RoiSolver``) with the estimate or the baseline's conditions;
- *query*: one force query (``RoiSolver.solve(forces=...)``) at a node load; *new*: every query at a node
  not loaded before (median of ``--queries``), *repeated*: one load set again and again (median);
- *error*: the paper's delta (percent of d0) of the diff1-like evaluation (the same palpations at another
  top-surface probe; phantom only), and for the needle (phantom: the deep vertical needle of ``bench
  tradeoff``, pelvis: the suggested needle) the mean nodal error and the tip error, percent of the
  largest true displacement, and force queries at unobserved skin and interior sites (``bench tradeoff``'s
  :func:`~.tradeoff.force_queries`: mean nodal error / the true field's largest nodal displacement);
  only where the full model was solved (``--full-max-dofs``).

An estimator is skipped at a size where its estimate time, extrapolated from the two smaller sizes, would
exceed ``--step-limit`` seconds.  Exponents: least-squares slopes of log(cost) on log(ROI DOFs) over the
phantom sizes.  Writes ``resolution.json``, ``resolution.md`` and ``resolution.png`` to DIR.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import time
from pathlib import Path

import numpy as np

from cbc_ros.core.cbc.registry import DEFAULT, ESTIMATORS, make_estimator
from cbc_ros.core.cbc.roi import RoiSolver, delta
from cbc_ros.experiments import scenes
from cbc_ros.experiments.evaluation import palpation_rows
from cbc_ros.resources import resolve_mesh
from .tradeoff import force_queries, needle_queries, observations, phantom_needle

SIZES_MM = (10.0, 20.0 / 3.0, 5.0, 4.0)
BODY_MM, ROI_LO_MM = (140.0, 140.0, 160.0), (40.0, 40.0, 80.0)


def phantom_at(h_mm: float):
    """The 3D phantom at mesh size h (mm): same body and ROI box; ValueError if the box is not whole cells."""
    div = [round(L / h_mm) for L in BODY_MM]
    if any(abs(L / h_mm - d) > 0.01 or abs(lo / h_mm - round(lo / h_mm)) > 0.01
           for d, L, lo in zip(div, BODY_MM, ROI_LO_MM)):
        raise ValueError(f"h = {h_mm} mm does not divide the phantom's body and ROI box into whole cells")
    return scenes.phantom3d(divisions=tuple(div))


def _rss_mib() -> float:
    with open("/proc/self/status") as fh:
        line = next(x for x in fh if x.startswith("VmRSS"))
    return int(line.split()[1]) / 1024.0


def _in_worker(fn):
    """``fn()`` in a forked process: ``(result, seconds, peak MiB added)``; exceptions come back as text."""
    ctx = mp.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)

    def run():
        start = _rss_mib()
        try:
            t0 = time.perf_counter()
            out = fn()
            sec = time.perf_counter() - t0
            send.send((out, sec, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0 - start, None))
        except Exception as exc:                       # reported in the table, the benchmark goes on
            send.send((None, 0.0, 0.0, f"{type(exc).__name__}: {exc}"))

    proc = ctx.Process(target=run)
    proc.start()
    out = recv.recv()
    proc.join()
    return out


def _query_times(solver, nodes, d, count, rng):
    """Medians (s) of single node-load force queries at new and at one repeated load set."""
    n = solver.roi.mesh.n_nodes
    picks = rng.choice(nodes, size=min(count, nodes.size), replace=False)
    new, rep = [], []
    for node in picks:
        F = np.zeros((n, d))
        F[node, -1] = -1e-3
        t0 = time.perf_counter()
        solver.solve(forces=F)
        new.append(time.perf_counter() - t0)
    F = np.zeros((n, d))
    F[picks[0], -1] = -1e-3
    for _ in range(count):
        t0 = time.perf_counter()
        solver.solve(forces=F)
        rep.append(time.perf_counter() - t0)
    return float(np.median(new)), float(np.median(rep[1:] or rep))


def _errors(exp, solver, truth):
    out = {}
    if truth.get("eval") is not None:
        node, D, U = truth["eval"]
        u = solver.solve(nodes=[node], values=D[:, None, :])
        out["err_diff1_pct"] = 100 * float(np.mean([delta(u[k], U[k], exp.d0) for k in range(len(D))]))
    if truth.get("needle") is not None:
        nd = truth["needle"]
        u = solver.solve(forces=nd["F"][exp.scene.sub.node_map])
        d0 = float(np.linalg.norm(nd["truth"], axis=1).max())
        out["err_needle_pct"] = 100 * float(np.linalg.norm(u - nd["truth"], axis=1).mean()) / d0
        out["err_tip_pct"] = 100 * float(np.linalg.norm(nd["load"].at_tip(u) - nd["load"].at_tip(nd["truth"]))) / d0
    for kind, (F, U) in (truth.get("forces") or {}).items():      # force queries at unobserved sites
        if len(F):
            V = solver.solve(forces=F[:, exp.scene.sub.node_map])
            rel = np.linalg.norm(V - U, axis=2).mean(axis=1) / np.linalg.norm(U, axis=2).max(axis=1)
            out[f"err_{kind}_force_pct"] = 100 * float(np.mean(rel))
    return out


def _roi_observations(exp):
    """Stand-in observations where the full model is not solved (costs only, no errors): the same probe and
    palpations answered by the ROI itself with its bottom face held."""
    rows = palpation_rows(_Unsolved(exp), (2, 2), (2, 2), ("diff1",))
    return rows["diff1"]["obs"]


class _Unsolved:
    """An experiment scene whose palpations the ROI model answers (``bottom`` held) instead of the full one."""

    def __init__(self, exp):
        self._exp = exp
        self._solver = RoiSolver(exp.roi, **exp.baselines["bottom"])

    def __getattr__(self, name):
        return getattr(self._exp, name)

    def palpate(self, roi_nodes, values):
        return self._solver.solve(nodes=roi_nodes, values=values)


def _truth(exp, full_max_dofs):
    """Observations and, where the full model is affordable, the reference answers."""
    solvable = exp.scene.full.n_dofs <= full_max_dofs
    t0 = time.perf_counter()
    if not solvable and exp.name != "pelvis":
        return {"obs": _roi_observations(exp), "eval": None, "needle": None, "full_s": None}
    if exp.name == "pelvis":
        obs = observations(exp) if solvable else None
        entry, tip = (np.asarray(p) for p in exp.meta["needle_m"])
        ev = None
    else:
        rows = palpation_rows(exp, (2, 2), (2, 2), ("diff1",)) if solvable else None
        obs, ev = (rows["diff1"]["obs"], rows["diff1"]["eval"]) if rows else (None, None)
        entry, tip = phantom_needle(exp)
    needle = needle_queries(exp, entry, tip, 1) if solvable else None
    sites = force_queries(exp, [node for node, *_ in obs]) if solvable and obs else None
    return {"obs": obs, "eval": ev, "needle": needle, "forces": sites, "full_s": time.perf_counter() - t0}


def run_scene(exp, label, estimators, args, history):
    """Rows for one scene: every estimator (skipped where extrapolation says too slow) and baseline."""
    roi = exp.roi
    truth = _truth(exp, args.full_max_dofs)
    base = {"scene": label, "roi_nodes": roi.mesh.n_nodes, "roi_dofs": roi.mesh.n_dofs,
            "interface_nodes": int(roi.interface.size), "full_dofs": exp.scene.full.n_dofs,
            "full_solve_s": truth["full_s"]}
    rows = []
    if truth["obs"] is None:
        print(f"  {label}: full model ({exp.scene.full.n_dofs} DOFs) above --full-max-dofs: no observations", flush=True)
        return rows
    if truth["full_s"] is None:
        print(f"  {label}: full model ({exp.scene.full.n_dofs} DOFs) above --full-max-dofs: costs only, "
              "observations from the ROI with its bottom held", flush=True)
    models = [(name, None) for name in estimators] + list(exp.baselines.items())
    for name, bc in models:
        kind = "baseline" if bc is not None else "estimator"
        row = dict(base, model=name, kind=kind)
        if kind == "estimator" and _too_slow(history.get(name, []), roi.mesh.n_dofs, args.step_limit):
            rows.append(dict(row, skipped="extrapolated estimate time above --step-limit"))
            continue

        def work():
            C, estimate, refit = _estimate(exp, name, truth["obs"]) if bc is None else (None, None, None)
            t1 = time.perf_counter()
            solver = RoiSolver(roi, C, **(bc or {}))
            build = time.perf_counter() - t1
            new, rep = _query_times(solver, roi.classes["interior"], roi.dim, args.queries, np.random.default_rng(0))
            return {"build_s": build, "query_new_s": new, "query_repeated_s": rep, **_errors(exp, solver, truth),
                    "estimate_s": estimate, "refit_s": refit,
                    "converged": None if C is None else C.meta.get("converged"),
                    "iterations": None if C is None else C.meta.get("iterations")}

        out, sec, mib, err = _in_worker(work)
        if err:
            rows.append(dict(row, error=err))
            continue
        row.update(out, total_s=sec, peak_mib=mib)
        if kind == "estimator":
            history.setdefault(name, []).append((roi.mesh.n_dofs, row["estimate_s"]))
        rows.append(row)
        fit = "" if row["estimate_s"] is None else f"estimate {row['estimate_s']:.2f} s, "
        print(f"  {label} {name}: {fit}build {row['build_s']:.2f} s, query "
              f"{1e3 * row['query_new_s']:.2f} ms, +{mib:.0f} MiB, "
              f"{ {k: round(v, 2) for k, v in row.items() if k.startswith('err_')} }", flush=True)
    return rows


def _estimate(exp, name, observations):
    """The estimate from ``observations``, the seconds it took (updates and the first fit, the padding
    basis included), and those of a refit after one more observation (what a running estimator node
    spends per new scan: the basis and the per-probe reductions are kept)."""
    t0 = time.perf_counter()
    est = make_estimator(name, exp.roi)
    for node, _, U in observations:
        for u in U:
            est.update(u, [node])
    C = est.estimate()
    first = time.perf_counter() - t0
    node, _, U = observations[-1]
    est.update(U[-1], [node])
    t0 = time.perf_counter()
    est.estimate()
    return C, first, time.perf_counter() - t0


def _too_slow(points, dofs, limit) -> bool:
    if len(points) < 2:
        return False
    (n0, t0), (n1, t1) = points[-2:]
    p = np.log(max(t1, 1e-3) / max(t0, 1e-3)) / np.log(n1 / n0) if n1 != n0 else 1.0
    return t1 * (dofs / n1) ** max(p, 1.0) > limit


def exponents(rows) -> dict:
    """Slopes of log(estimate s), log(peak MiB), log(build s), log(new query s) against log(ROI DOFs)."""
    out = {}
    for model in sorted({r["model"] for r in rows}):
        sel = [r for r in rows if r["model"] == model and r["scene"].startswith("phantom") and "build_s" in r]
        slopes = {}
        for key in ("estimate_s", "peak_mib", "build_s", "query_new_s"):
            pts = [(r["roi_dofs"], r[key]) for r in sel if r.get(key) is not None]
            if len(pts) >= 3:
                dofs, cost = np.array(pts, float).T
                slopes[key] = float(np.polyfit(np.log(dofs), np.log(np.maximum(cost, 1e-6)), 1)[0])
        if slopes:
            out[model] = slopes
    return out


def write(rows, expo, out: Path, argv) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "resolution.json").write_text(json.dumps({"command": "python -m cbc_ros.bench resolution " + " ".join(argv),
                                                     "rows": rows, "exponents": expo}, indent=1))
    cols = ["scene", "roi_nodes", "interface_nodes", "model", "estimate_s", "refit_s", "peak_mib", "build_s",
            "query_new_s",
            "query_repeated_s", "err_diff1_pct", "err_needle_pct", "err_tip_pct", "err_skin_force_pct",
            "err_interior_force_pct"]
    fmt = {"estimate_s": "{:.2f}", "refit_s": "{:.2f}", "peak_mib": "{:.0f}", "build_s": "{:.2f}", "query_new_s": "{:.2e}",
           "query_repeated_s": "{:.2e}", "err_diff1_pct": "{:.2f}", "err_needle_pct": "{:.2f}", "err_tip_pct": "{:.2f}",
           "err_skin_force_pct": "{:.2f}", "err_interior_force_pct": "{:.2f}"}
    lines = [f"# Resolution: `python -m cbc_ros.bench resolution {' '.join(argv)}`", "",
             "| " + " | ".join(cols) + " | note |", "|" + "---|" * (len(cols) + 1)]
    for r in rows:
        cells = [fmt.get(c, "{}").format(r[c]) if r.get(c) is not None else "" for c in cols]
        lines.append("| " + " | ".join(cells) + f" | {r.get('skipped') or r.get('error') or ''} |")
    lines += ["", "Exponents p of cost ~ (ROI DOFs)^p over the phantom sizes:", "",
              "| model | estimate | peak memory | build | new query |", "|---|---|---|---|---|"]
    cell = lambda e, k: f"{e[k]:.2f}" if k in e else ""                              # noqa: E731
    lines += [f"| {m} | " + " | ".join(cell(e, k) for k in ("estimate_s", "peak_mib", "build_s", "query_new_s")) + " |"
              for m, e in expo.items()]
    (out / "resolution.md").write_text("\n".join(lines) + "\n")
    _plot(rows, out / "resolution.png")


def _plot(rows, path):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for model in sorted({r["model"] for r in rows}):
        sel = [r for r in rows if r["model"] == model and r["scene"].startswith("phantom") and "build_s" in r]
        for ax, key in zip(axes, ("estimate_s", "peak_mib", "query_new_s")):
            pts = [(r["roi_dofs"], max(r[key], 1e-6)) for r in sel if r.get(key) is not None]
            if pts:
                ax.loglog(*zip(*pts), "o-", label=model)
    for ax, title in zip(axes, ("estimate (s)", "peak memory added (MiB)", "force query, new load set (s)")):
        ax.set_xlabel("ROI DOFs")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    """Parse options, run every scene, write the results."""
    p = argparse.ArgumentParser(prog="python -m cbc_ros.bench resolution", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="resolution")
    p.add_argument("--sizes", type=float, nargs="+", default=list(SIZES_MM), help="phantom mesh sizes (mm)")
    p.add_argument("--estimators", nargs="+", default=sorted(ESTIMATORS))
    p.add_argument("--queries", type=int, default=20)
    p.add_argument("--step-limit", type=float, default=600.0)
    p.add_argument("--full-max-dofs", type=int, default=400_000)
    p.add_argument("--no-pelvis", action="store_true")
    args = p.parse_args(argv)
    estimators = [DEFAULT] + [e for e in args.estimators if e != DEFAULT]
    rows, history = [], {}
    for h in sorted(args.sizes, reverse=True):
        print(f"phantom h = {h:.3g} mm", flush=True)
        rows += run_scene(phantom_at(h), f"phantom {h:.3g} mm", estimators, args, history)
    if not args.no_pelvis:
        try:
            fine = [("pelvis fine", resolve_mesh("pelvis_fine.vtu"))]
        except FileNotFoundError:
            fine = []
        for label, path in [("pelvis", None)] + fine:
            print(label, flush=True)
            rows += run_scene(scenes.pelvis(mesh_path=path), label, estimators, args, {})
    expo = exponents(rows)
    write(rows, expo, Path(args.out), list(argv) if argv is not None else [])
    print(json.dumps(expo, indent=1))
    return 0
