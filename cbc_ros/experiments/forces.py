"""What the server serves, on every shipped scene: force queries at sites no observation touched.

``python -m cbc_ros.experiments forces --out DIR`` writes ``forces.json/.md/.png`` (with ``--directions ring``,
``forces_ring.*``: the observed palpations go round the up axis and push instead of
the paper's grid; with ``--directions both``, ``forces_both.*``: the grid's, then the ring's;
:func:`~cbc_ros.core.scene.interactions.scan_directions`).  Per scene, the same
protocol: six probe sites spread over the probe surface by farthest-point sampling (from the node nearest
its centroid); palpations at the first three (3 directions in 2D, 9 in 3D, magnitude d0) are observed, noise-free
and at SNR 20 (NOTES item 8, ``--trials`` draws), by displacements only and, for :data:`FORCE_ESTIMATORS`,
with the probe's reaction force too (a force sensor on the probe, noise at the same SNR); the evaluation is

- palpation: the paper's delta (% of d0) at the other three sites, the same directions;
- skin force: a force along each frame axis at each of the other three sites, and
- interior force: the same at the two interior ROI nodes nearest the ROI's centroid and nearest the
  midpoint between it and the ROI's deepest point: mean nodal error over the ROI / the true field's
  largest nodal displacement (%), averaged over the queries

for the exact compliance, every registered estimator and the scene's conventional boundaries.  Every number
comes from the full model (one factorisation per scene).
"""
from __future__ import annotations

import numpy as np

from cbc_ros.core.cbc.condensation import exact_compliance_matrix
from cbc_ros.core.cbc.roi import RoiSolver, delta
from cbc_ros.core.scene.interactions import palpation_directions, scan_directions
from . import probes as ia
from .evaluation import fit, noise_rng

FORCE_N = 1e-3
FORCE_ESTIMATORS = ("oe_padding", "oe_block")      # estimators also run with force-sensed palpations


def spread_sites(points: np.ndarray, candidates: np.ndarray, k: int) -> list:
    """k ``candidates`` spread by farthest-point sampling, from the one nearest their centroid."""
    cand = np.asarray(candidates, np.int64)
    if cand.size == 0 or k <= 0:
        return []
    pts = points[cand]
    chosen = [int(np.argmin(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))]
    dist = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    while len(chosen) < min(k, cand.size):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(pts - pts[chosen[-1]], axis=1))
    return [int(cand[i]) for i in chosen]


def interior_sites(roi) -> list:
    """The interior ROI nodes nearest the centroid and nearest the midpoint to the deepest point."""
    pts, inner = roi.mesh.points, roi.classes["interior"]
    if inner.size == 0:
        return []
    centre = pts.mean(axis=0)
    deep = pts[np.argmin(pts @ roi.up)]
    out = []
    for target in (centre, 0.5 * (centre + deep)):
        order = inner[np.argsort(np.linalg.norm(pts[inner] - target, axis=1))]
        out.append(int(next(n for n in order if n not in out)))
    return out


def truth(exp, directions: str = "grid") -> dict:
    """Observed palpations, held-out palpations and force queries with their full-model answers; directions
    'grid' (the paper's grid, as Table I), 'ring' or 'both' (:func:`~cbc_ros.core.scene.interactions.scan_directions`:
    the grid's distinct directions, then the ring's it lacks; it refuses any other kind by name)."""
    roi, d = exp.roi, exp.dim
    sites = spread_sites(roi.mesh.points, exp.probe_surface, 6)
    D = exp.d0 * (palpation_directions(d, ia.OBS_DIRECTIONS[d]) if directions == "grid" else
                  scan_directions(directions, d, ia.OBS_DIRECTIONS[d], roi.up))
    obs = [(n, D, *exp.palpate([n], D[:, None, :], reactions=True)) for n in sites[:3]]
    held = [(n, D, exp.palpate([n], D[:, None, :])) for n in sites[3:]]
    axes = np.eye(d)
    queries = {}
    for kind, nodes in (("skin", sites[3:]), ("interior", interior_sites(roi))):
        F = np.zeros((len(nodes) * d, roi.mesh.n_nodes, d))
        for i, n in enumerate(nodes):
            F[i * d:(i + 1) * d, n] = FORCE_N * axes
        F_full = np.zeros((len(F), exp.scene.full.n_nodes, d))
        F_full[:, exp.scene.sub.node_map] = F
        queries[kind] = (F, exp.roi_part(exp.load(F_full)))
    return {"sites": sites, "obs": obs, "held": held, "queries": queries}


def errors(exp, T, solver: RoiSolver) -> dict:
    """The three errors of the module docstring (%) of one ROI model."""
    pal = []
    for node, D, U in T["held"]:
        u = solver.solve(nodes=[node], values=D[:, None, :])
        pal += [delta(u[k], U[k], exp.d0) for k in range(len(D))]
    out = {"palpation_pct": 100 * float(np.mean(pal))}
    for kind, (F, U) in T["queries"].items():
        if len(F):
            V = solver.solve(forces=F)
            rel = np.linalg.norm(V - U, axis=2).mean(axis=1) / np.linalg.norm(U, axis=2).max(axis=1)
            out[f"{kind}_force_pct"] = 100 * float(np.mean(rel))
    return out


def run(exp, estimators, snr: float = 20.0, trials: int = 3, seed: int = 0, with_force=FORCE_ESTIMATORS,
        directions: str = "grid") -> dict:
    """Rows per model: noise-free and SNR ``snr`` (mean over ``trials`` draws) errors; the estimators in
    ``with_force`` also with force-sensed palpations (the probe's reaction, at the same SNR); ``directions``
    of :func:`truth`."""
    T = truth(exp, directions)
    rows = {"exact C": {"noise-free": errors(exp, T, RoiSolver(exp.roi, exact_compliance_matrix(exp.scene)))}}
    for name, kw in exp.baselines.items():
        rows[name] = {"noise-free": errors(exp, T, RoiSolver(exp.roi, **kw))}
    plain = [(node, D, U) for node, D, U, _ in T["obs"]]
    cases = [(name, name, plain) for name in estimators]
    cases += [(f"{name} + probe force", name, T["obs"]) for name in estimators if name in with_force]
    for label, name, obs in cases:
        try:
            comp = fit(exp, name, obs)
            row = {"noise-free": errors(exp, T, RoiSolver(exp.roi, comp)), "selected": comp.meta.get("selected")}
            draws = [errors(exp, T, RoiSolver(exp.roi, fit(exp, name, obs, snr, noise_rng(seed, exp.name, t))))
                     for t in range(trials)]
            row[f"SNR {snr:g}"] = {k: float(np.mean([d[k] for d in draws])) for k in draws[0]}
        except ValueError as exc:                      # an estimator that cannot fit these observations
            row = {"error": f"{type(exc).__name__}: {exc}"}
        rows[label] = row
    meta = {"sites": T["sites"], "interior_sites": interior_sites(exp.roi), "d0_m": exp.d0, **exp.meta}
    return {"scene": exp.name, "meta": meta, "rows": rows}


def markdown(results: list, directions: str = "grid") -> str:
    """One table per scene: palpation / skin force / interior force, noise-free and at SNR 20; ``directions``
    those :func:`run` observed."""
    option = "" if directions == "grid" else f" --directions {directions}"
    lines = ["# Force queries at unobserved sites, every shipped scene", "",
             f"`python -m cbc_ros.experiments forces{option} --out DIR` (:mod:`cbc_ros.experiments.forces`): "
             "palpation % of d0; force: mean nodal error / max of the true field, %; three observed probes.", ""]
    for res in results:
        lines += [f"## {res['scene']}", "", "| model | palpation | skin force | interior force | SNR 20: palpation "
                  "| skin force | interior force |", "|---|---|---|---|---|---|---|"]
        for name, row in res["rows"].items():
            if "error" in row:
                lines.append(f"| {name} | {row['error']} | | | | | |")
                continue
            cells = []
            for key in ("noise-free", "SNR 20"):
                r = row.get(key, {})
                cells += [f"{r[k]:.2f}" if k in r else "" for k in ("palpation_pct", "skin_force_pct",
                                                                       "interior_force_pct")]
            label = name + (f" ({row['selected']})" if row.get("selected") else "")
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def plot(results: list, path) -> None:
    """Skin and interior force errors (noise-free, log scale) per model, one panel per scene."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 4.2), squeeze=False)
    for ax, res in zip(axes[0], results):
        names = [n for n, r in res["rows"].items() if "noise-free" in r]
        x = np.arange(len(names))
        for j, (key, label) in enumerate((("skin_force_pct", "skin force"), ("interior_force_pct", "interior force"),
                                          ("palpation_pct", "palpation"))):
            vals = [max(res["rows"][n]["noise-free"].get(key, np.nan), 1e-3) for n in names]
            ax.bar(x + (j - 1) * 0.27, vals, 0.27, label=label)
        ax.set_yscale("log")
        ax.set_xticks(x, names, rotation=70, fontsize=7)
        ax.set_title(res["scene"])
        ax.set_ylabel("error (%)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
