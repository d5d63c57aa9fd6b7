"""Probe layouts of the experiments: probe nodes of the paper's rows and the pelvis probes.

The physics of the interactions has one definition, in :mod:`cbc_ros.core.scene.interactions`: palpation
directions (NOTES item 6), the SNR noise (NOTES item 8) and the needle load (paper III-D; the module
docstring there says how it is built and scaled).  Here: the probe nodes, the free top-surface ROI
nodes nearest to fixed fractions of the ROI's top face (``LAYOUTS``), the numbers of palpation
directions of Table I, and the pelvis palpations around the needle entry (:func:`ring_probes`).
"""
from __future__ import annotations

import numpy as np

# Probe layouts on the ROI top face as fractions of its horizontal extent: row -> (observed, evaluated).
# same: observe and evaluate at one node; diff1: evaluate at another node than the observed one;
# diff2: observations at several nodes (more linearly independent observations), evaluated as diff1.
LAYOUTS = {
    2: {"same": ([(1 / 2,)], (1 / 2,)),
        "diff1": ([(1 / 3,)], (2 / 3,)),
        "diff2": ([(1 / 6,), (1 / 3,), (5 / 6,)], (2 / 3,))},
    3: {"same": ([(1 / 2, 1 / 2)], (1 / 2, 1 / 2)),
        "diff1": ([(1 / 3, 1 / 3)], (2 / 3, 2 / 3)),
        "diff2": ([(1 / 3, 1 / 3), (2 / 3, 1 / 6), (1 / 6, 2 / 3)], (2 / 3, 2 / 3))},
}
EVAL_DIRECTIONS = {2: (7,), 3: (3, 3)}        # Table I: seven evaluations in 2D, m = n = 3 in 3D
OBS_DIRECTIONS = {2: (3,), 3: (3, 3)}         # Table I: three observations in 2D, m = n = 3 in 3D


def probe_node(points: np.ndarray, surface: np.ndarray, fractions) -> int:
    """The node of ``surface`` nearest to the point at ``fractions`` of the horizontal extent of the
    top face (the last axis is vertical), in ROI numbering."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    target = hi.copy()
    target[:-1] = lo[:-1] + np.asarray(fractions, float) * (hi[:-1] - lo[:-1])
    return int(surface[np.argmin(np.linalg.norm(points[surface] - target, axis=1))])


def ring_probes(points: np.ndarray, surface: np.ndarray, centre, radius: float, k: int = 3,
                exclude=()) -> np.ndarray:
    """k distinct ``surface`` nodes (not in ``exclude``) nearest to points on a horizontal circle (radius,
    around centre), at angles 90 + 360 j / k degrees (the pelvis palpations around the needle entry)."""
    angles = np.radians(90.0 + 360.0 * np.arange(k) / k)
    surface = np.setdiff1d(surface, np.asarray(exclude, np.int64))
    if surface.size < k:
        raise ValueError(f"{k} probes requested but only {surface.size} probe-surface nodes are available")
    chosen = []
    for a in angles:
        target = np.asarray(centre, float) + radius * np.array([np.cos(a), np.sin(a), 0.0])
        order = surface[np.argsort(np.linalg.norm(points[surface] - target, axis=1))]
        chosen.append(int(next(n for n in order if n not in chosen)))
    return np.array(chosen)
