"""The observation journal beside the state file: accepted observations on disk before they are fitted.

A fit takes seconds in 3D (the first one, with the padding basis build, about 11 s after the first scan), and
the state file is only written after it.  So that a crash meanwhile loses nothing that was accepted, every batch
of observations is appended to ``<state_file>.journal`` (binary, fsynced) before the fit starts; a good save
of the state file records the journal's last sequence number in ``meta.journal_seq`` and empties the journal.
At start-up the records newer than the saved ``journal_seq`` are replayed into the estimator and fitted.

Record (little-endian): magic ``CBJ1``, uint64 seq, int32 sec, uint32 nanosec, uint32 n nodes, uint32 d,
uint32 k manipulated, then n*d float64 displacements and k int64 node indices.  Reading stops at the first
record that is cut short (a kill during an append) or does not fit the ROI; what follows it is ignored and
reported.
"""
from __future__ import annotations

import os
import struct

from types import SimpleNamespace

import numpy as np

MAGIC = b"CBJ1"
HEAD = struct.Struct("<4sQiIIII")


def journal_path(state_file: str) -> str:
    """The journal beside ``state_file``."""
    return f"{state_file}.journal"


class Journal:
    """Append-only record of accepted observations since the last good save."""

    def __init__(self, state_file: str):
        self.path = journal_path(state_file)
        self.seq = 0                               # the last sequence number written (or saved)

    def append(self, batch) -> int:
        """Append ``batch`` (``(u (n, d), manipulated, stamp)`` each) durably; returns its last seq."""
        chunks = []
        for u, manipulated, stamp in batch:
            self.seq += 1
            u = np.ascontiguousarray(u, "<f8")
            m = np.ascontiguousarray(manipulated, "<i8").ravel()
            chunks += [HEAD.pack(MAGIC, self.seq, int(stamp[0]), int(stamp[1]), u.shape[0], u.shape[1], m.size),
                       u.tobytes(), m.tobytes()]
        with open(self.path, "ab") as fh:
            fh.write(b"".join(chunks))
            fh.flush()
            os.fsync(fh.fileno())
        return self.seq

    def clear(self) -> None:
        """Empty the journal (everything in it is in the state file now)."""
        try:
            os.remove(self.path)
        except OSError:                           # absent, or a directory that cannot be written: kept
            pass

    def read(self, n: int, d: int, after: int = 0):
        """Records newer than ``after`` for an ROI of ``n`` nodes in ``d`` D: ``(records, problem)``, records as
        ``(seq, u, manipulated, stamp)``, problem None or why reading stopped early."""
        try:
            with open(self.path, "rb") as fh:
                data = fh.read()
        except FileNotFoundError:
            return [], None
        out, at, problem = [], 0, None
        while at < len(data):
            if len(data) - at < HEAD.size:
                problem = f"a record cut short at byte {at}"
                break
            magic, seq, sec, nsec, rn, rd, k = HEAD.unpack_from(data, at)
            size = HEAD.size + 8 * (rn * rd + k)
            if magic != MAGIC or rn != n or rd != d or k > n or nsec >= 10**9 or len(data) - at < size:
                problem = f"record at byte {at} does not fit (or is cut short)"
                break
            u = np.frombuffer(data, "<f8", rn * rd, at + HEAD.size).reshape(rn, rd).copy()
            m = np.frombuffer(data, "<i8", k, at + HEAD.size + 8 * rn * rd).copy()
            self.seq = max(self.seq, seq)
            if seq > after:
                out.append((seq, u, m, (sec, nsec)))
            at += size
        self.seq = max(self.seq, after)
        return out, problem


def replay_items(records, bounds=None, n_nodes=None) -> tuple:
    """Worker items ``("obs", observation, stamp)`` of journal ``records`` that are finite, within ``bounds`` and
    name existing nodes, and the number of records left out."""
    items, bad = [], 0
    for _, u, m, stamp in records:
        ok = np.isfinite(u).all() and (n_nodes is None or ((m >= 0) & (m < n_nodes)).all())
        if ok and bounds is not None:
            try:
                bounds.check_displacements(u)
            except ValueError:
                ok = False
        if ok:
            items.append(("obs", SimpleNamespace(u=u, manipulated=m), stamp))
        else:
            bad += 1
    return items, bad
