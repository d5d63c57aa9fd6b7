"""The cost of the predictive uncertainty in the server: ``python -m cbc_ros.bench uncertainty [--scenes ...]
[--queries 50] [--out DIR]``.

In process, on shipped scenes, with the default estimate fitted on the full model's palpations at the
paper's ``diff2`` probes (three probe nodes, 3 x 3 directions in 3D, 3 in 2D): the fit-quality report with
leave-one-probe-out that ``publish_uncertainty`` runs before each estimate is published, the
:class:`~cbc_ros.core.cbc.uncertainty.PredictiveStd` the server's ``uncertainty`` builds per model, and per
query (``--queries`` at random skin nodes, median and p99 in ms) the answer the server gives today (a force
or a palpation at one skin node from the response columns, a batch of 10 force cases, a one-node contact
force) against the same answer with its sigma (:meth:`PredictiveStd.std`,
:func:`~cbc_ros.core.cbc.cases.answer_with_std`); and the ranking of where to palpate next
(:func:`~cbc_ros.core.cbc.suggest.suggest`, the estimator's ``~/suggest``, defaults; median of 3) with its
reference palpations and by force queries alone (``max_palpations=0``).  Single-threaded BLAS (the dispatcher
sets it).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from cbc_ros.bench.queries import _latency
from cbc_ros.core.cbc.cases import LoadCases, answer, answer_with_std
from cbc_ros.core.cbc.registry import DEFAULT
from cbc_ros.core.cbc.responses import Responses
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.cbc.suggest import REF_PALPATIONS, suggest
from cbc_ros.core.cbc.uncertainty import PredictiveStd
from cbc_ros.experiments import scenes
from cbc_ros.experiments.evaluation import fed, palpation_rows
from cbc_ros.experiments.probes import OBS_DIRECTIONS

SCENES = ("phantom2d", "phantom3d", "pelvis", "slender")
BATCH = 10
RANKINGS = 3           # rankings timed per setting (median)


def _ms(fn, args) -> dict:
    """:func:`~cbc_ros.bench.queries._latency` in ms."""
    lat = _latency(fn, args)
    return {"median_ms": 1e3 * lat["median_s"], "p99_ms": 1e3 * lat["p99_s"]}


def fitted(exp):
    """The default estimate of the ``diff2`` palpations, the estimator, and its report's seconds."""
    obs = palpation_rows(exp, OBS_DIRECTIONS[exp.dim], OBS_DIRECTIONS[exp.dim], ("diff2",))["diff2"]["obs"]
    est = fed(exp, DEFAULT, obs)
    comp = est.estimate()
    t0 = time.perf_counter()
    est.quality(comp, lopo=True)
    return comp, est, time.perf_counter() - t0


def run_scene(name: str, n_queries: int, seed: int = 0) -> dict:
    """One scene's row (module docstring)."""
    exp = getattr(scenes, name)()
    roi, d = exp.roi, exp.dim
    comp, est, quality_s = fitted(exp)
    t0 = time.perf_counter()
    solver = RoiSolver(roi, comp)
    responses = Responses(solver, "skin")
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    spread = PredictiveStd.of(solver, est.basis, comp)
    spread_s = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    skin = roi.classes["surface"]
    nodes = rng.choice(skin, n_queries)
    f = rng.normal(scale=0.01, size=(n_queries, d))
    g = rng.normal(scale=exp.d0, size=(n_queries, d))
    n = roi.mesh.n_nodes

    def force(i):
        F = np.zeros((n, d))
        F[nodes[i]] = f[i]
        return responses.solve(F)

    def batch(i):
        k = np.arange(i, i + BATCH) % n_queries
        return LoadCases("force", nodes[k], f[k], np.arange(BATCH), BATCH)

    def contact(i):
        return LoadCases("force", nodes[[i]], f[[i]], np.zeros(1, np.int64), 1)

    def palpate(i):
        return responses.displace(nodes[[i]], g[[i]])[0]

    idx = list(range(n_queries))
    paths = {
        "force, 1 skin node": (_ms(force, idx), _ms(lambda i: spread.std(force(i)), idx)),
        "palpation, 1 skin node": (_ms(palpate, idx), _ms(lambda i: spread.std(palpate(i), nodes[[i]]), idx)),
        f"batch, {BATCH} force cases": (
            _ms(lambda i: answer(solver, responses, batch(i), False), idx),
            _ms(lambda i: answer_with_std(solver, responses, spread, batch(i), False), idx)),
        "contact, 1 skin node": (_ms(lambda i: responses.contact_one(int(nodes[i]), tuple(f[i])), idx),
                                 _ms(lambda i: answer_with_std(solver, responses, spread, contact(i), True), idx)),
    }
    return {"scene": name, "nodes": n, "dim": d, "selected": comp.meta.get("selected"),
            "parameters": int(spread.sens.size), "directions": int(spread.L.shape[1]),
            "quality_s": quality_s, "model_build_s": build_s, "spread_build_s": spread_s,
            "paths": {k: {"plain": a, "sigma": b} for k, (a, b) in paths.items()},
            "suggest": ranking_cost(est, comp, solver)}


def ranking_cost(est, comp, solver) -> dict:
    """Seconds of one :func:`suggest` (median of :data:`RANKINGS`), with the default reference palpations and
    without, interleaved so that both see the machine alike."""
    times, out = {REF_PALPATIONS: [], 0: []}, None
    for _ in range(RANKINGS):
        for m in times:
            t0 = time.perf_counter()
            out = suggest(est, comp, max_palpations=m, solver=solver)
            times[m].append(time.perf_counter() - t0)
    return {"candidates": out["candidates"], "reference_palpations": REF_PALPATIONS,
            "with_palpations_s": float(np.median(times[REF_PALPATIONS])), "forces_only_s": float(np.median(times[0]))}


def report(rows, command: str) -> str:
    """The Markdown table of the rows."""
    lines = [f"Measured with `{command}` (in process, one thread; median / p99 ms over the queries).", "",
             "| scene | nodes | model | parameters | report before publishing (s) | spread build (s) | query | "
             "plain (ms) | with sigma (ms) | extra (ms) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for k, (path, t) in enumerate(r["paths"].items()):
            head = (f"| {r['scene']} | {r['nodes']} | {r['selected']} | {r['parameters']} | {r['quality_s']:.2f} | "
                    f"{r['spread_build_s']:.3f} |") if k == 0 else "| | | | | | |"
            a, b = t["plain"], t["sigma"]
            lines.append(f"{head} {path} | {a['median_ms']:.3f} / {a['p99_ms']:.3f} | {b['median_ms']:.3f} / "
                         f"{b['p99_ms']:.3f} | {b['median_ms'] - a['median_ms']:.3f} |")
    lines += ["", f"Where to palpate next (`suggest`, median of {RANKINGS}):", "",
              "| scene | candidates | reference palpations | ranking (s) | by forces alone (s) | ratio |",
              "|---|---|---|---|---|---|"]
    for r in rows:
        c = r["suggest"]
        lines.append(f"| {r['scene']} | {c['candidates']} | {c['reference_palpations']} | "
                     f"{c['with_palpations_s']:.2f} | {c['forces_only_s']:.2f} | "
                     f"{c['with_palpations_s'] / c['forces_only_s']:.2f} |")
    return "\n".join(lines) + "\n"


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="python -m cbc_ros.bench uncertainty", description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=("phantom2d", "phantom3d", "pelvis",
                                                                           "slender", "stalk"))
    ap.add_argument("--queries", type=int, default=50)
    ap.add_argument("--out", default="", help="directory for uncertainty.json and uncertainty.md ('': print only)")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    """Run every scene, print the table (and write it to --out)."""
    args = parse_args(argv)
    rows = [run_scene(s, args.queries) for s in args.scenes]
    command = "python -m cbc_ros.bench uncertainty " + " ".join(argv if argv is not None else [])
    md = report(rows, command.strip())
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "uncertainty.json").write_text(json.dumps({"command": command, "rows": rows}, indent=1))
        (out / "uncertainty.md").write_text(md)
    print(md)
    return 0
