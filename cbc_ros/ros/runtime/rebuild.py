"""A rate limit on the server's model rebuilds (issue 24 item 9); standard library only, no rclpy.

Every compliance the server adopts costs a factorisation on its model-build worker, and a stream of them
(601 clouds at 20/s) took the query p99 from 10.7 to 326 ms.  :class:`RebuildGate` lets at most
``max_rate`` builds a second through: a compliance arriving sooner after the last one let through is
*deferred*; only the newest deferred one is kept (an older one still waiting is *dropped*, superseded) and
is let through by :meth:`RebuildGate.due` once the interval has passed.  A reset (``None``) is never
deferred, it is cheap: it passes at once and drops any estimate still waiting (which it supersedes), so the
order of estimates and resets is kept.  ``max_rate`` 0 lets everything through.
"""
from __future__ import annotations

import threading


class RebuildGate:
    """Counts ``built`` (let through), ``deferred`` (held back at arrival) and ``dropped`` (superseded while
    held back) rebuilds; thread-safe (the subscription and the timer may run on different threads)."""

    def __init__(self, max_rate: float):
        if not max_rate >= 0.0:
            raise ValueError(f"max_rebuild_rate {max_rate!r}: must be >= 0 (0: no limit)")
        self.interval = 1.0 / max_rate if max_rate > 0 else 0.0
        self.built = self.deferred = self.dropped = 0
        self._last = None                       # monotonic time of the last item let through
        self._pending = self._has_pending = None
        self._lock = threading.Lock()

    def offer(self, item, now: float) -> bool:
        """True: hand ``item`` to the builder now; False: it is held back (the newest held back wins)."""
        with self._lock:
            if item is None:                     # a reset: never deferred, supersedes a waiting estimate
                self._drop_pending()
                return True
            if self._last is None or now - self._last >= self.interval:
                self._drop_pending()
                self._last, self.built = now, self.built + 1
                return True
            self._drop_pending()
            self._pending, self._has_pending, self.deferred = item, True, self.deferred + 1
            return False

    def due(self, now: float, hand=None):
        """The held-back item once the interval since the last one let through has passed, else None;
        ``hand(item)`` is called with it before it stops counting as pending (no moment when it is in
        neither the gate nor the builder's queue)."""
        with self._lock:
            if not self._has_pending or now - self._last < self.interval:
                return None
            item = self._pending
            if hand is not None:
                hand(item)
            self._pending, self._has_pending = None, False
            self._last, self.built = now, self.built + 1
            return item

    @property
    def pending(self) -> bool:
        """True while an item is held back."""
        return bool(self._has_pending)

    def _drop_pending(self):
        if self._has_pending:
            self.dropped += 1
        self._pending, self._has_pending = None, False

    def status(self) -> dict:
        """The counters for ``~/status`` and ``/diagnostics``."""
        with self._lock:
            return {"rebuilds_built": self.built, "rebuilds_deferred": self.deferred,
                    "rebuilds_dropped": self.dropped, "rebuild_pending": bool(self._has_pending)}
