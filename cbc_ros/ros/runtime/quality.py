"""The fit-quality report of each estimate (:mod:`cbc_ros.core.cbc.fit_quality`) for the estimator node:
its ``~/status`` (``fit_quality``), ``/diagnostics`` (WARN while the newest estimate is flagged) and the
INFO line of each fit.

Parameter ``fit_quality``: ``full`` (default: relative residual, force-answer spread and, when no observation
waits for the worker, leave-one-probe-out), ``quick`` (no leave-one-probe-out) or ``off``.  The report is
made after the estimate is published, so it never delays an estimate; only the default estimator
(``model: padding``) has one.
"""
from __future__ import annotations

from cbc_ros.core.cbc.fit_quality import MODEL_OFF, WEAK_FORCE

MODES = ("full", "quick", "off")
SUMMARY = ("rel_residual", "rel_residual_excess", "model_off", "lopo_mean", "force_spread_max", "weak_force",
           "quality_s")


def report(estimator, comp, mode: str, idle: bool) -> dict | None:
    """The summary of ``comp``'s quality (None: mode off, or an estimator without a report)."""
    inner = getattr(estimator, "estimator", estimator)           # a ChangeDetector wraps the estimator
    if mode == "off" or comp is None or not hasattr(inner, "quality"):
        return None
    q = inner.quality(comp, lopo=mode == "full" and idle)
    return {"selected": comp.meta.get("selected"), **{k: q.get(k) for k in SUMMARY}}


def describe(q: dict | None) -> str:
    """The report in words for the fit's INFO line ('' without one)."""
    if not q:
        return ""
    lopo = "" if q.get("lopo_mean") is None else f", leave-one-probe-out {100 * q['lopo_mean']:.2g} %"
    flag = problem(q)
    return (f"; model {q['selected']}: residual {100 * q['rel_residual']:.2g} % (unexplained by noise "
            f"{100 * q['rel_residual_excess']:.2g} %){lopo}, force-answer spread {100 * q['force_spread_max']:.2g} %"
            + (f"; {flag}" if flag else ""))


def problem(q: dict | None) -> str | None:
    """What the report flags, in words (None: nothing)."""
    if not q:
        return None
    out = []
    if q.get("model_off"):
        out.append(f"the model does not explain the observations (residual unexplained by noise "
                   f"{q['rel_residual_excess']:.3g} > {MODEL_OFF}): do not trust its answers")
    if q.get("weak_force"):
        out.append(f"force answers weakly determined by the data (spread {q['force_spread_max']:.3g} > "
                   f"{WEAK_FORCE}): observe more probes or measure the probe force")
    return "; ".join(out) or None
