"""The observation journal beside the state file: accepted observations on disk before they are fitted.

A fit takes seconds in 3D (the first one, with the padding basis build, about 11 s after the first scan), and
the state file is only written after it.  So that a crash meanwhile loses nothing that was accepted, every
observation is appended to ``<state_file>.journal`` (binary) when the node accepts it (in the subscription
callback, after validation; written, so that a signal or kill -9 loses nothing: about 0.1 ms), also while it
waits behind the worker (the padding warm-up, a fit); the worker fsyncs the journal before each fit (3-10 ms
here, so once per batch rather than per observation), so that a power loss loses nothing fitted either.
A good save of the state file records in ``meta.journal_seq`` the last sequence number its estimate includes
and drops the records up to it (:meth:`Journal.drop_through`: the records accepted during the fit stay).
At start-up the records newer than the saved ``journal_seq`` are replayed into the estimator and fitted.
Appends (the executor's thread) and drops (the worker's) take the journal's lock.

Record (little-endian) of a full-field observation: magic ``CBJ1``, uint64 seq, int32 sec, uint32 nanosec,
uint32 n nodes, uint32 d, uint32 k manipulated, then n*d float64 displacements and k int64 node indices.  A
partial observation (or one with ``sigma`` or a probe force): magic ``CBJ2``, the same head plus uint32 q
points and uint32 flags (bit 0: sigma, bit 1: force), then q int64 nodes (-1: off-node), q*d float64 rest
positions, q*d float64 displacements, q float64 sigma (bit 0), k int64 manipulated nodes, then (bit 1) k*d
float64 probe forces (N, in the order of the manipulated nodes) and one float64 sigma_f (NaN: none).  Journals
written before forces (flags 0 or 1) read as they did.  Reading stops at the first record that
is cut short (a kill during an append) or does not fit the ROI; what follows it is ignored and reported.
Sequence numbers only grow, so a record whose seq is not above every earlier one's is a copy: it is skipped
(replayed once, not once per copy) and reported.
"""
from __future__ import annotations

import os
import struct
import threading

from types import SimpleNamespace

import numpy as np

from . import persist

MAGIC, MAGIC2 = b"CBJ1", b"CBJ2"
HEAD = struct.Struct("<4sQiIIII")
HEAD2 = struct.Struct("<4sQiIIIIII")
MAX_POINTS = 1 << 17                      # points of one partial record (the observation cloud's own cap)


def journal_path(state_file: str) -> str:
    """The journal beside ``state_file``."""
    return f"{state_file}.journal"


class Journal:
    """Append-only record of accepted observations since the last good save."""

    def __init__(self, state_file: str):
        self.path = journal_path(state_file)
        self.seq = 0                               # the last sequence number written (or saved)
        self._lock = threading.Lock()

    def append(self, batch, durable: bool = True) -> int:
        """Append ``batch``; returns its last seq.  Items: ``(u (n, d), manipulated, stamp)``, or
        ``(u (q, d), manipulated, stamp, layout, sigma[, force, sigma_f])`` with ``layout`` None for the full
        field (u (n, d)), ``sigma`` None or (q,) m, ``force`` None or (k, d) N (rows in the order of
        ``manipulated``) and ``sigma_f`` None or N.  ``durable``: fsynced before it returns; else written (in
        the OS, so a signal or kill -9 of the process loses nothing) and fsynced by the next :meth:`sync`."""
        with self._lock:
            return self._append(batch, durable)

    def sync(self) -> None:
        """fsync what was appended without ``durable`` (a power loss then loses nothing of it either)."""
        with self._lock:
            try:
                fd = os.open(self.path, os.O_RDONLY)
            except (FileNotFoundError, NotADirectoryError):     # nothing appended (or the append failed: counted)
                return
            try:
                os.fsync(fd)
            finally:
                os.close(fd)

    def _append(self, batch, durable: bool) -> int:
        chunks = []
        for item in batch:
            u, manipulated, stamp = item[:3]
            layout, sigma, force, sigma_f = (tuple(item[3:7]) + (None,) * 4)[:4]
            self.seq += 1
            u = np.ascontiguousarray(u, "<f8")
            m = np.ascontiguousarray(manipulated, "<i8").ravel()
            sec, nsec = int(stamp[0]), int(stamp[1])
            if layout is None and sigma is None and force is None:
                chunks += [HEAD.pack(MAGIC, self.seq, sec, nsec, u.shape[0], u.shape[1], m.size), u.tobytes(),
                           m.tobytes()]
                continue
            q, d = u.shape
            if layout is None:
                node, points, n = np.arange(q), np.zeros((q, d)), q
            else:
                node, points, n = layout.node, layout.points, layout.W.shape[1]
            flags = int(sigma is not None) | 2 * int(force is not None)
            chunks += [HEAD2.pack(MAGIC2, self.seq, sec, nsec, n, d, m.size, q, flags),
                       np.ascontiguousarray(node, "<i8").tobytes(), np.ascontiguousarray(points, "<f8").tobytes(),
                       u.tobytes()]
            if sigma is not None:
                chunks.append(np.ascontiguousarray(sigma, "<f8").tobytes())
            chunks.append(m.tobytes())
            if force is not None:
                f = np.ascontiguousarray(np.reshape(force, (m.size, d)), "<f8")
                chunks += [f.tobytes(), np.array([np.nan if sigma_f is None else sigma_f], "<f8").tobytes()]
        os.makedirs(os.path.dirname(self.path) or ".", exist_ok=True)     # the first append into a new directory
        with open(self.path, "ab") as fh:
            fh.write(b"".join(chunks))
            fh.flush()
            if durable:
                os.fsync(fh.fileno())
        return self.seq

    def clear(self) -> None:
        """Empty the journal (everything in it is in the state file now, or forgotten)."""
        with self._lock:
            _remove(self.path)

    def drop_through(self, seq: int) -> None:
        """Drop the records up to ``seq`` (in the state file now, or forgotten by a reset); the later ones (accepted
        meanwhile) are kept, rewritten atomically.  A record that cannot be parsed keeps itself and all after it."""
        with self._lock:
            if self.seq <= seq:
                _remove(self.path)
                return
            try:
                with open(self.path, "rb") as fh:
                    data = fh.read()
            except FileNotFoundError:
                return
            kept, at = [], 0
            while at < len(data):
                rseq, size = _extent(data, at)
                if size == 0:
                    kept.append(data[at:])
                    break
                if rseq > seq:
                    kept.append(data[at:at + size])
                at += size
            persist.write_bytes(self.path, b"".join(kept))

    def read(self, n: int, d: int, after: int = 0):
        """Records newer than ``after`` for an ROI of ``n`` nodes in ``d`` D: ``(records, problem)``, records as
        ``(seq, u, manipulated, stamp, where)`` (``where``: None for a full field without sigma or force, else
        ``(node, points, sigma, force, sigma_f)``), problem None or why reading stopped early.  ``seq`` becomes
        the largest of ``after`` and the records' seqs, also when there is no journal file, so the next append
        continues after the state file's ``journal_seq``."""
        self.seq = max(self.seq, after)           # also without a file: new records come after ``after``
        persist.clean_stale(self.path)            # a drop's temporary file, left by a kill
        try:
            with open(self.path, "rb") as fh:
                data = fh.read()
        except FileNotFoundError:
            return [], None
        out, at, problem, last, repeated = [], 0, None, 0, 0
        while at < len(data):
            if len(data) - at < HEAD.size:
                problem = f"a record cut short at byte {at}"
                break
            if data[at:at + 4] == MAGIC2:
                record, size = _partial(data, at, n, d)
            else:
                record, size = _full(data, at, n, d)
            if record is None:
                problem = f"record at byte {at} does not fit (or is cut short)"
                break
            seq = record[0]
            self.seq = max(self.seq, seq)
            if seq <= last:                       # seqs only grow: a copy of an earlier record
                repeated += 1
            elif seq > after:
                out.append(record)
            last = max(last, seq)
            at += size
        if repeated:
            problem = "; ".join(filter(None, [f"{repeated} record(s) repeat an earlier sequence number and were "
                                               "skipped", problem]))
        return out, problem


def _remove(path) -> None:
    try:
        os.remove(path)
    except OSError:                               # absent, or a directory that cannot be written: kept
        pass


def _extent(data, at) -> tuple:
    """``(seq, size)`` of the record at ``at`` from its head alone (size 0: no whole record there)."""
    magic = data[at:at + 4]
    if magic == MAGIC and len(data) - at >= HEAD.size:
        _, seq, _, _, rn, rd, k = HEAD.unpack_from(data, at)
        size = HEAD.size + 8 * (rn * rd + k)
    elif magic == MAGIC2 and len(data) - at >= HEAD2.size:
        _, seq, _, _, _, rd, k, q, flags = HEAD2.unpack_from(data, at)
        size = _size2(rd, k, q, flags)
    else:
        return 0, 0
    return (seq, size) if len(data) - at >= size else (0, 0)


def _full(data, at, n, d):
    """``(record, size)`` of the CBJ1 record at ``at`` (record None: it does not fit or is cut short)."""
    if len(data) - at < HEAD.size:
        return None, 0
    magic, seq, sec, nsec, rn, rd, k = HEAD.unpack_from(data, at)
    size = HEAD.size + 8 * (rn * rd + k)
    if magic != MAGIC or rn != n or rd != d or k > n or nsec >= 10**9 or len(data) - at < size:
        return None, 0
    u = np.frombuffer(data, "<f8", rn * rd, at + HEAD.size).reshape(rn, rd).copy()
    m = np.frombuffer(data, "<i8", k, at + HEAD.size + 8 * rn * rd).copy()
    return (seq, u, m, (sec, nsec), None), size


def _partial(data, at, n, d):
    """``(record, size)`` of the CBJ2 record at ``at`` (record None: it does not fit or is cut short)."""
    if len(data) - at < HEAD2.size:
        return None, 0
    _, seq, sec, nsec, rn, rd, k, q, flags = HEAD2.unpack_from(data, at)
    size = _size2(rd, k, q, flags)
    if rn != n or rd != d or k > n or q > MAX_POINTS or flags > 3 or nsec >= 10**9 or len(data) - at < size:
        return None, 0
    off = at + HEAD2.size

    def take(dtype, count):
        nonlocal off
        a = np.frombuffer(data, dtype, count, off).copy()
        off += 8 * count
        return a
    node, points, u = take("<i8", q), take("<f8", q * rd).reshape(q, rd), take("<f8", q * rd).reshape(q, rd)
    sigma = take("<f8", q) if flags & 1 else None
    m = take("<i8", k)
    force = sigma_f = None
    if flags & 2:
        force, sigma_f = take("<f8", k * rd).reshape(k, rd), float(take("<f8", 1)[0])
        sigma_f = None if np.isnan(sigma_f) else sigma_f
    return (seq, u, m, (sec, nsec), (node, points, sigma, force, sigma_f)), size


def _size2(d: int, k: int, q: int, flags: int) -> int:
    """Bytes of a CBJ2 record (module docstring)."""
    return HEAD2.size + 8 * (q * (1 + 2 * d + (flags & 1)) + k + (k * d + 1 if flags & 2 else 0))


def replay_items(records, bounds=None, n_nodes=None, layouts=None) -> tuple:
    """Worker items ``("obs", observation, stamp, True, seq)`` of journal ``records`` that are finite, within
    ``bounds``, stamped at or after the epoch and name existing nodes (the others: a valid layout and probe
    force, checked by ``layouts``, a :class:`~cbc_ros.ros.msgs.observation_cloud.LayoutCache`), and the number of
    records left out.  The items count as admitted (the estimator's ``update`` checks again)."""
    items, bad = [], 0
    for seq, u, m, stamp, where in records:
        ok = stamp[0] >= 0 and np.isfinite(u).all() and (n_nodes is None or ((m >= 0) & (m < n_nodes)).all())
        if ok and bounds is not None:
            try:
                bounds.check_displacements(u)
                if where is not None and len(where) > 3 and where[3] is not None:
                    bounds.check_forces(where[3], "probe force")
            except ValueError:
                ok = False
        obs = SimpleNamespace(u=u, manipulated=m, layout=None, sigma=None, force=None, sigma_f=None)
        if ok and where is not None:
            try:
                obs = layouts.observation(u, m, *where) if layouts is not None else None
            except ValueError:                                    # ObservationError, MessageError
                obs = None
            ok = obs is not None
        if ok:
            items.append(("obs", obs, stamp, True, seq))
        else:
            bad += 1
    return items, bad
