"""The demo's picture: the deformed ROI near the needle plane (matplotlib, Agg backend)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def plot(roi, entry, tip, answers, baseline, path: Path) -> Path:
    """Mid-plane slab of the ROI (|x - needle x| < 6 mm): rest and deformed nodes, coloured by |u|."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = roi.mesh.points
    slab = np.abs(p[:, 0] - entry[0]) < 0.006
    panels = [("ground truth (full model)", answers["truth"]), ("CBC output-error padding",
              answers["CBC output-error padding"]), (baseline, answers[baseline])]
    vmax = 1e3 * max(np.linalg.norm(u[slab], axis=1).max() for _, u in panels)
    fig, axes = plt.subplots(1, 3, figsize=(10, 5.6), sharex=True, sharey=True, constrained_layout=True)
    for ax, (title, u) in zip(axes, panels):
        q = 1e3 * (p[slab] + u[slab])
        ax.scatter(1e3 * p[slab, 1], 1e3 * p[slab, 2], s=6, c="0.75")
        sc = ax.scatter(q[:, 1], q[:, 2], s=14, c=1e3 * np.linalg.norm(u[slab], axis=1), vmin=0, vmax=vmax,
                        cmap="viridis")
        ax.plot(1e3 * np.array([entry[1], tip[1]]), 1e3 * np.array([entry[2], tip[2]]), "r-", lw=2, alpha=0.5, zorder=0)
        ax.set_title(title)
        ax.set_xlabel("y (mm)")
        ax.set_aspect("equal")
    axes[0].set_ylabel("z (mm)")
    fig.colorbar(sc, ax=axes, label="|u| (mm)")
    fig.suptitle("Deformed ROI near the needle plane (grey: rest positions; red: needle)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
