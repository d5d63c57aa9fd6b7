"""PNG plots of the experiments (matplotlib, Agg backend: no display needed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_fig3(res: dict, path: Path) -> None:
    """Fig. 3: noisy mean error (%) against M with one-standard-deviation bars; baselines dashed."""
    plt = _pyplot()
    rows = list(res["rows"])
    fig, axes = plt.subplots(1, len(rows), figsize=(5.5 * len(rows), 4.2), sharey=True, squeeze=False)
    for ax, row in zip(axes[0], rows):
        r = res["rows"][row]
        for name, v in r["noisy"].items():
            ax.errorbar(res["M"], v["mean"], yerr=v["std"], marker="o", capsize=3, label=name)
        for name, v in r["baselines"].items():
            ax.axhline(v, ls="--", color="grey", lw=1)
            ax.annotate(name, (res["M"][-1], v), textcoords="offset points", xytext=(-4, 3), ha="right",
                        fontsize=8, color="grey")
        ax.set(title=f"2D {row}, SNR {res['snr']:g} (mean of {res['trials']})", xlabel="observations M",
               ylabel="average error delta (%)")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_table1(tables: dict, pelvis: dict | None, path: Path) -> None:
    """Grouped bars: Table I(A) per phantom and row (clean solid, noisy dotted, baselines hatched, one
    colour per method), Table I(B) all nodes and tip."""
    plt = _pyplot()
    panels = len(tables) + (1 if pelvis else 0)
    fig, axes = plt.subplots(1, panels, figsize=(6 * panels, 5.0), squeeze=False)
    colours = {}

    def colour(name):
        return colours.setdefault(name, f"C{len(colours) % 10}")

    for ax, (dim, res) in zip(axes[0], tables.items()):
        rows = list(res["rows"])
        first = res["rows"][rows[0]]
        series = [(b, [res["rows"][r]["baselines"][b] for r in rows], "//", colour(b)) for b in first["baselines"]]
        for e in first["clean"]:
            series.append((e, [res["rows"][r]["clean"][e] for r in rows], "", colour(e)))
            series.append((f"{e} noisy", [res["rows"][r]["noisy"][e]["mean"] for r in rows], "..", colour(e)))
        _bars(ax, rows, series)
        ax.set(title=f"Table I(A) {dim}", ylabel="average error delta (%)")
    if pelvis:
        ax = axes[0][-1]
        keys = ("all_pct", "tip_pct")
        series = [(n, [m[k] for k in keys], "//" if n in ("only bone", "all") else "", colour(n))
                  for n, m in pelvis["methods"].items()]
        _bars(ax, ["all nodes", "needle tip"], series)
        ax.set(title="Table I(B) pelvis", ylabel="error (% of d0)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _bars(ax, groups, series):
    width = 0.8 / max(len(series), 1)
    x = np.arange(len(groups))
    for k, (label, values, hatch, colour) in enumerate(series):
        ax.bar(x + (k - (len(series) - 1) / 2) * width, values, width, label=label, hatch=hatch, color=colour,
               edgecolor="black" if hatch else colour, linewidth=0.4)
    ax.set_xticks(x, groups)
    ax.set_yscale("log")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.08))
