"""A fit that cannot be poisoned: observations whose fit fails are rolled back out of the estimator.

Any core estimator works (``update(u, manipulated, ...)``, ``estimate()``, ``state()``, ``load_state()``):
:func:`apply` snapshots ``state()``, updates with a batch and fits.  If the update or the fit raises, or the
estimate is not finite, the snapshot is loaded back and the batch is bisected, so that the observations
that fail alone (or only together with later ones of the batch) are dropped and every other one is kept.
A batch without a bad observation costs one snapshot and one fit; each bad one adds about
``2 log2(batch)`` fits.

The checks below this module are the core's own, so that a Python user of an estimator has them without
it: :func:`~cbc_ros.core.observations.layout.check_observation` refuses implausible values (displacements
beyond the ROI's extent, sigma below 1e-9 of it: :mod:`cbc_ros.core.observations.plausible`), and every
estimator's ``update`` is all or nothing.  What only this module adds is the rollback of a *fit* that fails
(use :func:`apply` instead of ``update`` + ``estimate`` for that).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Outcome:
    """What :func:`apply` did: the new estimate (None: nothing was taken in), the indices of the batch
    taken in, and ``(index, reason)`` for every observation dropped."""

    estimate: object = None
    accepted: list = field(default_factory=list)
    dropped: list = field(default_factory=list)


def _check_finite(comp) -> None:
    for name in ("blocks", "coupled"):
        a = getattr(comp, name, None)
        if a is not None and not np.isfinite(np.asarray(a, float)).all():
            raise ValueError(f"the estimate's {name!r} is not finite")


def _try(est, batch, offset: int, out: Outcome) -> bool:
    """Update ``est`` with ``batch`` and fit; on failure restore it and bisect.  True if anything was kept."""
    snapshot = est.state()
    try:
        for item in batch:
            est.update(*item)
        comp = est.estimate()
        _check_finite(comp)
    except Exception as exc:  # noqa: BLE001  (whatever the estimator raises: the batch is suspect)
        est.load_state(snapshot)
        if len(batch) == 1:
            out.dropped.append((offset, f"{type(exc).__name__}: {exc}"))
            return False
        half = len(batch) // 2
        first = _try(est, batch[:half], offset, out)
        second = _try(est, batch[half:], offset + half, out)
        return first or second
    out.estimate = comp
    out.accepted.extend(range(offset, offset + len(batch)))
    return True


def apply(est, batch) -> Outcome:
    """Take ``batch`` (a list of ``est.update`` arguments: ``(u, manipulated)``, optionally followed by
    ``layout``, ``sigma``, ``force`` and ``sigma_f``) into ``est`` and fit, dropping what makes it fail.

    The returned estimate is that of every accepted observation (None when none was); ``est`` then holds
    exactly the statistics of the observations it had plus the accepted ones.
    """
    out = Outcome()
    if batch:
        _try(est, list(batch), 0, out)
        out.accepted.sort()
    return out
