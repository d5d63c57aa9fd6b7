"""Change detection: each new observation is first predicted by the current model; a prediction error far
above what the noise and the fit quality explain says the body has changed.

Statistic.  For an observation y (the informative points of its layout, :func:`informative_rows`, weights
w = 1 / sigma^2 or 1) and the prediction y^ of the ROI model of the last estimate driven by the
observation's probe displacement, the residual per observed component is ``e = |w^1/2 (y - y^)|^2 / dof``
(dof: the observed components).  The detector keeps ``s2``, the median of ``e`` over the last ``window``
observations that raised no alarm: the noise variance plus the model's own prediction error on this
body (at SNR 20 on the phantom the noise dominates: U(-a, a) has variance a^2 / 3).  The statistic is
the normalised prediction residual ``r = e / s2``; stationary observations give r near 1 (over about a
thousand observed components e is a mean of many squares, so r scatters little), a change of the
exterior r >> 1.  A change is declared when ``r > threshold`` (a jump), or when the cumulative sum
``S = max(0, S + r - 1 - drift)`` exceeds ``cusum_limit`` (a CUSUM: a persistent small rise of r, as a
stiffer exterior gives where the probes' fields change little; ``S`` restarts at 0 after a change).
While S > 0 (a change suspected) residuals do not enter s2, so a slow change cannot teach s2 to hide it.  No test is made until ``warmup``
residuals have been collected after a start or a detected change (s2 is being learnt then); the median
lets the large residuals of the first, poorly determined fits drop out of s2 within ``window``
observations.

:data:`DEFAULT_THRESHOLD` was calibrated on the 3D phantom at SNR 20 (docs/results.md, "Tracking"):
2,000 stationary palpations gave no false alarm (the largest r and S seen are stated there), while the
changes of the tracking experiment gave r far above it on their first observation (3D phantom) or S
above ``cusum_limit`` within a few observations (pelvis).

Actions on a change (``action``): ``drop``: the estimator forgets every earlier observation (reset; the new
one is the first of the new body); ``downweight``: the earlier observations' sums are scaled by
``factor``; ``warn``: nothing but the record.  The decision of the last observation is :attr:`last`, the
counters :attr:`counts`, and the estimate's ``meta["change"]`` carries both.  The detector stands in for
the estimator it wraps (other attributes are the estimator's), and its :meth:`ChangeDetector.state` is the
estimator's with one more key, ``"change"``, so files written with or without detection load either way.
"""
from __future__ import annotations

import logging

import numpy as np

from ..linalg.solve import SolveError
from ..observations.layout import as_observation, informative_rows
from .roi import RoiSolver

log = logging.getLogger(__name__)

CHANGE_ACTIONS = ("drop", "downweight", "warn")
DEFAULT_THRESHOLD = 2.0          # r above this declares a change (module docstring: calibration)
DEFAULT_ACTION = "drop"
DEFAULT_FACTOR = 0.05            # 'downweight': the weight left to the observations before a change
WARMUP = 3                       # residuals collected after a start or a change before the first test
WINDOW = 10                      # s2: the median of the last this many residuals without alarm
DRIFT = 0.1                      # CUSUM: the rise of r per observation that is not yet evidence
CUSUM_LIMIT = 0.5                # CUSUM: S above this declares a change


def check_change_args(action: str, threshold: float, factor: float) -> None:
    """Raise ValueError naming the field and value for a bad change action, threshold or factor."""
    if action not in CHANGE_ACTIONS:
        raise ValueError(f"change_action must be one of {CHANGE_ACTIONS}, got {action!r}")
    if not np.isfinite(threshold) or threshold <= 1.0:
        raise ValueError(f"change_threshold must be a finite number > 1 (r is about 1 without a change), "
                         f"got {threshold!r}")
    if not 0.0 <= factor < 1.0:
        raise ValueError(f"change_factor must be in [0, 1), got {factor!r}")


class ChangeDetector:
    """A streaming estimator (``update`` / ``estimate`` / ``reset`` / ``discount``) watched for changes of the
    body (module docstring).  :meth:`update` returns the decision; :meth:`estimate` fits and keeps the
    model that predicts the next observations."""

    def __init__(self, estimator, action: str = DEFAULT_ACTION, threshold: float = DEFAULT_THRESHOLD,
                 factor: float = DEFAULT_FACTOR, warmup: int = WARMUP, window: int = WINDOW, drift: float = DRIFT,
                 cusum_limit: float = CUSUM_LIMIT, on_change=None):
        check_change_args(action, threshold, factor)
        self.on_change = on_change                   # called with the decision of every detected change
        self.estimator, self.action, self.threshold, self.factor = estimator, action, float(threshold), factor
        self.warmup, self.window = max(int(warmup), 1), max(int(window), 1)
        self.drift, self.cusum_limit = float(drift), float(cusum_limit)
        self.roi = estimator.roi
        self._solver = None
        self.counts = {"checked": 0, "changes": 0, "dropped": 0, "downweighted": 0, "warned": 0}
        self.last: dict = {}
        self._restart()

    def __getattr__(self, name):
        if name == "estimator":                      # not yet set (copy, unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.estimator, name)

    def _restart(self) -> None:
        self._recent: list = []
        self.cusum = 0.0

    @property
    def s2(self):
        """The residual scale: the median of the recent residuals without alarm (None while warming up)."""
        return float(np.median(self._recent)) if len(self._recent) >= self.warmup else None

    def residual(self, obs) -> float:
        """``e``: the squared prediction error per observed component of ``obs`` (module docstring)."""
        rows = informative_rows(self.roi, obs)
        u = self._solver.solve(nodes=obs.manipulated, values=obs.g)
        diff = obs.u[rows] - obs.layout.W[rows] @ u
        w = 1.0 if obs.sigma is None else 1.0 / obs.sigma[rows, None] ** 2
        return float(np.sum(w * diff * diff) / max(diff.size, 1))

    def update(self, u, manipulated=(), layout=None, sigma=None, force=None, sigma_f=None) -> dict:
        """Test the observation against the current model, act on a change, then add it (with its probe
        ``force`` and ``sigma_f``, if any; the test itself uses the displacements) to the estimator.
        Returns the decision ``{"observation", "r", "cusum", "change", "action"}`` (r None when not tested)."""
        obs = as_observation(self.roi, u, manipulated, layout, sigma, force, sigma_f)
        self.estimator.admit(obs)
        decision = {"observation": self.estimator.n_observations + 1, "r": None, "cusum": None, "change": False,
                    "action": None}
        if self._solver is not None and obs.manipulated.size:
            try:
                e, s2 = self.residual(obs), self.s2
            except (SolveError, ValueError) as exc:  # the model cannot predict this probe: no test
                log.info("observation not tested for a change: %s", exc)
                e = s2 = None
            if s2 and e is not None:
                self.counts["checked"] += 1
                r = decision["r"] = e / s2
                self.cusum = decision["cusum"] = max(0.0, self.cusum + r - 1.0 - self.drift)
                if r > self.threshold or self.cusum > self.cusum_limit:
                    decision.update(change=True, action=self.action)
                    self._act(decision)
            if not decision["change"] and e is not None and self.cusum == 0.0:
                self._recent = (self._recent + [e])[-self.window:]
        self.estimator.update(obs)
        self.last = decision
        return decision

    def _act(self, decision: dict) -> None:
        self.counts["changes"] += 1
        log.warning("change of the body at observation %d: normalised prediction residual r = %.3g (threshold "
                    "%.3g), CUSUM %.3g (limit %.3g); action: %s", decision["observation"], decision["r"],
                    self.threshold, decision["cusum"], self.cusum_limit, self.action)
        if self.on_change is not None:
            self.on_change(decision)
        if self.action == "drop":
            self.estimator.reset()
            self.counts["dropped"] += 1
        elif self.action == "downweight":
            self.estimator.discount(self.factor)
            self.counts["downweighted"] += 1
        else:
            self.counts["warned"] += 1
            self.cusum = 0.0             # one warning per change, not one per observation after it
            return
        self._solver = None              # the old model no longer predicts the body
        self._restart()

    def estimate(self):
        """Fit the estimator; the result predicts the next observations.  ``meta["change"]`` holds the
        counters, the last decision and the current s2."""
        est = self.estimator.estimate()
        try:                                     # palpations use the sparse factor: no dense response
            self._solver = RoiSolver(self.roi, est, precompute_bytes=0)
        except (SolveError, ValueError) as exc:  # an estimate that cannot predict: no test, the fit stands
            log.info("change detection paused: the estimate cannot predict (%s)", exc)
            self._solver = None
        est.meta["change"] = {**self.counts, "last": dict(self.last), "s2": self.s2, "cusum": self.cusum,
                              "threshold": self.threshold, "action": self.action}
        return est

    def reset(self) -> None:
        """Forget every observation and the residual scale (the counters are kept)."""
        self.estimator.reset()
        self._solver = None
        self._restart()

    def state(self) -> dict:
        """JSON-ready: the estimator's state plus ``"change"`` (the counters and the recent residuals)."""
        return {**self.estimator.state(), "change": {"counts": dict(self.counts), "recent": list(self._recent),
                                                      "cusum": self.cusum}}

    def load_state(self, state: dict) -> None:
        """Restore :meth:`state` output, or a plain estimator state (counters kept, scale relearnt);
        ValueError naming the bad field, nothing changed then.  The model that predicts is rebuilt by the
        next :meth:`estimate`."""
        change = state.get("change", {"counts": self.counts, "recent": []})
        try:
            counts = {k: int(change["counts"][k]) for k in self.counts}
            recent = [float(v) for v in change["recent"]][-self.window:]
            cusum = float(change.get("cusum", 0.0))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"change detector state: bad field 'change' ({type(exc).__name__}: {exc})") from None
        self.estimator.load_state({k: v for k, v in state.items() if k != "change"})
        self.counts, self._recent, self._solver, self.cusum = counts, recent, None, cusum
