"""Tracking: the default estimator under change detection (:mod:`cbc_ros.core.cbc.change`) on a stream of
palpations whose body changes after observation ``CHANGE_AT`` (:mod:`.bodies`: exterior x3, x1/3, a held
region), on the 3D phantom and the pelvis, at SNR 20 (issue 23).

The stream cycles over the probe nodes (3D phantom: Table I's diff2 nodes; pelvis: three ring probes
around the needle entry) and the nine 3D palpation directions (m = n = 3), one noise draw per observation
(NOTES item 8).  After every observation the tracker is refitted and evaluated at an unseen node (3D:
the diff1 evaluation node; pelvis: a fourth ring probe), nine directions, against the ground truth of
the body of the moment (the paper's delta, % of d0).  References: ``fresh``, the estimator fed only the
changed body's observations of the stream (all of them), and ``today``, the plain estimator without
detection or forgetting, at the stream's end.  Targets (defaults): the tracker within ``RECOVERY_RATIO``
x fresh within ``RECOVERY_WITHIN`` observations after the change; without a change its final error within
``STEADY_RATIO`` of today's.  :func:`calibrate` measures the false alarms on a long stationary stream.
"""
from __future__ import annotations

import numpy as np

from cbc_ros.core.cbc.change import ChangeDetector
from cbc_ros.core.cbc.registry import DEFAULT, make_estimator
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.scene.interactions import add_noise, palpation_directions
from . import probes as ia
from .bodies import CHANGES, changed
from .evaluation import map_tasks, noise_rng, palpation_error

CHANGE_AT, LENGTH = 30, 45
RECOVERY_WITHIN, RECOVERY_RATIO, STEADY_RATIO = 10, 1.2, 1.05


def probe_plan(exp):
    """``(observed probe nodes, evaluation node)`` of the scene (module docstring)."""
    pts = exp.roi.mesh.points
    if exp.name == "pelvis":
        ring = ia.ring_probes(pts, exp.probe_surface, exp.meta["needle_m"][0],
                              np.ptp(pts[:, :2], axis=0).min() / 3, 4)
        return [int(n) for n in ring[:3]], int(ring[3])
    lay = ia.LAYOUTS[3]
    return [ia.probe_node(pts, exp.probe_surface, f) for f in lay["diff2"][0]], \
        ia.probe_node(pts, exp.probe_surface, lay["diff1"][1])


class Body:
    """A body's ground truth for the stream: palpations at the probes and the evaluation set, cached."""

    def __init__(self, exp, probes, ev):
        self.exp, self.D = exp, exp.d0 * palpation_directions(3, (3, 3))
        self.U = {n: exp.palpate([n], self.D[:, None, :]) for n in probes}
        self.eval = (ev, self.D, exp.palpate([ev], self.D[:, None, :]))

    def observation(self, i: int, probes, snr, rng):
        """Stream element i: ``(node, noisy field)``."""
        node = probes[i % len(probes)]
        u = self.U[node][(i // len(probes)) % len(self.D)]
        return node, add_noise(u, np.append(self.exp.roi.fixed, node), snr, rng)

    def error(self, C) -> float:
        """The paper's delta (%) of compliance C at the evaluation node."""
        return 100 * palpation_error(RoiSolver(self.exp.roi, C), self.eval, self.exp.d0)


def stream(state, task) -> dict:
    """One (scene, change) stream: the tracker's error after every observation and the references."""
    label, change = task
    exp = state["scenes"][label]
    probes, ev = probe_plan(exp)
    before = Body(exp, probes, ev)
    after = before if change is None else Body(changed(exp, change), probes, ev)
    rng = noise_rng(state["seed"], "tracking", label, str(change))
    tracker = ChangeDetector(make_estimator(DEFAULT, exp.roi))
    today, fresh = make_estimator(DEFAULT, exp.roi), make_estimator(DEFAULT, exp.roi)
    errors, decisions = [], []
    for i in range(state["length"]):
        body = before if i < state["change_at"] else after
        node, u = body.observation(i, probes, state["snr"], rng)
        decisions.append(tracker.update(u, [node]))
        today.update(u, [node])
        if body is after and change is not None:
            fresh.update(u, [node])
        errors.append(body.error(tracker.estimate()))
    out = {"scene": label, "change": change, "errors": errors, "today": after.error(today.estimate()),
           "detections": [d["observation"] for d in decisions if d["change"]],
           "r": [d["r"] for d in decisions], "counts": tracker.counts}
    if change is not None:
        out["fresh"] = after.error(fresh.estimate())
    return out


def tracking(scenes: dict, snr: float = 20.0, seed: int = 0, jobs: int = 1, length: int = LENGTH,
             change_at: int = CHANGE_AT) -> dict:
    """Every scene (label -> ExperimentScene) with no change and each of ``CHANGES``; JSON-ready."""
    tasks = [(label, ch) for label in scenes for ch in [None, *CHANGES]]
    state = {"scenes": scenes, "snr": snr, "seed": seed, "length": length, "change_at": change_at}
    runs = map_tasks(stream, tasks, state, jobs, "tracking")
    doc = {"snr": snr, "seed": seed, "length": length, "change_at": change_at, "estimator": DEFAULT, "runs": runs}
    doc["targets"] = targets(doc)
    return doc


def targets(doc: dict) -> list:
    """Recovery (changed streams) and steady state (unchanged streams) against the module's ratios."""
    rows, c = [], doc["change_at"]
    for run in doc["runs"]:
        e = run["errors"]
        if run["change"] is None:
            rows.append({"scene": run["scene"], "change": "none", "target": f"final <= {STEADY_RATIO} x today",
                         "value": e[-1] / run["today"], "met": bool(e[-1] <= STEADY_RATIO * run["today"]
                                                                   and not run["detections"])})
            continue
        window = e[c:c + RECOVERY_WITHIN]
        hit = next((k + 1 for k, v in enumerate(window) if v <= RECOVERY_RATIO * run["fresh"]), None)
        rows.append({"scene": run["scene"], "change": run["change"],
                     "target": f"<= {RECOVERY_RATIO} x fresh within {RECOVERY_WITHIN}",
                     "value": e[c + RECOVERY_WITHIN - 1] / run["fresh"], "recovered_after": hit, "met": hit is not None})
    return rows


def calibrate(exp, n: int = 2000, refit_every: int = 50, snr: float = 20.0, seed: int = 0) -> dict:
    """False alarms on ``n`` stationary observations of the stream (action 'warn', so an alarm changes
    nothing); the model that predicts is refitted after each of the first ``refit_every`` observations (as
    in the streams and the node), then every ``refit_every`` (a stand-in for refitting after each: 2,000
    fits take about an hour here)."""
    probes, ev = probe_plan(exp)
    body = Body(exp, probes, ev)
    rng = noise_rng(seed, "tracking-calibration", exp.name)
    tracker = ChangeDetector(make_estimator(DEFAULT, exp.roi), action="warn")
    rs, cusum = [], []
    for i in range(n):
        node, u = body.observation(i, probes, snr, rng)
        d = tracker.update(u, [node])
        if d["r"] is not None:
            rs.append(d["r"])
            cusum.append(d["cusum"])
        if i < refit_every or (i + 1) % refit_every == 0:
            tracker.estimate()
    rs = np.asarray(rs)
    return {"scene": exp.name, "observations": n, "tested": int(rs.size), "refit_every": refit_every, "snr": snr,
            "threshold": tracker.threshold, "cusum_limit": tracker.cusum_limit, "drift": tracker.drift,
            "false_alarms": int(tracker.counts["changes"]), "r_max": float(rs.max()), "cusum_max": float(max(cusum)), "r_quantiles": {q: float(np.quantile(rs, float(q)))
                                                     for q in ("0.5", "0.99", "0.999")}}


def markdown(doc: dict) -> str:
    """The targets table (errors in % of d0), then the calibration line."""
    c = doc["change_at"]
    lines = ["| scene | change | detected at | tracker at +1 / +%d | fresh fit | without detection | ratio | "
             "target | met |" % RECOVERY_WITHIN, "|---|---|---|---|---|---|---|---|---|"]
    runs = {(r["scene"], r["change"] or "none"): r for r in doc["runs"]}
    for t in doc["targets"]:
        run = runs[(t["scene"], t["change"])]
        e = run["errors"]
        extra = f" (within at +{t['recovered_after']})" if t.get("recovered_after") else ""
        now = f"{e[c]:.2f} / {e[min(c + RECOVERY_WITHIN, len(e)) - 1]:.2f}" if "fresh" in run else f"final {e[-1]:.2f}"
        fresh = f"{run['fresh']:.2f}" if "fresh" in run else "-"
        lines.append(f"| {t['scene']} | {t['change']} | {run['detections'] or '-'} | {now} | {fresh} | "
                     f"{run['today']:.2f} | {t['value']:.2f}{extra} | {t['target']} | {'yes' if t['met'] else 'NO'} |")
    cal = doc.get("calibration")
    if cal:
        lines += ["", f"Calibration ({cal['scene']}, SNR {cal['snr']:g}): {cal['false_alarms']} false alarm(s) in "
                      f"{cal['tested']} tested of {cal['observations']} stationary observations (refit after each "
                      f"of the first {cal['refit_every']}, then every {cal['refit_every']}); r median {cal['r_quantiles']['0.5']:.2f}, 99.9 % "
                      f"{cal['r_quantiles']['0.999']:.2f}, max {cal['r_max']:.2f} against the threshold "
                      f"{cal['threshold']:g}; CUSUM (drift {cal['drift']:g}) max {cal['cusum_max']:.3f} against "
                      f"the limit {cal['cusum_limit']:g}."]
    return "\n".join(lines) + "\n"


def plot(doc: dict, path) -> None:
    """Error (%) against the observation count, one panel per scene, the change marked."""
    from .plots import _pyplot
    plt = _pyplot()
    scenes = list(dict.fromkeys(r["scene"] for r in doc["runs"]))
    fig, axes = plt.subplots(1, len(scenes), figsize=(6 * len(scenes), 4.2), squeeze=False)
    for ax, label in zip(axes[0], scenes):
        for run in (r for r in doc["runs"] if r["scene"] == label):
            x = np.arange(1, len(run["errors"]) + 1)
            line, = ax.plot(x, run["errors"], label=run["change"] or "no change")
            if "fresh" in run:
                ax.axhline(run["fresh"], ls=":", color=line.get_color(), lw=1)
        ax.axvline(doc["change_at"] + 0.5, color="grey", ls="--", lw=1)
        ax.set(title=f"{label}, SNR {doc['snr']:g} (dotted: fresh fit on the new body)", xlabel="observations",
               ylabel="error delta (%)", yscale="log")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
