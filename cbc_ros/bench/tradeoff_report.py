"""Report of the speed/accuracy benchmark (:mod:`.tradeoff`): markdown tables, the Pareto plot, JSON."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

PLOT_FLOOR = 1e-4        # % : exact models (error at round-off) are drawn at this error on the log axis


def table(rows, pareto=()) -> str:
    """Markdown table of one scene's rows (errors in %, times in ms / s, memory in MiB)."""
    head = ("| model | DOFs | error all % | error tip % | force at unobserved skin / interior sites % "
            "| set-up s (asm + fact + est) | query median ms "
            "| query p99 ms | repeated load median / p99 ms | factor nnz | factor MiB | response MiB | Pareto |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lines.append(
            f"| {r['model']} | {r['dofs']} | {100 * r['err_all']:.3g} | {100 * r['err_tip']:.3g} "
            f"| {_pct(r.get('err_skin_force'))} / {_pct(r.get('err_interior_force'))} "
            f"| {r['setup_s']:.3f} ({r['setup_assembly_s']:.3f} + {r['setup_factorisation_s']:.3f} + "
            f"{r['setup_estimation_s']:.3f}) | {1e3 * r['query_median_s']:.3f} | {1e3 * r['query_p99_s']:.3f} "
            f"| {1e3 * r['query_repeat_median_s']:.3f} / {1e3 * r['query_repeat_p99_s']:.3f} | {r['factor_nnz']} | {r['factor_bytes'] / 2 ** 20:.2f} | {r['response_bytes'] / 2 ** 20:.2f} | {'*' if r['model'] in pareto else ''} |")
    return "\n".join(lines)


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.3g}"


def summary(name, res) -> str:
    """Cheapest model per accuracy target and the two target ratios of one scene, as markdown."""
    t = res["targets"]
    by = {r["model"]: r for r in res["rows"]}
    cheap = ", ".join(f"{100 * float(k):g} %: {v or 'none'}"
                      + (f" ({1e3 * by[v]['query_median_s']:.3f} ms)" if v else "") for k, v in res["cheapest"].items())
    met = lambda ok: "met" if ok else "NOT met"  # noqa: E731
    return (f"- cheapest model (least median query latency, ties within {res['latency_tie']:g} x broken by set-up time) per "
            f"all-node error target: {cheap}\n"
            f"- speed-up of `cbc {t['default']}` over `full` (median needle query at a new load set): {t['speedup']:.1f} x "
            f"(target >= 20 x: {met(t['speedup_met'])}); without its precomputed response matrix (one sparse "
            f"solve per query): {t['speedup_sparse']:.1f} x\n"
            f"- error of `cbc {t['default']}` / best conventional model at equal latency "
            f"(`{t['best_conventional']}`): {t['error_ratio']:.3f} (target <= 0.6: {met(t['error_ratio_met'])})")


def plot(results, path: Path) -> None:
    """Error (all nodes, %) against median query latency (ms), log axes, one panel per scene."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    styles = {"full": ("k", "s"), "exact": ("tab:purple", "D"), "cbc": ("tab:green", "o"),
              "conv": ("tab:red", "^"), "grown": ("tab:orange", "v")}
    fig, axes = plt.subplots(1, len(results), figsize=(6.5 * len(results), 5), squeeze=False)
    for ax, (name, res) in zip(axes[0], results.items()):
        rows = res["rows"]
        for kind, (colour, marker) in styles.items():
            sel = [r for r in rows if r["kind"] == kind]
            if sel:
                ax.scatter([1e3 * r["query_median_s"] for r in sel], [max(100 * r["err_all"], PLOT_FLOOR) for r in sel],
                           c=colour, marker=marker, label=kind, zorder=3)
        for r in rows:
            ax.annotate(r["model"], (1e3 * r["query_median_s"], max(100 * r["err_all"], PLOT_FLOOR)), fontsize=6,
                        xytext=(3, 3), textcoords="offset points")
        front = [r for r in sorted(rows, key=lambda r: r["query_median_s"]) if r["model"] in res["pareto"]]
        ax.step([1e3 * r["query_median_s"] for r in front], [max(100 * r["err_all"], PLOT_FLOOR) for r in front],
                where="post", c="grey", ls="--", label="Pareto front", zorder=2)
        ax.set(xscale="log", yscale="log", xlabel="median needle-query latency (ms)",
               ylabel="error over the paper's ROI nodes (% of d0)", title=name)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def write(results, out: Path) -> str:
    """Write tradeoff.md / .png / .json to ``out``; returns the markdown."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    parts = ["# Speed against accuracy (needle queries)", ""]
    for name, res in results.items():
        nd = res["needle"]
        parts += [f"## {name}", "", f"needle {np.round(nd['entry_m'], 4).tolist()} -> {np.round(nd['tip_m'], 4).tolist()} m, "
                  f"{nd['nodes']} loaded nodes, {nd['force_N']:.3g} N; {res['rows'][0]['queries']} queries per model; "
                  f"scene run {res['seconds']:.1f} s", "", table(res["rows"], res["pareto"]), "", summary(name, res), ""]
    parts += ["![error against latency](tradeoff.png)", ""]
    md = "\n".join(parts)
    (out / "tradeoff.md").write_text(md)
    (out / "tradeoff.json").write_text(json.dumps(results, indent=1))
    plot(results, out / "tradeoff.png")
    return md
