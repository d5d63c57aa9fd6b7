"""Coverage: how the estimators fare with what trackers see (issue 13): the error against the observed
fraction of the ROI, for full coverage, the surface only and 100 / 30 / 10 markers.

Cases: the diff1 palpation row of the 2D and the 3D phantom (Table I's observations and evaluation), the
3D phantom's deep needle (the diff1 observations; the vertical needle of ``bench tradeoff`` to 60 % of the
ROI's depth, scaled so that the full model's tip moves 4.5 mm) and the pelvis needle (Table I(B)'s ring
palpations and needle).  Layouts (:mod:`cbc_ros.core.observations.layout`), each with the probe node added (the
probe's displacement is known exactly):

- ``full``: every ROI node (the paper's setting);
- ``surface``: the nodes of the ROI's boundary faces that are not interface faces (skin, what a camera sees);
- ``markers<k>``: k points inside the ROI, off the nodes (:func:`random_markers`, seeded, the same for
  every observation: fiducials stay where they are), their displacement the interpolated nodal field.

Noise as Table I (NOTES item 8) on the observed values: U(-a, a) per component with a = max |y| / SNR over
the observation's points, the probe's row exact.  An estimator that cannot take a layout (the equation-
error ones without a full field, or too few values for its unknowns) is reported with its reason.  The
observed fraction is the number of observed points over the ROI's nodes.  Errors in % of d0 as in Table I
(palpations: the paper's delta; needles: the mean nodal error over all ROI nodes).
"""
from __future__ import annotations

import time

import numpy as np

from cbc_ros.core.cbc.registry import DEFAULT, ESTIMATORS, make_estimator
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.observations.layout import ObservationError, tracker_layout
from cbc_ros.core.scene.interactions import add_noise
from . import probes as ia
from .evaluation import (map_tasks, noise_rng, observations, palpation_error, palpation_rows, phantom_needle,
                         scaled_needle)

LAYOUTS = ("full", "surface", "markers100", "markers30", "markers10")
SURFACE_RATIO, MARKERS30_RATIO, BASELINE_RATIO = 1.5, 2.0, 0.5     # the default's targets (module docstring)
TIME_SLACK = (1.1, 0.02)   # "no slower": within 10 % or 20 ms of the full fit (timing noise on shared cores)


def layout_for(exp, kind: str, probe: int, seed: int = 0):
    """The :class:`~cbc_ros.core.observations.layout.Layout` of ``kind`` with the probe node ``probe`` added."""
    if kind == "full":
        return None
    if kind == "surface":
        return tracker_layout(exp.roi, "surface", [probe])
    count = int(kind[len("markers"):])
    return tracker_layout(exp.roi, "markers", [probe], count, np.random.default_rng([seed, count]))


def fit_layout(exp, name, observations, kind, snr=None, rng=None, seed: int = 0):
    """Estimator ``name`` fed ``observations`` [(node, D, U)] seen through layout ``kind``; returns the
    estimate, or raises ObservationError (the layout is not accepted)."""
    est = make_estimator(name, exp.roi)
    for node, _, U in observations:
        lay = layout_for(exp, kind, node, seed)
        for u in U:
            y = u if lay is None else lay.W @ u
            if snr is not None:
                known = np.append(exp.roi.fixed, node) if lay is None else np.flatnonzero(lay.node == node)
                y = add_noise(y, known, snr, rng)
            est.update(y, [node], lay)
    return est.estimate()


def cases(phantom2d, phantom3d, pelvis) -> dict:
    """``{case: {"exp", "obs", "eval"}}``; ``eval(solver) -> error %``.  Any scene may be None."""
    out = {}
    for label, exp in (("2D diff1", phantom2d), ("3D diff1", phantom3d)):
        if exp is None:
            continue
        rd = palpation_rows(exp, ia.OBS_DIRECTIONS[exp.dim], ia.EVAL_DIRECTIONS[exp.dim], ("diff1",))["diff1"]
        out[label] = {"exp": exp, "obs": rd["obs"],
                      "eval": (lambda ev, e: lambda s: 100 * palpation_error(s, ev, e.d0))(rd["eval"], exp)}
    needles = []
    if phantom3d is not None:
        obs = out["3D diff1"]["obs"]
        needles.append(("3D needle", phantom3d, obs, phantom_needle(phantom3d)))
    if pelvis is not None:
        needles.append(("pelvis needle", pelvis, observations(pelvis), pelvis.meta["needle_m"]))
    for label, exp, obs, (entry, tip) in needles:
        F, truth, _, d0, _ = scaled_needle(exp, entry, tip)
        out[label] = {"exp": exp, "obs": obs, "eval": (lambda F, t, d0: lambda s: float(
            100 * np.linalg.norm(s.solve(forces=F) - t, axis=1).mean() / d0))(F, truth, d0)}
    return out


def coverage(case_map: dict, estimators=None, layouts=LAYOUTS, snr: float = 20.0, trials: int = 10,
             seed: int = 0, jobs: int = 1) -> dict:
    """The coverage experiment over ``case_map`` (:func:`cases`): per case, the baselines' errors and, per
    layout and estimator, the noise-free error, the noisy errors and the fit time, or why it was refused."""
    estimators = list(ESTIMATORS) if estimators is None else list(estimators)
    out = {"snr": snr, "trials": trials, "seed": seed, "layouts": list(layouts), "default_estimator": DEFAULT,
           "cases": {}}
    for label, c in case_map.items():
        exp = c["exp"]
        probe = c["obs"][0][0]
        sizes = {k: (exp.roi.mesh.n_nodes if k == "full" else layout_for(exp, k, probe, seed).k) for k in layouts}
        out["cases"][label] = {
            "roi_nodes": exp.roi.mesh.n_nodes,
            "fraction": {k: sizes[k] / exp.roi.mesh.n_nodes for k in layouts},
            "baselines": {name: c["eval"](RoiSolver(exp.roi, **kw)) for name, kw in exp.baselines.items()},
            "layouts": {k: {} for k in layouts}}
    tasks = [(label, k, name, t) for label in case_map for k in layouts for name in estimators
             for t in [None] + list(range(trials))]
    results = map_tasks(_task, tasks, {"cases": case_map, "snr": snr, "seed": seed}, jobs, "coverage")
    for (label, k, name, t), r in zip(tasks, results):
        entry = out["cases"][label]["layouts"][k].setdefault(name, {"noisy": [], "seconds": []})
        if "refused" in r:
            entry["refused"] = r["refused"]
            continue
        entry["seconds"].append(r["seconds"])
        if t is None:
            entry["clean"] = r["error"]
        else:
            entry["noisy"].append(r["error"])
    for c in out["cases"].values():
        for per in c["layouts"].values():
            for e in per.values():
                if e["noisy"]:
                    e["noisy_mean"], e["noisy_std"] = float(np.mean(e["noisy"])), float(np.std(e["noisy"]))
                if e["seconds"]:
                    e["fit_seconds"] = float(np.median(e["seconds"]))
                del e["seconds"]
    out["targets"] = targets(out)
    return out


def _task(state, task):
    label, kind, name, trial = task
    c = state["cases"][label]
    start = time.perf_counter()
    rng = None if trial is None else noise_rng(state["seed"], "coverage", label, kind, trial)
    try:
        C = fit_layout(c["exp"], name, c["obs"], kind, None if trial is None else state["snr"], rng, state["seed"])
    except ObservationError as exc:
        return {"refused": str(exc)}
    seconds = time.perf_counter() - start
    return {"error": c["eval"](RoiSolver(c["exp"].roi, C)), "seconds": seconds}


def targets(doc: dict, name: str = DEFAULT) -> list:
    """The default's targets per case and noise: surface <= 1.5 x full and 30 markers <= 2 x full, both
    <= 0.5 x the best conventional baseline; the fit no slower with partial data than with full (median
    fit time within :data:`TIME_SLACK`)."""
    rows = []
    for label, c in doc["cases"].items():
        best = min(c["baselines"].values()) if c["baselines"] else float("nan")
        full = c["layouts"].get("full", {}).get(name, {})
        for kind, ratio in (("surface", SURFACE_RATIO), ("markers30", MARKERS30_RATIO)):
            e = c["layouts"].get(kind, {}).get(name)
            if e is None:
                continue
            for noise, key in (("noise-free", "clean"), ("SNR", "noisy_mean")):
                val, ref = e.get(key), full.get(key)
                if val is None or ref is None:
                    rows.append({"case": label, "layout": kind, "noise": noise, "met": False,
                                 "why": e.get("refused", "no figure")})
                    continue
                rows.append({"case": label, "layout": kind, "noise": noise, "error": val, "full": ref,
                             "best_baseline": best, "vs_full": val / ref, "vs_baseline": val / best,
                             "met": bool(val <= ratio * ref and val <= BASELINE_RATIO * best)})
            if "fit_seconds" in e and "fit_seconds" in full:
                rows.append({"case": label, "layout": kind, "noise": "fit time", "seconds": e["fit_seconds"],
                             "full_seconds": full["fit_seconds"],
                             "met": bool(e["fit_seconds"] <= max(TIME_SLACK[0] * full["fit_seconds"],
                                                                 full["fit_seconds"] + TIME_SLACK[1]))})
    return rows


def markdown(doc: dict) -> str:
    """Tables: per case, the error (noise-free / SNR mean) of every estimator per layout; then the targets."""
    lines = []
    for label, c in doc["cases"].items():
        names = sorted({n for per in c["layouts"].values() for n in per})
        lines += [f"#### {label} ({c['roi_nodes']} ROI nodes)", "",
                  "| estimator | " + " | ".join(f"{k} ({100 * c['fraction'][k]:.0f} %)" for k in doc["layouts"]) + " |",
                  "|---|" + "---|" * len(doc["layouts"])]
        for n in names:
            cells = []
            for k in doc["layouts"]:
                e = c["layouts"][k].get(n, {})
                if "refused" in e:
                    cells.append("refused")
                elif "clean" in e:
                    cells.append(f"{e['clean']:.2f} / {e.get('noisy_mean', float('nan')):.2f}")
                else:
                    cells.append("")
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
        for b, v in c["baselines"].items():
            lines.append(f"| baseline `{b}` | " + " | ".join([f"{v:.2f}"] * len(doc["layouts"])) + " |")
        lines.append("")
    lines += [f"#### Targets of the default (`{doc['default_estimator']}`)", "",
              "| case | layout | noise | figure | met |", "|---|---|---|---|---|"]
    for r in doc["targets"]:
        if "seconds" in r:
            fig = f"fit {r['seconds']:.2f} s vs full {r['full_seconds']:.2f} s"
        elif "error" in r:
            fig = (f"{r['error']:.2f} % = {r['vs_full']:.2f} x full ({r['full']:.2f}), "
                   f"{r['vs_baseline']:.2f} x best baseline ({r['best_baseline']:.2f})")
        else:
            fig = r["why"]
        lines.append(f"| {r['case']} | {r['layout']} | {r['noise']} | {fig} | {'yes' if r['met'] else 'NO'} |")
    return "\n".join(lines) + "\n"


def plot(doc: dict, path) -> None:
    """Error against observed fraction (log x), one panel per case: estimators noise-free (solid) and SNR
    mean (dashed), the best baseline dotted."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    labels = list(doc["cases"])
    fig, axes = plt.subplots(1, len(labels), figsize=(4.2 * len(labels), 3.6), squeeze=False)
    for ax, label in zip(axes[0], labels):
        c = doc["cases"][label]
        names = sorted({n for per in c["layouts"].values() for n in per})
        for i, n in enumerate(names):
            pts = [(c["fraction"][k], c["layouts"][k][n]) for k in doc["layouts"] if "clean" in c["layouts"][k].get(n, {})]
            if not pts:
                continue
            pts.sort(key=lambda p: p[0])
            x = [p[0] for p in pts]
            color = f"C{i}"
            ax.plot(x, [p[1]["clean"] for p in pts], "o-", color=color, label=n)
            ax.plot(x, [p[1].get("noisy_mean", np.nan) for p in pts], "s--", color=color, alpha=0.6)
        if c["baselines"]:
            ax.axhline(min(c["baselines"].values()), color="k", ls=":", label="best baseline")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("observed points / ROI nodes")
        ax.set_ylabel("error (% of d0)")
        ax.set_title(label)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
