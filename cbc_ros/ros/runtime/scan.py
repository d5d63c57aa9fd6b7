"""What one scan of the phantom scanner observes: the full model palpated, the tracker's (noisy) view of it, and
the force sensor on the probe.  Plain functions, no Node (:mod:`cbc_ros.ros.nodes.scanner_node` calls them).

- :func:`probe_nodes`: where a probe position presses: the nearest full-mesh node of the ROI not held.
- :func:`palpate`: the full model with the probe's displacement prescribed (one Schur complement on the
  scanner's factorisation): the ROI's displacements and the probe's reaction, the force the probe applies
  to the body at its node (``K_full u`` at the prescribed DOFs, so ``f . g > 0``).
- :func:`observed`: the layout's view of the field with the displacement noise of NOTES item 8 (U(-a, a),
  a = max |u| over the observed points / snr; the probe and fixed nodes exact).
- :func:`sensed_force`: the force sensor's reading with Gaussian noise per component, ``sigma_f = max|f| /
  snr`` (:func:`~cbc_ros.core.scene.interactions.force_noise`), reported with it; without noise (snr 0, or
  a zero force) no sigma_f.
"""
from __future__ import annotations

import numpy as np

from cbc_ros.core.linalg.solve import node_dofs
from cbc_ros.core.scene.interactions import add_noise, force_noise


def probe_nodes(scene, points) -> np.ndarray:
    """Full-mesh node nearest to each point among the ROI nodes that are not fixed."""
    roi_nodes = np.setdiff1d(scene.sub.node_map, scene.fixed)
    pts = np.asarray(points, float).reshape(-1, scene.dim)
    dist = np.linalg.norm(scene.full.points[roi_nodes][None] - pts[:, None], axis=2)
    return roi_nodes[dist.argmin(axis=1)]


def palpate(solver, scene, node: int, value) -> tuple:
    """``(u (n_roi, d) m, probe ROI node, reaction (1, d) N)`` of full-mesh ``node`` moved by ``value`` (d,)
    m, from ``solver`` (a :class:`~cbc_ros.core.linalg.solve.LinearSolver` of ``scene.K_full`` with its fixed
    nodes held)."""
    d = scene.dim
    dofs = node_dofs([node], d)
    u, r = solver.solve(extra_dofs=dofs, extra_values=np.asarray(value, float))
    return u.reshape(-1, d)[scene.sub.node_map], int(scene.sub.full_to_sub[node]), r[dofs].reshape(1, d)


def observed(u_roi: np.ndarray, layout, known_rows, snr: float, rng) -> np.ndarray:
    """The displacements at ``layout``'s points, with noise when ``snr`` > 0 (rows ``known_rows`` exact)."""
    u = u_roi if layout.full else layout.W @ u_roi
    return add_noise(u, known_rows, snr, rng, "max") if snr > 0 else u


def sensed_force(reaction: np.ndarray, snr: float, rng) -> tuple:
    """``(force (p, d) N, sigma_f N or None)``: the sensor's reading of the probe ``reaction``, noisy when
    ``snr`` > 0 and the reaction is not zero (a probe that does not move: no noise scale, the zero exact)."""
    if snr > 0 and np.any(reaction):
        return force_noise(reaction, snr, rng)
    return np.asarray(reaction, float), None
