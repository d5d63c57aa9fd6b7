"""The fit-quality report of each estimate (:mod:`cbc_ros.core.cbc.fit_quality`) for the estimator node:
its ``~/status`` (``fit_quality``), ``/diagnostics`` (WARN while the newest estimate is flagged) and the
INFO line of each fit.

Parameter ``fit_quality``: ``full`` (default: relative residual, force-answer spread and, when no observation
waits for the worker, leave-one-probe-out), ``quick`` (no leave-one-probe-out) or ``off``.  The report is
made after the estimate is published, so it never delays an estimate; only the default estimator
(``model: padding``) has one.

Parameter ``publish_uncertainty`` (default false): the report is made *before* the estimate is saved and
published, so that the compliance cloud carries the predictive uncertainty's parameter covariance it writes
(``meta['uncertainty']``, :mod:`cbc_ros.core.cbc.uncertainty`; :mod:`cbc_ros.ros.msgs.padding_cloud`).  Each
estimate then waits for its report (with leave-one-probe-out: about one fit's time more).  :func:`published`
says in ``~/status`` whether the last published estimate carries one, and why not.
"""
from __future__ import annotations

from cbc_ros.core.cbc.fit_quality import MODEL_OFF, WEAK_FORCE
from ..msgs.padding_cloud import padding_to_cloud
from .params import ParameterError, Spec

MODES = ("full", "quick", "off")
PUBLISH_UNCERTAINTY = Spec(
    "publish_uncertainty", False, "model padding: make the fit-quality report before publishing each estimate, "
    "so that the compliance cloud carries the parameter covariance of the predictive uncertainty (the server's "
    "'uncertainty' turns it into sigma fields); needs fit_quality 'full' or 'quick'")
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


def check_uncertainty(publish: bool, model: str, mode: str) -> bool:
    """``publish``, or ParameterError when it cannot be honoured (a model without a report, or mode 'off')."""
    if publish and (model != "padding" or mode == "off"):
        raise ParameterError(f"parameter 'publish_uncertainty' true needs model 'padding' and fit_quality 'full' "
                             f"or 'quick' (the covariance comes from the fit-quality report), got model {model!r}, "
                             f"fit_quality {mode!r}")
    return bool(publish)


def padding_cloud(header, comp, labels, enabled: bool, log) -> tuple:
    """``(padding compliance cloud, ~/status uncertainty)`` of ``comp`` (None: "no estimate"), with its covariance
    when ``enabled`` and it has one; a covariance the cloud refuses is left out (a warning), never the estimate."""
    try:
        return padding_to_cloud(header, comp, labels, covariance=enabled), published(comp, enabled)
    except ValueError as exc:
        if not enabled:
            raise
        log.warning(f"estimate published without its covariance: {exc}")
        return padding_to_cloud(header, comp, labels, covariance=False), {"covariance": False, "reason": str(exc)}


def published(comp, enabled: bool) -> dict:
    """``~/status`` ``uncertainty`` of a published estimate ``comp`` (None: "no estimate"): ``covariance``
    (whether its cloud carries one), with it ``parameters``, ``inflation``, ``lopo_inflation``,
    ``lopo_folds``, ``palpation`` (a palpation's model-error terms ``[s_a, b]``, or None), else ``reason``."""
    u = (comp.meta.get("uncertainty") or {}) if comp is not None else {}
    if not enabled or comp is None or u.get("covariance") is None:
        reason = ("publish_uncertainty is false" if not enabled else "no estimate" if comp is None else
                  "the estimate has no fit-quality report (it failed, or an observation of its batch was dropped)")
        return {"covariance": False, "reason": reason}
    return {"covariance": True, "parameters": len(u["covariance"]),
            **{k: u.get(k) for k in ("inflation", "lopo_inflation", "lopo_folds", "palpation")}}
