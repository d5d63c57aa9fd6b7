"""Shared experiment machinery: palpation rows with their ground truth, fitting an estimator from
(optionally noisy) observations, the paper's error, and a task map over worker processes.

Noise draws are seeded by (seed, experiment, row, trial) only, so every estimator sees the same noisy
observations and results do not depend on the number of worker processes.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import sys
import time
import zlib

import numpy as np

from cbc_ros.core.cbc.registry import make_estimator
from cbc_ros.core.cbc.roi import RoiSolver, delta
from cbc_ros.core.scene.interactions import (NEEDLE_TIP_DISPLACEMENT, add_noise, force_noise, needle_load,
                                             palpation_directions)
from . import probes as ia

log = logging.getLogger(__name__)


def palpation_rows(exp, obs_counts, eval_counts, rows=("same", "diff1", "diff2")) -> dict:
    """Ground truth per row: ``{row: {"obs": [(node, D, U)], "eval": (node, D, U)}}`` with probe node
    (ROI numbering), palpations D (q, d) and full-model ROI displacements U (q, n_roi, d)."""
    pts, layout = exp.roi.mesh.points, ia.LAYOUTS[exp.dim]
    D_obs = exp.d0 * palpation_directions(exp.dim, obs_counts)
    D_eval = exp.d0 * palpation_directions(exp.dim, eval_counts)
    cache = {}

    def truth(node, D):
        key = (node, D.tobytes())
        if key not in cache:
            cache[key] = exp.palpate([node], D[:, None, :])
        return cache[key]

    out = {}
    for row in rows:
        obs_f, eval_f = layout[row]
        obs = [ia.probe_node(pts, exp.probe_surface, f) for f in obs_f]
        ev = ia.probe_node(pts, exp.probe_surface, eval_f)
        out[row] = {"obs": [(n, D_obs, truth(n, D_obs)) for n in obs], "eval": (ev, D_eval, truth(ev, D_eval))}
    return out


def phantom_needle(exp):
    """A vertical needle near the ROI's top centre (off the grid lines) down to 60 % of the ROI's depth."""
    pts = exp.roi.mesh.points
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    entry = np.array([*(0.5 * (lo[:2] + hi[:2]) + np.array([0.07, 0.03]) * (hi[:2] - lo[:2])), hi[2]])
    return entry, entry - np.array([0.0, 0.0, 0.6 * (hi[2] - lo[2])])


def observations(exp):
    """The observation palpations of the needle benchmarks ``[(node, D, U)]``: on the phantoms Table I's
    diff2 row; on the pelvis Table I(B)'s three ring palpations around the needle's entry."""
    if exp.name != "pelvis":
        return palpation_rows(exp, ia.OBS_DIRECTIONS[exp.dim], ia.EVAL_DIRECTIONS[exp.dim], ("diff2",))["diff2"]["obs"]
    pts, roi = exp.roi.mesh.points, exp.roi
    entry, tip = (np.asarray(p) for p in exp.meta["needle_m"])
    load = needle_load(roi.mesh, np.setdiff1d(np.arange(roi.mesh.n_nodes), roi.fixed), entry, tip)
    probes = ia.ring_probes(pts, exp.probe_surface, entry, np.ptp(pts[:, :2], axis=0).min() / 3, 3, exclude=load.nodes)
    D = exp.d0 * np.array([[0.0, 0.0, 1.0]])
    return [(int(n), D, exp.palpate([n], D[:, None, :])) for n in probes]


def scaled_needle(exp, entry, tip, n_nodes: int = 8, tip_displacement: float = NEEDLE_TIP_DISPLACEMENT):
    """A needle on the ROI's free nodes scaled so that the full model's tip point moves ``tip_displacement``
    (:mod:`cbc_ros.core.scene.interactions`): ``(forces (n, d) on the ROI, truth (n, d) m, load, d0, force N)`` with
    d0 the largest nodal displacement of the truth in the ROI and the total force the load's scale."""
    roi = exp.roi
    free = np.setdiff1d(np.arange(roi.mesh.n_nodes), roi.fixed)
    load = needle_load(roi.mesh, free, np.asarray(entry, float), np.asarray(tip, float), n_nodes)
    F_full = np.zeros((exp.scene.full.n_nodes, roi.dim))
    F_full[exp.scene.sub.node_map[load.nodes]] = load.forces
    unit = exp.roi_part(exp.load(F_full)[0])
    scale = load.scale_for(unit, tip_displacement)
    truth = scale * unit
    return load.field(roi.mesh.n_nodes, scale), truth, load, float(np.linalg.norm(truth, axis=1).max()), scale


def fed(exp, name: str, observations, snr=None, rng=None, noise: str = "max"):
    """An estimator ``name`` fed every observation ``(node, D, U)`` or ``(node, D, U, R)`` with the probe's
    reaction forces R (q, 1, d) (a force sensor on the probe), with noise when snr is given
    (:func:`~cbc_ros.core.scene.interactions.add_noise`, ``noise`` its mode; with forces,
    :func:`~cbc_ros.core.scene.interactions.force_noise`, and the observations carry both noise levels, as
    a sensor's would, so that forces and displacements weigh by their noise).  Returns the estimator, not yet
    estimated."""
    est = make_estimator(name, exp.roi)
    for node, _, U, *rest in observations:
        known = np.append(exp.roi.fixed, node)
        for k, u in enumerate(U):
            kw = {}
            if rest and snr is None:
                kw["force"] = rest[0][k]
            elif rest:                      # a force sensor: both noise levels known, chi^2 weighting
                kw["force"], kw["sigma_f"] = force_noise(rest[0][k], snr, rng)
                kw["sigma"] = noise_sigma(u, snr, noise)
            est.update(u if snr is None else add_noise(u, known, snr, rng, noise), [node], **kw)
    return est


def fit(exp, name: str, observations, snr=None, rng=None, noise: str = "max"):
    """The Compliance :func:`fed`'s estimator estimates."""
    return fed(exp, name, observations, snr, rng, noise).estimate()


def noise_sigma(u: np.ndarray, snr: float, mode: str = "max") -> np.ndarray:
    """Per node, the standard deviation of one component of :func:`add_noise`'s noise (U(-a, a): a / sqrt 3);
    mode 'node' floors it at 1e-6 of the largest (a node at rest has no noise but needs a finite weight)."""
    norms = np.linalg.norm(u, axis=1)
    if mode == "max":
        a = np.full(len(u), norms.max() / snr)
    elif mode == "rms":
        a = np.full(len(u), np.sqrt(3.0) * np.sqrt(np.mean(u * u)) / snr)
    else:
        a = np.maximum(norms, 1e-6 * norms.max()) / snr
    return a / np.sqrt(3.0)


def palpation_error(solver: RoiSolver, evaluation, d0: float) -> float:
    """Mean of the paper's delta (fraction) over the evaluation palpations ``(node, D, U)``."""
    node, D, U = evaluation
    u = solver.solve(nodes=[node], values=D[:, None, :])
    return float(np.mean([delta(u[k], U[k], d0) for k in range(len(D))]))


def noise_rng(seed: int, *keys) -> np.random.Generator:
    """A generator seeded by the seed and string/int keys (stable across processes and runs)."""
    return np.random.default_rng([seed] + [zlib.crc32(str(k).encode()) for k in keys])


# -- a task map over forked workers ----------------------------------------------------------------
_STATE: dict = {}


def map_tasks(fn, tasks: list, state: dict, jobs: int = 1, label: str = "") -> list:
    """``[fn(state, t) for t in tasks]``, in ``jobs`` forked processes when jobs > 1; prints progress.

    fn must be a module-level function; ``state`` (scenes, factorisations) reaches the workers by fork.
    """
    _STATE.clear()
    _STATE.update(state, _fn=fn)
    start, results, n = time.perf_counter(), [], len(tasks)
    step = max(1, n // 10)
    if jobs > 1 and n > 1 and "fork" in mp.get_all_start_methods():
        with mp.get_context("fork").Pool(min(jobs, n)) as pool:
            for i, r in enumerate(pool.imap(_call, tasks), 1):
                results.append(r)
                _progress(label, i, n, step, start)
    else:
        for i, t in enumerate(tasks, 1):
            results.append(_call(t))
            _progress(label, i, n, step, start)
    return results


def _call(task):
    return _STATE["_fn"](_STATE, task)


def _progress(label, i, n, step, start):
    if i % step == 0 or i == n:
        print(f"  [{label}] {i}/{n} tasks, {time.perf_counter() - start:.1f} s", file=sys.stderr, flush=True)
