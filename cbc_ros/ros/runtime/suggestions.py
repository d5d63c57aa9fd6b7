"""Where to palpate next, for the estimator node: the ranking of :func:`cbc_ros.core.cbc.suggest.suggest` for the
newest estimate, on the latched ``~/suggestions`` topic and from the ``~/suggest`` service.  No Node here: the
node passes its publisher, logger and worker.

When it is computed: on the node's fit worker (the estimator's statistics are only read there), after a batch
of the worker, for the newest published estimate that has no ranking yet, while no observation waits (a waiting
observation brings a newer estimate, which gets the ranking instead), when

- parameter ``suggest`` is true: after each fit and its fit-quality report (the report writes the parameter
  covariance the ranking needs, so ``suggest: true`` needs ``fit_quality`` ``quick`` or ``full``), or
- ``~/suggest`` was called for an estimate without a ranking (with ``suggest: false`` too).

``~/suggest`` (std_srvs/Trigger) never blocks the executor: it answers the newest ranking when it is the one of
the newest estimate (``success`` true, ``message`` the JSON of :func:`ranking_json`); otherwise ``success`` is
false and ``message`` says why: no estimate yet, a model other than ``padding``, an estimate without a parameter
covariance (``fit_quality: off``, its report failed, or it was restored from the state file) or a ranking that
failed, or "computing" (the request was queued on the worker: the ranking is published on ``~/suggestions``
when done and the next call answers it).  Every ranking computed is published on ``~/suggestions``
(std_msgs/String, the same JSON; reliable, transient local, depth 1); after a reset an empty one (``stamp``
null, ``ranking`` []) replaces it, so that a late joiner never takes a ranking of a forgotten estimate.

Cost: seconds on the worker (0.1-0.3 s per candidate node at 10 mm, ``suggest_max_candidates`` of them, and
as much per reference palpation site of the objective, ``suggest_palpations``, that is not also a candidate: by
default each is one), during which new observations wait, as they wait for a fit.
"""
from __future__ import annotations

import json
import threading
from dataclasses import dataclass

import numpy as np
from rclpy.parameter import Parameter

from cbc_ros.core.cbc.suggest import REF_PALPATIONS, suggest
from .params import ParameterError, Spec

PARAMS = [
    Spec("suggest", False, "model padding: true ranks where to palpate next after each fit's quality report and "
         "publishes it on ~/suggestions (needs fit_quality 'quick' or 'full'); false: only when ~/suggest asks"),
    Spec("suggest_targets", Parameter.Type.INTEGER_ARRAY, "ROI node indices whose predicted uncertainty one more "
         "palpation should reduce (e.g. a needle path); empty: every ROI node that is not held"),
    Spec("suggest_candidates", Parameter.Type.INTEGER_ARRAY, "ROI node indices a probe may press (not held, not on "
         "the interface); empty: the ROI's free skin"),
    Spec("suggest_max_candidates", 48, "most candidate nodes ranked (spread by farthest-point sampling); each costs "
         "about 0.1-0.3 s at 10 mm", 1, 1_000_000),
    Spec("suggest_top", 20, "entries of the ranking sent (best first)", 1, 1_000_000),
    Spec("suggest_palpations", REF_PALPATIONS, "reference palpations of the objective (skin nodes spread by "
         "farthest-point sampling, a unit displacement along each axis), whose answers count as much as the force "
         "queries'; one that is not also a candidate (by default each is one) costs as much as a candidate "
         "node; 0: force queries alone", 0, 1_000_000),
]
#: The ranking's keys besides ``ranking`` that come from :func:`~cbc_ros.core.cbc.suggest.suggest`.
CORE_KEYS = ("objective", "objective_palpations", "targets", "queries", "palpation_queries", "candidates", "probe_m",
             "noise_m", "rank", "cost_s")


@dataclass(frozen=True)
class SuggestConfig:
    """The node's ``suggest*`` parameters, checked (:func:`suggest_config`); None: the core's default set."""

    on: bool
    targets: np.ndarray | None
    candidates: np.ndarray | None
    max_candidates: int
    top: int
    palpations: int = REF_PALPATIONS


def _node_list(values: dict, name: str, roi, probe: bool) -> np.ndarray | None:
    """The ROI node indices of parameter ``name`` (None when empty); ParameterError naming the first bad entry."""
    nodes = list(values[name])
    if not nodes:
        return None
    n, held, iface = roi.mesh.n_nodes, set(roi.fixed.tolist()), set(roi.interface.tolist())
    for i, v in enumerate(nodes):
        if not 0 <= v < n:
            raise ParameterError(f"parameter {name!r} entry {i} (value {v}) is not a node of the ROI's {n} nodes "
                                 f"(0..{n - 1})")
        if v in held:
            raise ParameterError(f"parameter {name!r} entry {i} (value {v}) is a held node (scene.fixed_sets): its "
                                 "displacement is known")
        if probe and v in iface:
            raise ParameterError(f"parameter {name!r} entry {i} (value {v}) is on the interface, where the "
                                 "compliance acts: a probe cannot press it")
    return np.unique(np.asarray(nodes, np.int64))


def suggest_config(values: dict, roi, model: str, fit_quality: str) -> SuggestConfig:
    """The checked ``suggest*`` parameters of a node on ``roi``; ParameterError naming the parameter and value."""
    on = bool(values["suggest"])
    if on and model != "padding":
        raise ParameterError(f"parameter 'suggest' true needs model 'padding' (only its estimate has a predictive "
                             f"uncertainty), got model {model!r}")
    if on and fit_quality == "off":
        raise ParameterError("parameter 'suggest' true needs fit_quality 'quick' or 'full' (the ranking uses the "
                             "parameter covariance of the fit-quality report), got fit_quality 'off'")
    return SuggestConfig(on, _node_list(values, "suggest_targets", roi, False),
                         _node_list(values, "suggest_candidates", roi, True), int(values["suggest_max_candidates"]),
                         int(values["suggest_top"]), int(values["suggest_palpations"]))


def ranking_json(out: dict, stamp, frame_id: str, n_observations: int, top: int, trigger: str) -> dict:
    """The message of a ranking ``out`` (:func:`~cbc_ros.core.cbc.suggest.suggest`) of the estimate stamped
    ``stamp``: ``stamp``, ``frame_id``, ``n_observations``, ``trigger`` ('fit' or 'request'), the core's
    ``objective`` and ``objective_palpations`` (RMS relative predicted sigma over the targets of the reference
    force queries and palpations), ``targets``, ``queries``, ``palpation_queries``, ``candidates``, ``probe_m``,
    ``noise_m``, ``rank``, ``cost_s``, ``entries`` (how many were ranked) and ``ranking``: the ``top`` best
    ``{"node", "point" (m, the ROI frame), "direction" (unit), "reduction", "reduction_forces",
    "reduction_palpations", "reduction_with_force", "force_helps"}``, by ``reduction`` from the largest."""
    return {"stamp": [int(stamp[0]), int(stamp[1])], "frame_id": frame_id, "n_observations": int(n_observations),
            "trigger": trigger, **{k: out[k] for k in CORE_KEYS}, "entries": len(out["ranking"]),
            "ranking": out["ranking"][:top]}


def empty_json(frame_id: str, reason: str) -> dict:
    """The ranking message that says there is none (after a reset): ``stamp`` null, ``ranking`` []."""
    return {"stamp": None, "frame_id": frame_id, "ranking": [], "reason": reason}


def describe(msg: dict) -> str:
    """The top entry of a ranking message in words, for the log."""
    best = msg["ranking"][0]
    mm = ", ".join(f"{1e3 * x:.1f}" for x in best["point"])
    return (f"palpate ROI node {best['node']} at ({mm}) mm along {np.round(best['direction'], 3).tolist()}: "
            f"expected reduction {100 * best['reduction']:.3g} % of the predicted variance "
            f"({100 * best['reduction_with_force']:.3g} % with the probe force); objective {msg['objective']:.3g}, "
            f"{msg['candidates']} candidate nodes, {msg['cost_s']:.2f} s")


class Suggester:
    """The newest ranking, between the fit worker (computes it) and the executor's callbacks (answer it).

    ``estimator``: the node's (a change detector's wrapped estimator is used); ``publish(text)``: the
    ``~/suggestions`` publisher's; ``latest()``: the node's last published ``(estimate, stamp)`` or None;
    ``idle()``: no item waits for the worker; ``put(item)``: queue a worker item; ``padding``: the node runs
    the padding model (else every request is refused)."""

    def __init__(self, cfg: SuggestConfig, estimator, publish, logger, latest, idle, put, frame_id: str,
                 padding: bool = True):
        self.cfg, self._publish, self._log = cfg, publish, logger
        self._latest, self._idle, self._put = latest, idle, put
        self._inner = getattr(estimator, "estimator", estimator)      # a ChangeDetector wraps the estimator
        self._frame, self._padding = frame_id, padding
        self._lock = threading.Lock()
        self.ranking = None                  # (estimate, message dict): the newest ranking computed
        self.failure = None                  # (estimate, reason): why the newest estimate has none
        self._asked = False                  # a ~/suggest call waits for a ranking

    def wrap(self, handle):
        """The worker's handle: ``handle`` (the fit loop's) for every item but ``("suggest",)``, then
        :meth:`after_batch`."""
        def run(items):
            rest = [it for it in items if it[0] != "suggest"]
            try:
                if rest:
                    handle(rest)
            finally:
                if len(rest) < len(items):
                    self._asked = True
                self.after_batch()
        return run

    def after_batch(self) -> None:
        """On the worker: the ranking of the newest estimate, if one is wanted and none exists yet."""
        latest = self._latest()
        if latest is None:
            self._asked = False
            if self.ranking is not None:
                with self._lock:
                    self.ranking = self.failure = None
                self._publish(json.dumps(empty_json(self._frame, "no estimate (reset)")))
            return
        comp, stamp = latest
        with self._lock:
            done = any(x is not None and x[0] is comp for x in (self.ranking, self.failure))
        if done or not self._padding:
            self._asked = False
            return
        if not (self.cfg.on or self._asked) or not self._idle():
            return
        self.compute(comp, stamp, "request" if self._asked else "fit")

    def compute(self, comp, stamp, trigger: str = "fit") -> dict | None:
        """Rank for ``comp`` (the estimator's newest estimate, stamped ``stamp``), publish, keep; None on failure
        (the reason kept in ``failure`` and logged)."""
        self._asked = False
        if (comp.meta.get("uncertainty") or {}).get("covariance") is None:
            return self._failed(comp, f"the estimate of stamp {list(stamp)} carries no parameter covariance (no "
                                      "fit-quality report: fit_quality 'off', the report failed, or the estimate "
                                      "was restored from the state file); the next fit with a report brings one",
                                self._log.info)
        c = self.cfg
        try:
            out = suggest(self._inner, comp, candidates=c.candidates, targets=c.targets,
                          max_candidates=c.max_candidates, max_palpations=c.palpations)
        except Exception as exc:  # noqa: BLE001  (a ranking that fails must not stop the estimator)
            return self._failed(comp, f"no ranking for the estimate of stamp {list(stamp)}: {type(exc).__name__}: "
                                      f"{exc}")
        if not out["ranking"]:
            return self._failed(comp, f"no candidate site to rank for the estimate of stamp {list(stamp)}")
        msg = ranking_json(out, stamp, self._frame, self._inner.n_observations, c.top, trigger)
        with self._lock:
            self.ranking, self.failure = (comp, msg), None
        self._publish(json.dumps(msg))
        self._log.info(f"where to palpate next (estimate of stamp {list(stamp)}): {describe(msg)}")
        return msg

    def _failed(self, comp, reason: str, log=None) -> None:
        with self._lock:
            self.failure = (comp, reason)
        (log or self._log.warning)(reason)
        return None

    def answer(self) -> tuple:
        """``(success, message)`` of ``~/suggest`` (module docstring); queues a computation when needed."""
        if not self._padding:
            return False, "no ranking: the estimator's model is not 'padding' (only its estimate has a predictive " \
                          "uncertainty)"
        latest = self._latest()
        if latest is None:
            return False, "no estimate yet: nothing to rank from (scan first)"
        with self._lock:
            if self.ranking is not None and self.ranking[0] is latest[0]:
                return True, json.dumps(self.ranking[1])
            if self.failure is not None and self.failure[0] is latest[0]:
                return False, self.failure[1]
        self._put(("suggest",))
        return False, (f"computing the ranking of the estimate of stamp {list(latest[1])} on the worker (seconds); "
                       "it is published on ~/suggestions when done, and the next call answers it")

    def on_request(self, request, response):
        """The ``~/suggest`` service callback."""
        response.success, response.message = self.answer()
        return response
