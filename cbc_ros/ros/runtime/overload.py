"""Messages DDS dropped before a callback saw them, measured from publication sequence numbers; no Node.

A reliable KEEP_LAST subscription of depth N overwrites its oldest sample when the node's callbacks fall
more than N messages behind; nobody is told.  Every sample carries its writer's publication sequence number
(``MessageInfo``), so a gap in it is a message lost in the node's own queue.  rclpy does not give the
writer's id, so samples are attributed to the stream (writer) whose last number is the closest below theirs:
exact for one publisher per topic (a planner, a scanner), an estimate for several publishing at once.
Losses count from the first sample of a writer the node sees (what a late joiner never got is not lost).

:meth:`LossMeter.wrap` turns a ``callback(msg)`` into the ``callback(msg, info)`` rclpy then calls; the node
reports :attr:`LossMeter.lost` in ``~/status`` and the meter logs a throttled warning while losses happen.
"""
from __future__ import annotations

import time

MAX_STREAMS = 16                  # writers remembered per topic (the least recently seen one is forgotten)
WARN_EVERY = 5.0                  # s between two overload warnings


class LossMeter:
    """Per topic: messages received and lost (sequence gaps) before the callback."""

    def __init__(self, logger, clock=time.monotonic):
        self._log, self._clock = logger, clock
        self._streams = {}                       # topic -> {stream id: [last sequence number, last seen]}
        self.lost, self.received = {}, {}
        self._last_warn, self._unreported = -float("inf"), 0

    def wrap(self, topic: str, callback, info: bool = True):
        """``callback(msg)`` as a ``callback(msg, info)`` that counts ``topic``'s losses first; with ``info`` false
        a ``callback(msg)`` that counts what it receives only (no losses: ``lost`` stays 0; rclpy 7.1.6's
        EventsExecutor raises SystemError on callbacks that take a MessageInfo)."""
        self.lost.setdefault(topic, 0)
        self.received.setdefault(topic, 0)
        if not info:
            def received(msg):
                self.received[topic] += 1
                callback(msg)
            return received

        def counted(msg, info):
            self.count(topic, info)
            callback(msg)
        return counted

    def count(self, topic: str, info) -> int:
        """Account for one sample of ``topic`` (``info``: rclpy's MessageInfo dict); returns the gap before it."""
        self.received[topic] = self.received.get(topic, 0) + 1
        seq = info.get("publication_sequence_number") if isinstance(info, dict) else None
        if not isinstance(seq, int) or seq <= 0:
            return 0                              # the RMW does not give it
        streams = self._streams.setdefault(topic, {})
        below = [(v[0], k) for k, v in streams.items() if v[0] < seq]
        if below:
            last, key = max(below)
            gap = seq - last - 1
        else:                                     # a new writer (or a restarted one)
            key, gap = self._new_key(streams), 0
        streams[key] = [seq, self._clock()]
        if gap:
            self.lost[topic] = self.lost.get(topic, 0) + gap
            self._warn(topic, gap)
        return gap

    def _new_key(self, streams) -> int:
        if len(streams) >= MAX_STREAMS:
            oldest = min(streams, key=lambda k: streams[k][1])
            del streams[oldest]
        return max(streams, default=-1) + 1

    def _warn(self, topic: str, gap: int) -> None:
        self._unreported += gap
        now = self._clock()
        if now - self._last_warn >= WARN_EVERY:
            self._log.warning(f"overloaded: {self._unreported} message(s) lost before the callback since the last "
                              f"warning (latest on {topic!r}; the subscription's queue overflowed); totals per topic "
                              f"in ~/status 'lost'")
            self._last_warn, self._unreported = now, 0

    def status(self) -> dict:
        """For ~/status: ``received`` and ``lost`` per topic."""
        return {"lost": dict(self.lost), "delivered": dict(self.received)}
