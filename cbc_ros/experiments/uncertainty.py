"""How sure the default model's answers are: the calibration of the predictive uncertainty.

``python -m cbc_ros.experiments uncertainty --out DIR [--part calibration|policy|all]`` writes
``uncertainty.json/.md/.png`` (calibration) and ``uncertainty_policy.json/.md/.png`` (policy).

**Calibration.** Per scene the protocol of :func:`.forces.truth`: palpations observed at three probe sites,
by displacements only (``displacement``) and with the probe's reaction force (``force``); the default
estimator (:data:`~cbc_ros.core.cbc.registry.DEFAULT`) is fitted, its fit quality (leave-one-probe-out)
computed, and :class:`~cbc_ros.core.cbc.uncertainty.PredictiveStd` gives per node and Cartesian component
the standard deviation ``sigma`` of each answer:

- ``palpation``: the palpations at the three held-out sites (the palpated node held: its sigma is 0; with
  the estimate's palpation model-error terms, ``meta['uncertainty']['palpation']``, where the folds found
  model error);
- ``skin``: a force along each frame axis at each held-out site; ``interior``: the same at the two
  interior nodes of :func:`.forces.interior_sites`.

Noise: SNR ``--snrs`` (NOTES item 8; the probe force at the same SNR) over ``--trials`` draws
(``noise_rng(seed, scene, trial)``: at SNR 20 the draws of the ``forces`` experiment), and noise-free (one
fit).  Figures per scene, setting, SNR and query kind, pooled over the draws:

- ``within_k``: the fraction of node components with ``|u_pred - u_true| <= k sigma`` (components with
  ``sigma > 0`` only: fixed and palpated nodes are known exactly and are left out); ``cover1`` and
  ``cover2`` at k = 1 and 2 (a Gaussian: 68.3 % and 95.4 %); ``k68`` the k at which 68.3 % is reached
  (1: calibrated, > 1: sigma too small);
- ``spearman_sites`` (**the target's figure**): Spearman's rank correlation, over the queries (one
  held-out palpation direction at one site, or one force axis at one site), of the RMS of ``sigma`` over
  the nodes, components and draws against the RMS of the true error over the same: does the uncertainty
  rank the query sites by their (expected) error.  Few points: 9 / 6 / 4 queries per kind in 2D, 27 / 9 /
  6 in 3D;
- ``ranking_ceiling``: what a perfect predictor of each query's expected error would reach in the sites'
  figure, from how well two halves of the draws agree on the sites' order (:func:`ranking_ceiling`): a
  sites' figure below the target where the ceiling is high is the uncertainty's shortfall, not the metric's;
- ``target_scales`` (in the report): the factors on sigma for which the coverage targets would be met, or
  none (the spread's shape is wrong, e.g. its tails);
- ``spearman_answers``: the same over every answer of every draw (RMS over nodes and components only):
  each draw's realised error against its sigma, so it also asks sigma to follow the noise of one draw,
  which a standard deviation cannot (it is lower than the sites' figure even when sigma is exact);
- ``spearman_nodes``: the same over every node of every answer, ``|sigma_i|`` (the norm over components)
  against ``|e_i|``: does it rank the nodes within and across answers;
- the inflation ``comp.meta['uncertainty']['inflation']`` (mean, min, max over draws) and the cost of
  ``PredictiveStd.std`` per answer (ms).

The probe policies' experiment (same command, ``--part policy``) is :mod:`.probe_policy`.
"""
from __future__ import annotations

import math
import sys
import time

import numpy as np

from cbc_ros.core.cbc.registry import DEFAULT
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.cbc.uncertainty import PredictiveStd
from . import forces
from .evaluation import fed, map_tasks, noise_rng

KINDS = ("palpation", "skin", "interior")
SETTINGS = ("displacement", "force")
K_GRID = np.round(np.arange(0.05, 5.0001, 0.05), 2)          # k sigma of the reliability curves
NOMINAL = {1: 0.6827, 2: 0.9545}
TARGETS = {"cover1": (0.60, 0.76), "cover2": (0.90, 0.98), "spearman": 0.6}


def snr_key(snr) -> str:
    """``noise-free`` or ``SNR 20``."""
    return "noise-free" if snr is None else f"SNR {snr:g}"


def nominal(k) -> np.ndarray:
    """The Gaussian coverage of +-k sigma."""
    return np.vectorize(lambda v: math.erf(v / math.sqrt(2.0)))(np.asarray(k, float))


# -- calibration ---------------------------------------------------------------------------------------
def answers(exp, T, solver, pred):
    """``{kind: [(error (q, n, d), sigma (q, n, d))]}`` of every query of ``T`` and the seconds .std took
    per answer."""
    out, t_std, n_ans = {k: [] for k in KINDS}, 0.0, 0
    for node, D, U in T["held"]:
        u = solver.solve(nodes=[node], values=D[:, None, :])
        t0 = time.perf_counter()
        s = pred.std(u, held=[node])
        t_std += time.perf_counter() - t0
        n_ans += len(u)
        out["palpation"].append((u - U, s))
    for kind, (F, U) in T["queries"].items():
        if len(F):
            u = solver.solve(forces=F)
            t0 = time.perf_counter()
            s = pred.std(u)
            t_std += time.perf_counter() - t0
            n_ans += len(u)
            out[kind].append((u - U, s))
    return out, t_std / max(n_ans, 1)


def summarise(pairs) -> dict:
    """Counts and rank data of one kind's ``[(error, sigma)]`` (the pieces :func:`pool` adds up)."""
    within = np.zeros(K_GRID.size, np.int64)
    n, ans_s, ans_e, node_s, node_e = 0, [], [], [], []
    for e, s in pairs:
        m = s > 0
        r = np.abs(e[m]) / s[m]
        within += np.searchsorted(np.sort(r), K_GRID, side="right")
        n += int(m.sum())
        for ek, sk in zip(e, s):
            mk = sk > 0
            ans_s.append(float(np.sqrt(np.mean(sk[mk] ** 2))))
            ans_e.append(float(np.sqrt(np.mean(ek[mk] ** 2))))
            live = np.linalg.norm(sk, axis=1) > 0
            node_s.append(np.linalg.norm(sk[live], axis=1).astype(np.float32))
            node_e.append(np.linalg.norm(ek[live], axis=1).astype(np.float32))
    return {"within": within, "n": n, "ans_s": ans_s, "ans_e": ans_e,
            "node_s": np.concatenate(node_s) if node_s else np.zeros(0, np.float32),
            "node_e": np.concatenate(node_e) if node_e else np.zeros(0, np.float32)}


def _calibration_task(state, task):
    setting, snr, trial = task
    exp, T = state["exp"], state["T"]
    obs = T["obs"] if setting == "force" else [(n, D, U) for n, D, U, _ in T["obs"]]
    rng = None if snr is None else noise_rng(state["seed"], exp.name, trial)
    t0 = time.perf_counter()
    est = fed(exp, DEFAULT, obs, snr, rng)
    comp = est.estimate()
    t1 = time.perf_counter()
    est.quality(comp)
    t2 = time.perf_counter()
    solver = RoiSolver(exp.roi, comp)
    pred = PredictiveStd.of(solver, est.basis, comp)
    out, per_answer = answers(exp, T, solver, pred)
    return {"task": task, "kinds": {k: summarise(v) for k, v in out.items() if v},
            "inflation": float(comp.meta["uncertainty"]["inflation"]), "selected": comp.meta.get("selected"),
            "fit_s": t1 - t0, "quality_s": t2 - t1, "std_ms_per_answer": 1e3 * per_answer}


def spearman(a, b) -> float | None:
    """Spearman's rank correlation (None below three points or for a constant input)."""
    from scipy.stats import spearmanr
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return None
    return float(spearmanr(a, b).statistic)


def ranking_ceiling(E, splits: int = 200, seed: int = 0) -> float | None:
    """How well any uncertainty could rank the queries of ``E`` (draws x queries, each answer's RMS error) by
    the Spearman figure of :func:`pool`: the queries' RMS errors over two random halves of the draws are
    rank-correlated (mean over ``splits`` splits), stepped up to the whole sample (Spearman-Brown, ``2 r /
    (1 + r)``: the reliability of the sites' RMS error), and its square root is the correlation a perfect
    predictor of the expected error reaches with the measured one (classical test theory).  Near 1: the
    sites' errors repeat from draw to draw and a figure below the target is the uncertainty's; near 0: their
    order is the draws' and no uncertainty can rank them.  0 when the halves do not agree; None below four
    draws or three queries.  Few queries make it noisy: for sites alike (errors independent draws of one
    law) its 95 % quantile is 0.81 / 0.70 / 0.54 at 6 / 9 / 27 queries of 20 draws."""
    E = np.asarray(E, float)
    if E.ndim != 2 or E.shape[0] < 4 or E.shape[1] < 3:
        return None
    rng = np.random.default_rng(seed)
    n, r = E.shape[0], []
    for _ in range(splits):
        order = rng.permutation(n)
        half = [np.sqrt(np.mean(E[order[i::2]] ** 2, axis=0)) for i in (0, 1)]
        v = spearman(*half)
        if v is not None:
            r.append(v)
    if not r:
        return None
    rel = 2.0 * float(np.mean(r)) / (1.0 + float(np.mean(r)))
    return float(np.sqrt(rel)) if rel > 0 else 0.0


def target_scales(within_k, k_grid=K_GRID) -> tuple | None:
    """The factors f on sigma for which a row's coverage would meet :data:`TARGETS` (``(f_min, f_max)``, to
    0.5 %), read from its reliability curve ``within_k`` on ``k_grid``: a sigma f times as wide covers
    ``within_k`` at f k.  None when no f does: the spread's shape is wrong, not its scale (tails heavier
    than a Gaussian's put 1 and 2 sigma out of reach together).  Ranking does not depend on f."""
    k, w = np.asarray(k_grid, float), np.asarray(within_k, float)
    f = np.exp(np.arange(np.log(0.05), np.log(k[-1] / 2.0), 0.005))
    c1, c2 = np.interp(f, k, w), np.interp(2.0 * f, k, w)
    ok = ((TARGETS["cover1"][0] <= c1) & (c1 <= TARGETS["cover1"][1])
          & (TARGETS["cover2"][0] <= c2) & (c2 <= TARGETS["cover2"][1]))
    return (float(f[ok].min()), float(f[ok].max())) if ok.any() else None


def pool(results: list) -> dict:
    """The figures of the module docstring from the task results of one (scene, setting, SNR)."""
    out = {}
    for kind in KINDS:
        parts = [r["kinds"][kind] for r in results if kind in r["kinds"]]
        if not parts:
            continue
        S = np.array([p["ans_s"] for p in parts])                      # (draws, answers): RMS over nodes
        E = np.array([p["ans_e"] for p in parts])
        n = sum(p["n"] for p in parts)
        frac = sum(p["within"] for p in parts) / max(n, 1)
        k68 = float(np.interp(NOMINAL[1], frac, K_GRID)) if frac[-1] >= NOMINAL[1] else float("inf")
        out[kind] = {"cover1": float(frac[K_GRID == 1.0][0]), "cover2": float(frac[K_GRID == 2.0][0]),
                     "k68": k68, "within_k": frac.tolist(), "components": n,
                     "answers": sum(len(p["ans_s"]) for p in parts),
                     "spearman_answers": spearman(sum((p["ans_s"] for p in parts), []),
                                                  sum((p["ans_e"] for p in parts), [])),
                     "spearman_sites": spearman(np.sqrt(np.mean(S ** 2, axis=0)), np.sqrt(np.mean(E ** 2, axis=0))),
                     "ranking_ceiling": ranking_ceiling(E),
                     "answer_rms_sigma": S.tolist(), "answer_rms_error": E.tolist(),
                     "spearman_nodes": spearman(np.concatenate([p["node_s"] for p in parts]),
                                                np.concatenate([p["node_e"] for p in parts])),
                     "rms_sigma": float(np.sqrt(np.mean(np.square(sum((p["ans_s"] for p in parts), []))))),
                     "rms_error": float(np.sqrt(np.mean(np.square(sum((p["ans_e"] for p in parts), [])))))}
    infl = [r["inflation"] for r in results]
    sel = sorted({str(r["selected"]) for r in results})
    return {"kinds": out, "draws": len(results), "selected": sel,
            "inflation": {"mean": float(np.mean(infl)), "min": float(np.min(infl)), "max": float(np.max(infl))},
            "fit_s": float(np.mean([r["fit_s"] for r in results])),
            "quality_s": float(np.mean([r["quality_s"] for r in results])),
            "std_ms_per_answer": float(np.mean([r["std_ms_per_answer"] for r in results]))}


def calibration(exp, snrs=(10.0, 20.0, 50.0), trials: int = 20, seed: int = 0, settings=SETTINGS,
                jobs: int = 1, partial=None) -> dict:
    """``{setting: {snr_key: pool(...)}}`` of one scene, with its meta; ``partial(doc)`` is called after the
    noise-free fits and after every (SNR, setting) group (SNR 20 first) with the figures so far."""
    T = forces.truth(exp)
    doc = {"scene": exp.name, "sites": T["sites"], "interior_sites": forces.interior_sites(exp.roi),
           "roi_nodes": exp.roi.mesh.n_nodes, "d0_m": exp.d0, "settings": {s: {} for s in settings}}
    state = {"exp": exp, "T": T, "seed": seed}
    order = sorted(map(float, snrs), key=lambda v: (v != 20.0, v))
    groups = [[(s, None, 0) for s in settings]] + [[(s, v, t) for t in range(trials)] for v in order for s in settings]
    for tasks in groups:
        res = map_tasks(_calibration_task, tasks, state, jobs, f"uncertainty {exp.name} {tasks[0][0]} "
                        f"{snr_key(tasks[0][1])}")
        for s in settings:
            rs = [r for r in res if r["task"][0] == s]
            if rs:
                doc["settings"][s][snr_key(rs[0]["task"][1])] = pool(rs)
        if partial is not None:
            partial(doc)
    for s in settings:                                   # the table's order: noise-free, then the SNRs as given
        per = doc["settings"][s]
        doc["settings"][s] = {k: per[k] for k in [snr_key(None)] + [snr_key(float(v)) for v in snrs] if k in per}
    return doc


def fmt(v, digits=2, pct=False) -> str:
    """A report cell: ``-`` for None or NaN, ``inf``, a percentage of a fraction (``pct``) or ``digits`` decimals."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    return f"{100 * v:.0f}" if pct else f"{v:.{digits}f}"


def _scales(within_k, k_grid) -> str:
    f = target_scales(within_k, k_grid)
    return "none" if f is None else f"{f[0]:.2f}-{f[1]:.2f}"


def calibration_markdown(doc: dict) -> str:
    """The SNR-20 table with the targets, then every SNR, inflation and cost."""
    res = doc["scenes"]
    lines = ["# Calibration of the predictive uncertainty", "",
             "`python -m cbc_ros.experiments uncertainty --part calibration` (:mod:`cbc_ros.experiments.uncertainty`, "
             f"default estimator {DEFAULT}, {doc['trials']} noise draws, seed {doc['seed']}).  1 sigma / 2 sigma: % of "
             "node components whose true error is within k predicted standard deviations (Gaussian: 68 / 95); k68: the "
             "k that covers 68.3 %; Spearman: sites = RMS sigma against RMS true error per query (site and direction "
             "or force axis; RMS over nodes and draws; the target's figure), answers = the same per answer of every "
             "draw, nodes = |sigma_i| against |e_i| over all nodes of all answers; ceiling: the sites' figure a "
             "perfect predictor of the expected error would reach, from the split-half agreement of the draws' errors "
             "(`ranking_ceiling`; near 0: the sites' order is the noise's); sigma x: the factors on sigma that would "
             "meet the coverage targets (`target_scales`; none: no scale does, the spread's shape is wrong).  "
             "Targets at SNR 20: 1 sigma "
             "60-76 %, 2 sigma 90-98 %, Spearman (sites) >= 0.6.", ""]
    snr20 = "SNR 20"
    for key in [k for k in doc["snr_keys"] if k == snr20] + [k for k in doc["snr_keys"] if k != snr20]:
        lines += [f"## {key}", "", "| scene | palpations | query | 1 sigma % | 2 sigma % | k68 | Spearman sites | "
                  "ceiling | Spearman answers | Spearman nodes | RMS sigma / RMS error | sigma x | inflation | pass |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in res:
            for setting, per in r["settings"].items():
                p = per.get(key)
                if p is None:
                    continue
                for kind, f in p["kinds"].items():
                    ok = (TARGETS["cover1"][0] <= f["cover1"] <= TARGETS["cover1"][1]
                          and TARGETS["cover2"][0] <= f["cover2"] <= TARGETS["cover2"][1]
                          and (f["spearman_sites"] or -1) >= TARGETS["spearman"])
                    ratio = f["rms_sigma"] / f["rms_error"] if f["rms_error"] > 0 else float("nan")
                    lines.append(f"| {r['scene']} | {setting} | {kind} | {fmt(f['cover1'], pct=True)} | "
                                 f"{fmt(f['cover2'], pct=True)} | {fmt(f['k68'])} | {fmt(f['spearman_sites'])} | "
                                 f"{fmt(f['ranking_ceiling'])} | {fmt(f['spearman_answers'])} | "
                                 f"{fmt(f['spearman_nodes'])} | {fmt(ratio)} | "
                                 f"{_scales(f['within_k'], doc['k_grid'])} | {p['inflation']['mean']:.2f} | "
                                 f"{'yes' if ok else 'no'} |")
        lines.append("")
    lines += ["## Cost", "", "| scene | palpations | fit s | quality s | std ms per answer | selected |",
              "|---|---|---|---|---|---|"]
    for r in res:
        for setting, per in r["settings"].items():
            p = per.get(snr20) or next(iter(per.values()))
            lines.append(f"| {r['scene']} | {setting} | {p['fit_s']:.2f} | {p['quality_s']:.2f} | "
                         f"{p['std_ms_per_answer']:.2f} | {', '.join(p['selected'])} |")
    return "\n".join(lines) + "\n"


def calibration_plot(doc: dict, path) -> None:
    """Reliability at SNR 20 (observed against nominal coverage, one curve per scene and setting, a panel
    per query kind), and 1-sigma coverage against SNR."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    k = np.asarray(doc["k_grid"])
    fig, axes = plt.subplots(2, len(KINDS), figsize=(4.3 * len(KINDS), 8.4), squeeze=False)
    cmap = plt.get_cmap("tab10")
    for j, kind in enumerate(KINDS):
        ax = axes[0][j]
        ax.plot([0, 1], [0, 1], color="0.6", lw=0.8)
        for i, r in enumerate(doc["scenes"]):
            for setting, per in r["settings"].items():
                f = per.get("SNR 20", {}).get("kinds", {}).get(kind)
                if f:
                    ax.plot(nominal(k), f["within_k"], color=cmap(i), ls="-" if setting == "displacement" else "--",
                            lw=1.2, label=f"{r['scene']} {setting}")
        for c in (1, 2):
            ax.axvline(NOMINAL[c], color="0.85", lw=0.8)
        ax.set_xlim(0, 1), ax.set_ylim(0, 1)
        ax.set_xlabel("nominal coverage (Gaussian, k sigma)")
        ax.set_ylabel("observed coverage")
        ax.set_title(f"{kind}, SNR 20")
        ax = axes[1][j]
        keys = [key for key in doc["snr_keys"] if key != "noise-free"]
        x = np.arange(len(keys) + 1)
        for i, r in enumerate(doc["scenes"]):
            for setting, per in r["settings"].items():
                ys = [per.get(key, {}).get("kinds", {}).get(kind, {}).get("cover1", np.nan)
                      for key in keys + ["noise-free"]]
                ax.plot(x, ys, marker="o", color=cmap(i), ls="-" if setting == "displacement" else "--", lw=1.0)
        ax.axhspan(*TARGETS["cover1"], color="g", alpha=0.12)
        ax.set_xticks(x, keys + ["noise-free"])
        ax.set_ylim(0, 1)
        ax.set_ylabel("1 sigma coverage")
        ax.set_title(f"{kind}: 1 sigma coverage (band: target)", fontsize=9)
    if axes[0][0].get_legend_handles_labels()[0]:
        axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def merge(docs: list, order=("2D", "3D", "pelvis", "slender", "stalk")) -> dict:
    """One calibration document from runs split over processes (by scene or by SNR, same seed and trials):
    per scene and setting the union of the SNR groups (a later document's group replaces an earlier one's)."""
    scenes, keys = {}, set()
    for doc in docs:
        keys |= set(doc["snr_keys"])
        for res in doc["scenes"]:
            mine = scenes.setdefault(res["scene"], {**res, "settings": {}})
            for setting, per in res["settings"].items():
                mine["settings"].setdefault(setting, {}).update(per)
    snr_keys = ["noise-free"] + sorted((k for k in keys if k != "noise-free"), key=lambda k: float(k.split()[1]))
    for res in scenes.values():
        for setting, per in res["settings"].items():
            res["settings"][setting] = {k: per[k] for k in snr_keys if k in per}
            for p in per.values():                       # documents written before the ceiling was pooled
                for f in p["kinds"].values():
                    f.setdefault("ranking_ceiling", ranking_ceiling(f["answer_rms_error"]))
    names = [n for n in order if n in scenes] + [n for n in scenes if n not in order]
    first = docs[0]
    return {"k_grid": first["k_grid"], "snr_keys": snr_keys, "trials": first["trials"], "seed": first["seed"],
            "scenes": [scenes[n] for n in names]}
