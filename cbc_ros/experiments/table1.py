"""Table I: (A) palpation on the 2D and 3D phantoms, (B) needle insertion in the synthetic pelvis.

(A) For each row (same / diff1 / diff2) the conventional baselines and every estimator, fitted from
noise-free observations and from ``trials`` noisy draws (SNR ``snr``), are scored by the paper's delta
averaged over the evaluation palpations.  (B) Three palpations of the perineal skin (along +z, the
inward normal, magnitude 0.3 % of the model's height) inside the ROI, at the skin nodes nearest to a
circle of radius 1/3 of the ROI's smaller horizontal extent around the needle entry (skipping the nodes
the needle loads), train each estimator; the needle load (:mod:`cbc_ros.core.scene.interactions`, 1 N scaled so
that the full model's tip point moves 4.5 mm) is then predicted by the ROI model and compared with the
full model over all ROI nodes and at the tip.  Percentages are relative to d0 = the largest
nodal displacement of the full model in the ROI (the paper's normalisation).
"""
from __future__ import annotations

import time

import numpy as np

from cbc_ros.core.cbc.registry import ESTIMATORS
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.scene.interactions import NEEDLE_TIP_DISPLACEMENT
from . import probes as ia
from .evaluation import fit, map_tasks, noise_rng, palpation_error, palpation_rows, scaled_needle


def phantom_table(exp, estimators=None, snr: float = 20.0, trials: int = 10, seed: int = 0, jobs: int = 1,
                  obs_counts=None, eval_counts=None, rows=("same", "diff1", "diff2"), noise: str = "max") -> dict:
    """Table I(A) for one phantom: ``{"rows": {row: {"baselines", "clean", "noisy", "probes"}}, ...}`` (%)."""
    estimators = list(ESTIMATORS) if estimators is None else list(estimators)
    obs_counts = ia.OBS_DIRECTIONS[exp.dim] if obs_counts is None else tuple(obs_counts)
    eval_counts = ia.EVAL_DIRECTIONS[exp.dim] if eval_counts is None else tuple(eval_counts)
    data = palpation_rows(exp, obs_counts, eval_counts, rows)
    out = {"scene": exp.meta, "d0_m": exp.d0, "snr": snr, "noise": noise, "trials": trials, "seed": seed,
           "obs_directions": list(obs_counts), "eval_directions": list(eval_counts), "rows": {}}
    pts = exp.roi.mesh.points
    for row, rd in data.items():
        base = {name: 100 * palpation_error(RoiSolver(exp.roi, **kw), rd["eval"], exp.d0)
                for name, kw in exp.baselines.items()}
        out["rows"][row] = {"baselines": base, "clean": {}, "noisy": {},
                            "probes": {"obs_m": [pts[n].tolist() for n, _, _ in rd["obs"]],
                                       "eval_m": pts[rd["eval"][0]].tolist()}}
    tasks = [(row, name, t) for name in estimators for row in rows for t in [None] + list(range(trials))]
    state = {"exp": exp, "data": data, "snr": snr, "seed": seed, "noise": noise}
    results = map_tasks(_phantom_task, tasks, state, jobs, f"table1 {exp.name}")
    seconds = dict.fromkeys(estimators, 0.0)
    for (row, name, t), (err, sec) in zip(tasks, results):
        seconds[name] += sec
        r = out["rows"][row]
        if t is None:
            r["clean"][name] = err
        else:
            r["noisy"].setdefault(name, {"trials": []})["trials"].append(err)
    for r in out["rows"].values():
        for v in r["noisy"].values():
            v["mean"], v["std"] = float(np.mean(v["trials"])), float(np.std(v["trials"]))
    out["estimator_seconds"] = seconds
    return out


def _phantom_task(state, task):
    row, name, trial = task
    exp, rd = state["exp"], state["data"][row]
    start = time.perf_counter()
    if trial is None:
        C = fit(exp, name, rd["obs"])
    else:
        C = fit(exp, name, rd["obs"], state["snr"], noise_rng(state["seed"], exp.name, row, trial), state["noise"])
    err = 100 * palpation_error(RoiSolver(exp.roi, C), rd["eval"], exp.d0)
    return err, time.perf_counter() - start


def pelvis_table(exp, estimators=None, n_probes: int = 3, jobs: int = 1, tip_displacement=NEEDLE_TIP_DISPLACEMENT,
                 n_needle_nodes: int = 8) -> dict:
    """Table I(B): errors over all ROI nodes and at the needle tip, in % of d0 and in mm."""
    estimators = list(ESTIMATORS) if estimators is None else list(estimators)
    pts = exp.roi.mesh.points
    entry, tip = (np.asarray(p) for p in exp.meta["needle_m"])
    F, truth, load, d0, scale = scaled_needle(exp, entry, tip, n_needle_nodes, tip_displacement)
    extent = np.ptp(pts[:, :2], axis=0).min()
    probes = ia.ring_probes(pts, exp.probe_surface, entry, extent / 3, n_probes, exclude=load.nodes)
    D = exp.d0 * np.array([[0.0, 0.0, 1.0]])
    obs = [(int(n), D, exp.palpate([n], D[:, None, :])) for n in probes]
    state = {"exp": exp, "obs": obs, "F": F, "truth": truth, "load": load, "d0": d0}
    methods = [("baseline", name) for name in exp.baselines] + [("estimator", name) for name in estimators]
    results = map_tasks(_pelvis_task, methods, state, jobs, "table1 pelvis")
    return {"scene": exp.meta, "d0_m": d0, "palpation_m": exp.d0, "probes_m": pts[probes].tolist(),
            "needle": {"R_m": load.R, "nodes": int(load.nodes.size), "force_N": scale,
                       "tip_displacement_m": tip_displacement, "loaded_nodes_m": pts[load.nodes].tolist()},
            "methods": {name: r for (_, name), r in zip(methods, results)}}


def _pelvis_task(state, method):
    kind, name = method
    exp, start = state["exp"], time.perf_counter()
    if kind == "baseline":
        solver = RoiSolver(exp.roi, **exp.baselines[name])
    else:
        solver = RoiSolver(exp.roi, fit(exp, name, state["obs"]))
    u, d, load, d0 = solver.solve(forces=state["F"]), state["truth"], state["load"], state["d0"]
    all_mm = float(np.linalg.norm(u - d, axis=1).mean()) * 1e3
    tip_mm = float(np.linalg.norm(load.at_tip(u) - load.at_tip(d))) * 1e3
    return {"all_pct": all_mm / (d0 * 1e3) * 100, "tip_pct": tip_mm / (d0 * 1e3) * 100, "all_mm": all_mm,
            "tip_mm": tip_mm, "seconds": time.perf_counter() - start}
