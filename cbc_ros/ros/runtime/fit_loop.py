"""The estimator node's worker: observations into the estimator (no observation can poison it), the estimate
saved, then published.  No Node here: the node passes its publish function and logger.

The estimate's stamp is the newest observation stamp taken in since the last reset (the restored
estimate's included: ``stamp``), so it never moves back: an observation stamped before the estimate is
taken in and leaves the stamp as it was.

Order per batch: the observations are taken in through :func:`cbc_ros.core.cbc.guard.apply` (an observation whose
fit fails is rolled back out of the statistics, reported and counted in ``dropped``), the estimate is written
to the state file (:mod:`.state`, atomic and fsynced) and only then published, so that an estimate a server
uses is always on disk; its fit-quality report (:mod:`.quality`) comes after that, or, with ``uncertainty``
(the node's ``publish_uncertainty``), before the save, so that the saved and published estimate carries the
parameter covariance.  A failed save is reported as what it is ("estimate published but not saved"), kept in
``persist_error`` (None after the next good save) and does not stop the publication.
The node journals each observation when it accepts it (:meth:`FitLoop.accept`, :mod:`.journal`), so that what
was accepted survives a crash while it waits or is fitted (written at once, fsynced before the batch's fit).
The items carry their journal seq; a save records the largest seq its estimate includes (``journal_seq``) and
drops the journal up to it, so the records accepted meanwhile stay.  Before the fit, each observation the node
could not yet check against the estimator (the padding model counts its unknowns only once its basis is built,
on this thread) goes through the estimator's ``admit``: one it cannot take is rejected (``reject(reason)``, the
node counts and logs it) and changes nothing.
"""
from __future__ import annotations

import time

from cbc_ros.core.cbc import guard
from . import persist, quality, state


def partial_layout(obs):
    """The observation's layout when it is not the full field, else None."""
    return None if obs.layout is None or obs.layout.full else obs.layout


def update_args(obs) -> tuple:
    """``estimator.update`` arguments of an observation (the full field without sigma: ``(u, manipulated)``;
    with a probe force: ``(u, manipulated, layout, sigma, force, sigma_f)``)."""
    layout, force = partial_layout(obs), getattr(obs, "force", None)
    if force is not None:
        return obs.u, obs.manipulated, layout, obs.sigma, force, obs.sigma_f
    if layout is None and obs.sigma is None:
        return obs.u, obs.manipulated
    return obs.u, obs.manipulated, layout, obs.sigma


class FitLoop:
    """Handles the worker's batches: ``("warm",)``, ``("reset"[, seq])``, ``("replay", items)`` and
    ``("obs", Observation, stamp[, admitted[, seq]])`` (``admitted``: the node already ran the estimator's
    ``admit``; ``seq``: its journal record, 0 or absent for none; a reset's ``seq``: the last record it forgets).
    ``journal_seq``: the last journal record the restored estimate includes."""

    def __init__(self, estimator, path: str, publish, logger, warm=None, journal=None, reject=None, stamp=None,
                 journal_seq: int = 0, quality: str = "full", idle=None, uncertainty: bool = False):
        self.estimator, self._path, self._publish, self._log, self._warm = estimator, path, publish, logger, warm
        self._quality_mode, self._idle, self._early = quality, idle or (lambda: True), uncertainty
        self.quality = None                      # the newest estimate's fit-quality summary (None: none)
        self.journal, self._reject = journal, reject
        self.included = journal_seq              # the last journal record handled (in the estimate, or dropped)
        self.stamp = None if stamp is None else tuple(stamp)     # the newest stamp taken in (None: none yet)
        self.n_dropped = 0                       # observations rolled back because their fit failed
        self.persist_error = None                # the last save's failure (None: the file is current)
        self.n_saves = self.n_persist_errors = 0     # n_persist_errors: failed journal appends and saves
        self.last_save_s = None                  # duration of the last good save

    def handle(self, items) -> None:
        """One worker batch, in order; a reset forgets the observations queued before it."""
        pending = []
        for item in items:
            if item[0] == "warm":
                if self._warm is not None:
                    self._warm()
            elif item[0] == "reset":
                pending.clear()
                self.reset(item[1] if len(item) > 1 else None)
            elif item[0] == "replay":                # journal records after a restart: already on disk
                pending.extend(item[1])
            else:
                pending.append(item)
        if pending:
            self._take(pending)

    def accept(self, obs, stamp) -> int:
        """Journal one accepted observation (the node's callback, before it is queued); returns its seq for the
        worker item (0: no journal, or the append failed: reported, counted, and the observation still fitted)."""
        if self.journal is None:
            return 0
        try:
            return self.journal.append([(obs.u, obs.manipulated, stamp, partial_layout(obs), obs.sigma,
                                         getattr(obs, "force", None), getattr(obs, "sigma_f", None))], durable=False)
        except Exception as exc:  # noqa: BLE001  (the fit goes on; the state file still follows it)
            self.persist_error = f"journal: {type(exc).__name__}: {exc}"
            self.n_persist_errors += 1
            self._log.error(f"observation not journaled to {self.journal.path}: {self.persist_error}")
            return 0

    def reset(self, through: int | None = None) -> None:
        """Forget every observation (the journal's records up to ``through``; None: all), delete the state file,
        publish "no estimate"."""
        self.estimator.reset()
        self.stamp = None
        if self._path:
            state.remove(self._path)
            persist.clean_stale(self._path)
        if self.journal is not None:
            self.included = self.journal.seq if through is None else max(self.included, through)
            self.journal.drop_through(self.included)
        self.persist_error = None
        self.quality = None
        self._publish(None, None)
        self._log.info("reset: every observation forgotten, empty compliance published")

    def _admitted(self, pending) -> list:
        """The items the estimator can take, in order: ``("obs", obs, stamp[, admitted])`` items not yet
        ``admitted`` go through its ``admit``; the others go to ``reject``."""
        kept = []
        for item in pending:
            if len(item) < 4 or not item[3]:
                try:
                    self.estimator.admit(item[1])
                except ValueError as exc:                       # ObservationError
                    if self._reject is not None:
                        self._reject(str(exc))
                    continue
            kept.append(item)
        return kept

    def _take(self, pending) -> None:
        self._sync()
        self.included = max([self.included] + [it[4] for it in pending if len(it) > 4])
        pending = self._admitted(pending)
        if not pending:
            return
        t0 = time.monotonic()
        out = guard.apply(self.estimator, [update_args(it[1]) for it in pending])
        fit_s = time.monotonic() - t0
        for i, reason in out.dropped:
            stamp = pending[i][2]
            self._log.error(f"observation of t={stamp[0]}.{stamp[1]:09d} dropped and rolled back: the fit fails "
                            f"with it ({reason}); the estimate goes on with the other observations")
        self.n_dropped += len(out.dropped)
        if out.estimate is None:
            return
        stamp = max([tuple(pending[i][2]) for i in out.accepted] + ([self.stamp] if self.stamp else []))
        self.stamp = stamp
        early = self._early and not out.dropped       # the report's covariance saved and published with it
        if early:
            self.quality = self._report(out.estimate)
        self._save(out.estimate, stamp)
        self._publish(out.estimate, stamp)
        if not early:
            self.quality = self._report(out.estimate) if not out.dropped else None
        self._log.info(f"estimate of {self.estimator.n_observations} observation(s) published (stamp {list(stamp)}, "
                       f"fit {fit_s:.2f} s){quality.describe(self.quality)}", throttle_duration_sec=1.0)

    def _report(self, comp):
        try:
            return quality.report(self.estimator, comp, self._quality_mode, self._idle())
        except Exception as exc:  # noqa: BLE001  (a report that fails must not stop the estimator)
            self._log.warning(f"fit quality not computed: {type(exc).__name__}: {exc}")
            return None

    def _sync(self) -> None:
        """fsync the journal's records of this batch (written, not yet fsynced, by :meth:`accept`)."""
        if self.journal is None:
            return
        try:
            self.journal.sync()
        except OSError as exc:  # the fit goes on; the state file still follows it
            self.persist_error = f"journal: {type(exc).__name__}: {exc}"
            self.n_persist_errors += 1
            self._log.error(f"journal {self.journal.path} not synced to disk: {self.persist_error}")

    def _save(self, comp, stamp) -> None:
        if not self._path:
            return
        t0 = time.monotonic()
        try:
            state.save(self._path, comp, self.estimator, stamp, self.included)
        except Exception as exc:  # noqa: BLE001  (a full disk must not stop the estimator)
            self.persist_error = f"{type(exc).__name__}: {exc}"
            self.n_persist_errors += 1
            self._log.error(f"estimate published but not saved to {self._path}: {self.persist_error}; a restart "
                            "would go back to the last saved estimate")
            return
        self.persist_error = None
        if self.journal is not None:
            try:
                self.journal.drop_through(self.included)
            except OSError as exc:                  # kept whole: the replay skips what the state file has
                self._log.warning(f"journal {self.journal.path} not compacted: {type(exc).__name__}: {exc}")
        self.n_saves += 1
        self.last_save_s = time.monotonic() - t0

    def status(self) -> dict:
        """Fields for the node's ~/status."""
        return {"dropped": self.n_dropped, "persist_error": self.persist_error, "saves": self.n_saves,
                "last_save_s": self.last_save_s, "fit_quality": self.quality}
