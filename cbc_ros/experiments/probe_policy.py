"""Where to palpate next: the probe policies' error against the number of palpations.

``python -m cbc_ros.experiments uncertainty --part policy --out DIR`` writes ``uncertainty_policy.json/.md/.png``.

Error against the number of palpations 1..``--palpations`` (one palpation: one probe node,
one direction, magnitude d0, the full field observed) for

- ``grid``: the scanner's (``k % n_probes``, ``k % n_directions``) over the first three sites of
  :func:`.forces.truth` and ``distinct_directions`` of the experiments' observation grid;
- ``random``: a random probe-surface node and a random direction of that set (mean of a few draws);
- ``suggested``: the first palpation as the grid's, then fit, quality, ``suggest`` and its top entry.

The random and suggested candidates are the probe surface without the held-out sites (which the errors
are measured at).  Error: :func:`.forces.errors` (palpation at the held-out sites, % of d0; skin and
interior force queries, %), noise-free and at SNR 20 (mean over draws; palpation j of draw d carries the
same noise in every policy, so the policies' ratios are paired, and :func:`policy_checks` gives the ratio
of draw d of each with its standard error, and from :data:`MIN_DRAWS` draws a bootstrap interval of the ratio
of mean errors per count).  :func:`merge` joins runs split by scene (``--merge``: e.g. more draws where the
errors scatter most).
"""
from __future__ import annotations

import time

import numpy as np

from cbc_ros.core.cbc.registry import DEFAULT
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.linalg.solve import SolveError
from cbc_ros.core.scene.interactions import distinct_directions
from . import forces
from . import probes as ia
from .evaluation import fed, map_tasks, noise_rng
from .uncertainty import fmt, snr_key


def grid_palpations(exp, T, count: int) -> list:
    """The scanner's first ``count`` palpations (node, unit direction) over the three observed sites."""
    sites = [n for n, *_ in T["obs"]]
    dirs = distinct_directions(exp.dim, ia.OBS_DIRECTIONS[exp.dim])
    return [(sites[k % len(sites)], dirs[k % len(dirs)]) for k in range(count)]


def candidates(exp, T) -> np.ndarray:
    """The probe surface without the held-out sites."""
    held = [n for n, *_ in T["held"]]
    return np.setdiff1d(np.asarray(exp.probe_surface, np.int64), held)


class Sequence:
    """Palpations with their full-model answers, fitted from their first m (noise: one generator per
    sequence, fresh for every fit, so palpation j carries the same noise at every m)."""

    def __init__(self, exp, snr, rng_keys):
        self.exp, self.snr, self.keys, self.obs = exp, snr, rng_keys, []

    def add(self, node: int, direction) -> None:
        D = self.exp.d0 * np.asarray(direction, float).reshape(1, -1)
        self.obs.append((int(node), D, self.exp.palpate([int(node)], D[:, None, :])))

    def fed(self, seed: int):
        rng = None if self.snr is None else noise_rng(seed, *self.keys)
        return fed(self.exp, DEFAULT, self.obs, self.snr, rng)


def _policy_task(state, task):
    policy, snr, draw = task
    exp, T, count, seed = state["exp"], state["T"], state["count"], state["seed"]
    seq = Sequence(exp, snr, ("policy", exp.name, draw))       # common noise: palpation j of draw d alike
    dirs = distinct_directions(exp.dim, ia.OBS_DIRECTIONS[exp.dim])
    cand = candidates(exp, T)
    rng = noise_rng(seed, "policy-sites", exp.name, draw)
    curve, picks, t_suggest, fallback = [], [], [], []
    first = grid_palpations(exp, T, count)
    answerable = False
    for m in range(count):
        if policy == "grid" or (policy == "suggested" and (m == 0 or not answerable)):
            node, direction = first[m]
            if policy == "suggested" and m:
                fallback.append(m + 1)              # no model to suggest from yet: the grid's palpation
        elif policy == "random":
            node, direction = int(rng.choice(cand)), dirs[rng.integers(len(dirs))]
        else:
            try:
                node, direction, dt = state["suggest_next"](exp, seq, seed, cand, dirs)
                t_suggest.append(dt)
            except (SolveError, ValueError):         # no ranking from this model: the grid's palpation
                node, direction = first[m]
                fallback.append(m + 1)
        seq.add(node, direction)
        picks.append((int(node), [float(v) for v in direction]))
        try:
            comp = seq.fed(seed).estimate()
            curve.append({**forces.errors(exp, T, RoiSolver(exp.roi, comp)), "selected": comp.meta.get("selected")})
            answerable = True
        except (SolveError, ValueError) as exc:     # e.g. a floating body that few palpations do not hold
            curve.append({k: float("nan") for k in ERROR_KEYS} | {"selected": None,
                                                                 "error": f"{type(exc).__name__}: {exc}"})
            answerable = False
    return {"task": task, "curve": curve, "picks": picks, "suggest_s": t_suggest, "fallback": fallback}


def _finite_mean(values) -> float:
    """The mean of the finite values (NaN when none is)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def suggest_next(exp, seq, seed, cand, dirs):
    """The top entry of ``suggest`` after a fit and its quality on the sequence so far: (node, unit
    direction, seconds of fit + quality + suggest)."""
    from cbc_ros.core.cbc.suggest import suggest
    t0 = time.perf_counter()
    est = seq.fed(seed)
    comp = est.estimate()
    est.quality(comp)
    top = suggest(est, comp, candidates=cand, directions=dirs)["ranking"][0]
    return int(top["node"]), np.asarray(top["direction"], float), time.perf_counter() - t0


POLICIES = ("grid", "random", "suggested")
REACH = 1.05           # "reaches the grid's 12-palpation error": within 5 % of it (noise-free errors plateau)
RULE = 1.10            # "never worse than the grid at equal count by more than 10 %"
BOOTSTRAP = 2000       # resamples of the draws for the interval of a ratio of mean errors
LEVEL = 0.95           # that interval's level
MIN_DRAWS = 10         # fewest draws for that interval: over six, the slender column's counts 9-10 lay above 1.10
                       # where forty draws put their ratio at 0.95-0.99 (a bootstrap over few draws is too narrow)
ERROR_KEYS = ("palpation_pct", "skin_force_pct", "interior_force_pct")


def policy(exp, count: int = 12, snrs=(None, 20.0), draws: int = 3, random_draws: int = 3, seed: int = 0,
           jobs: int = 1, policies=POLICIES, next_site=None) -> dict:
    """``{snr_key: {policy: {error key: [mean over draws per palpation count]}}}`` of one scene;
    ``next_site`` replaces :func:`suggest_next` (same signature)."""
    T = forces.truth(exp)
    tasks = []
    for snr in snrs:
        for pol in policies:
            n = random_draws if pol == "random" else (1 if snr is None else draws)
            tasks += [(pol, snr, d) for d in range(n)]
    state = {"exp": exp, "T": T, "count": count, "seed": seed, "suggest_next": next_site or suggest_next}
    res = map_tasks(_policy_task, tasks, state, jobs, f"policy {exp.name}")
    out = {}
    for snr in snrs:
        per = {}
        for pol in policies:
            rs = [r for r in res if r["task"][0] == pol and r["task"][1] == snr]
            if not rs:
                continue
            keys = [k for k in ERROR_KEYS if any(k in c for r in rs for c in r["curve"])]
            per[pol] = {k: [_finite_mean([r["curve"][m].get(k, np.nan) for r in rs]) for m in range(count)]
                        for k in keys}
            per[pol]["per_draw"] = {k: [[r["curve"][m].get(k, np.nan) for m in range(count)] for r in rs]
                                    for k in keys}
            per[pol]["draws"] = len(rs)
            per[pol]["unanswerable"] = [int(sum("error" in r["curve"][m] for r in rs)) for m in range(count)]
            per[pol]["fallback"] = [r["fallback"] for r in rs]
            per[pol]["picks"] = [r["picks"] for r in rs]
            per[pol]["selected"] = [[c["selected"] for c in r["curve"]] for r in rs]
            if pol == "suggested":
                ts = [t for r in rs for t in r["suggest_s"]]
                per[pol]["suggest_s"] = float(np.mean(ts)) if ts else None
        out[snr_key(snr)] = per
    return {"scene": exp.name, "sites": T["sites"], "count": count, "results": out}


def policy_checks(doc: dict) -> list:
    """Per scene, SNR and error kind: the fewest suggested palpations reaching the grid's last error, and
    the worst ratio suggested / grid at equal count."""
    rows = []
    for r in doc["scenes"]:
        for key, per in r["results"].items():
            if "grid" not in per or "suggested" not in per:
                continue
            for k in ERROR_KEYS:
                if k not in per["grid"]:
                    continue
                g, s = np.asarray(per["grid"][k], float), np.asarray(per["suggested"][k], float)
                reach = next((m + 1 for m in range(len(s)) if s[m] <= REACH * g[-1]), None)
                strict = next((m + 1 for m in range(len(s)) if s[m] <= g[-1]), None)
                ratio = np.where(np.isfinite(g) & np.isfinite(s), s / np.maximum(g, 1e-12), np.nan)
                worst = int(np.nanargmax(ratio)) if np.isfinite(ratio).any() else None
                lo, hi = ratio_interval(per, k)
                rows.append({"scene": r["scene"], "noise": key, "error": k, "grid_last": float(g[-1]),
                             "suggested_reaches_at": reach, "suggested_reaches_strictly_at": strict,
                             "worst_ratio": float(ratio[worst]) if worst is not None else None,
                             "worst_at": worst + 1 if worst is not None else None,
                             **_paired(per, k, worst),
                             "ratio_low": lo, "ratio_high": hi,
                             "worse_beyond_noise": None if lo is None else
                             [m + 1 for m in range(len(lo)) if np.isfinite(lo[m]) and lo[m] > RULE]})
    return rows


def ratio_interval(per: dict, k: str, boots: int = BOOTSTRAP, level: float = LEVEL, seed: int = 0) -> tuple:
    """Per count, the bootstrap interval (``level``, percentile) of the ratio of mean errors suggested / grid,
    the draws resampled in pairs (draw d of each policy carries the same noise); ``(None, None)`` below
    :data:`MIN_DRAWS` draws of each.  A count whose lower bound exceeds :data:`RULE` is worse than the rule
    allows beyond what the draws' noise explains."""
    g, s = _paired_draws(per, k, MIN_DRAWS)
    if g is None:
        return None, None
    n = len(g)
    idx = np.random.default_rng(seed).integers(0, n, (boots, n))
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.nanmean(s[idx], axis=1) / np.nanmean(g[idx], axis=1)          # (boots, counts)
    q = (1.0 - level) / 2.0
    lo, hi = np.nanquantile(ratio, [q, 1.0 - q], axis=0)
    return [float(v) for v in lo], [float(v) for v in hi]


def _paired_draws(per: dict, k: str, fewest: int) -> tuple:
    """``(grid, suggested)``: the per-draw curves of error ``k`` of the draws both policies have, (draws, counts)
    each; ``(None, None)`` below ``fewest`` of them."""
    gs, ss = (per[p].get("per_draw", {}).get(k) for p in ("grid", "suggested"))
    if not gs or not ss or min(len(gs), len(ss)) < fewest:
        return None, None
    n = min(len(gs), len(ss))
    return np.asarray(gs[:n], float), np.asarray(ss[:n], float)


def _paired(per: dict, k: str, m) -> dict:
    """At count index ``m``: the grid's spread over its noise draws (standard deviation over mean) and the mean
    and standard error of the ratio suggested / grid of draw d of each (common noise: palpation j of draw d
    carries the same noise in every policy), which tell a ratio of means from the draws' noise; None below
    two draws of each."""
    g, s = _paired_draws(per, k, 2)
    if m is None or g is None:
        return {"grid_spread": None, "paired_ratio": None, "paired_se": None}
    g, s = g[:, m], s[:, m]
    ok = np.isfinite(g) & np.isfinite(s) & (g > 0)
    if ok.sum() < 2:
        return {"grid_spread": None, "paired_ratio": None, "paired_se": None}
    q = s[ok] / g[ok]
    return {"grid_spread": float(np.std(g[ok], ddof=1) / np.mean(g[ok])), "paired_ratio": float(np.mean(q)),
            "paired_se": float(np.std(q, ddof=1) / np.sqrt(q.size))}


def merge(docs: list, order=("2D", "3D", "pelvis", "slender", "stalk")) -> dict:
    """One policy document from runs split by scene (e.g. more noise draws where the errors scatter most): a
    later document's scene replaces an earlier one's; the checks recomputed; ``draws`` and ``random_draws``
    those of the scenes kept, per scene where the runs differ."""
    scenes, runs = {}, {}
    for doc in docs:
        scenes.update({res["scene"]: res for res in doc["scenes"]})
        runs.update({res["scene"]: doc for res in doc["scenes"]})
    names = [n for n in order if n in scenes] + [n for n in scenes if n not in order]
    out = {**docs[0], "scenes": [scenes[n] for n in names]}
    for key in ("draws", "random_draws"):
        values = {n: _of_scene(runs[n].get(key), n) for n in names}
        out[key] = values if len(set(values.values())) > 1 else next(iter(values.values()), None)
    out["checks"] = policy_checks(out)
    return out


def _of_scene(value, scene: str):
    """A document's ``draws`` / ``random_draws`` for one scene (a merged document keeps them per scene)."""
    return value.get(scene) if isinstance(value, dict) else value


def policy_markdown(doc: dict) -> str:
    """Per scene and noise: the three policies' errors at every count, then the targets' figures."""
    lines = ["# Where to palpate next: error against the number of palpations", "",
             "`python -m cbc_ros.experiments uncertainty --part policy` (:mod:`cbc_ros.experiments.probe_policy`; "
             f"default estimator {DEFAULT}).  Errors as in `forces` (palpation at the held-out sites, % of d0; skin / "
             "interior force queries, %); SNR rows: mean over draws (random: also over site draws).", ""]
    for r in doc["scenes"]:
        for key, per in r["results"].items():
            pols = list(per)
            draws = "" if key == "noise-free" else " (noise draws: " + ", ".join(
                f"{p} {per[p].get('draws', 1)}" for p in pols) + ")"
            lines += [f"## {r['scene']}, {key}{draws}", "", "| palpations | " + " | ".join(
                f"{p} pal / skin / int" for p in pols) + " |", "|---|" + "---|" * len(pols)]
            for m in range(r["count"]):
                cells = [" / ".join(fmt(per[p][k][m]) for k in ERROR_KEYS if k in per[p])
                         + (f" ({per[p]['unanswerable'][m]} unanswerable)" if per[p]["unanswerable"][m] else "")
                         for p in pols]
                lines.append(f"| {m + 1} | " + " | ".join(cells) + " |")
            lines.append("")
    lines += ["## Targets", "", "Suggested reaches the grid's 12-palpation error (within 5 %; strictly) with <= 4 "
              "palpations on >= 2 scenes; suggested / grid at equal count <= 1.10 everywhere.", "",
              "Where the noise has several draws: at the worst count, the grid's spread over the draws (std / mean) "
              "and the ratio suggested / grid of draw d of each (the same noise on palpation j of draw d in every "
              "policy), mean +- standard error; from ten draws, the bootstrap interval (95 %, the draws resampled in "
              "pairs) of the ratio of mean errors at that count, and the counts whose interval lies above 1.10 (worse "
              "than the rule allows beyond the draws' noise).", "",
              "| scene | noise | error | grid at 12 | suggested reaches it at (strictly) | worst suggested / grid "
              "(count) | grid spread | paired ratio | interval | above 1.10 at |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for c in doc["checks"]:
        paired = "-" if c.get("paired_ratio") is None else f"{c['paired_ratio']:.2f} +- {c['paired_se']:.2f}"
        lo, hi, m = c.get("ratio_low"), c.get("ratio_high"), c.get("worst_at")
        band = "-" if lo is None or m is None else f"{fmt(lo[m - 1])}-{fmt(hi[m - 1])}"
        worse = c.get("worse_beyond_noise")
        above = "-" if worse is None else (", ".join(map(str, worse)) or "none")
        lines.append(f"| {c['scene']} | {c['noise']} | {c['error']} | {c['grid_last']:.2f} | "
                     f"{c['suggested_reaches_at'] or '-'} ({c['suggested_reaches_strictly_at'] or '-'}) | "
                     f"{fmt(c['worst_ratio'])} ({c['worst_at']}) | {fmt(c.get('grid_spread'))} | {paired} | "
                     f"{band} | {above} |")
    return "\n".join(lines) + "\n"


def policy_plot(doc: dict, path) -> None:
    """Error against the palpation count, a row per scene, a column per error kind (noise-free solid,
    SNR 20 dashed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    res = doc["scenes"]
    fig, axes = plt.subplots(len(res), 3, figsize=(12, 3.0 * len(res)), squeeze=False)
    colors = {"grid": "C0", "random": "C1", "suggested": "C2"}
    for i, r in enumerate(res):
        for j, k in enumerate(ERROR_KEYS):
            ax = axes[i][j]
            for key, per in r["results"].items():
                for pol, curves in per.items():
                    if k in curves:
                        x = np.arange(1, len(curves[k]) + 1)
                        ax.plot(x, curves[k], color=colors.get(pol, "k"), ls="-" if key == "noise-free" else "--",
                                marker=".", lw=1.1, label=f"{pol} {key}")
            ax.set_yscale("log")
            ax.set_xticks(np.arange(1, r["count"] + 1))
            ax.set_title(f"{r['scene']}: {k.replace('_pct', '').replace('_', ' ')}", fontsize=9)
            ax.set_xlabel("palpations")
            ax.set_ylabel("error (%)")
    if axes[0][0].get_legend_handles_labels()[0]:
        axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
