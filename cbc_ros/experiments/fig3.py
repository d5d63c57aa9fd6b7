"""Fig. 3: error against the number of observations M on the 2D phantom, rows ``same`` and ``diff1``.

For each M the probe is palpated in the M directions ``(cos(pi i/M), sin(pi i/M))``, i = 1..M; every
estimator is fitted from ``trials`` noisy draws (SNR ``snr``) and from the noise-free observations, and
scored on the same seven evaluation palpations as Table I.  The conventional baselines do not depend
on M and are reported once per row.
"""
from __future__ import annotations

import time

import numpy as np

from cbc_ros.core.cbc.registry import ESTIMATORS
from cbc_ros.core.cbc.roi import RoiSolver
from . import probes as ia
from .evaluation import fit, map_tasks, noise_rng, palpation_error, palpation_rows

DEFAULT_MS = (1, 2, 3, 4, 5, 6, 8, 10)


def fig3(exp, Ms=DEFAULT_MS, estimators=None, snr: float = 20.0, trials: int = 10, seed: int = 0, jobs: int = 1,
         eval_counts=None, rows=("same", "diff1"), noise: str = "max") -> dict:
    """``{"M": [...], "rows": {row: {"baselines", "clean": {est: [...]}, "noisy": {est: {"mean", "std"}}}}}`` (%)."""
    estimators = list(ESTIMATORS) if estimators is None else list(estimators)
    eval_counts = ia.EVAL_DIRECTIONS[exp.dim] if eval_counts is None else tuple(eval_counts)
    Ms = [int(M) for M in Ms]
    data = {M: palpation_rows(exp, (M,) if exp.dim == 2 else (M, M), eval_counts, rows) for M in Ms}
    out = {"scene": exp.meta, "d0_m": exp.d0, "snr": snr, "noise": noise, "trials": trials, "seed": seed, "M": Ms, "rows": {}}
    for row in rows:
        ev = data[Ms[0]][row]["eval"]
        base = {name: 100 * palpation_error(RoiSolver(exp.roi, **kw), ev, exp.d0) for name, kw in exp.baselines.items()}
        out["rows"][row] = {"baselines": base, "clean": {n: [None] * len(Ms) for n in estimators},
                            "noisy": {n: {"trials": [[] for _ in Ms]} for n in estimators}}
    tasks = [(M, row, name, t) for name in estimators for M in Ms for row in rows for t in [None] + list(range(trials))]
    state = {"exp": exp, "data": data, "snr": snr, "seed": seed, "noise": noise}
    results = map_tasks(_task, tasks, state, jobs, "fig3")
    seconds = dict.fromkeys(estimators, 0.0)
    for (M, row, name, t), (err, sec) in zip(tasks, results):
        seconds[name] += sec
        r, k = out["rows"][row], Ms.index(M)
        if t is None:
            r["clean"][name][k] = err
        else:
            r["noisy"][name]["trials"][k].append(err)
    for r in out["rows"].values():
        for v in r["noisy"].values():
            v["mean"] = [float(np.mean(x)) for x in v["trials"]]
            v["std"] = [float(np.std(x)) for x in v["trials"]]
    out["estimator_seconds"] = seconds
    return out


def _task(state, task):
    M, row, name, trial = task
    exp, rd = state["exp"], state["data"][M][row]
    start = time.perf_counter()
    rng = None if trial is None else noise_rng(state["seed"], "fig3", exp.name, M, row, trial)
    C = fit(exp, name, rd["obs"], None if trial is None else state["snr"], rng, state["noise"])
    err = 100 * palpation_error(RoiSolver(exp.roi, C), rd["eval"], exp.d0)
    return err, time.perf_counter() - start
