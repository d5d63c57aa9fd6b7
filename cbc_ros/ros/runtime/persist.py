"""Durable, atomic writes of the state file (and of a compacted journal); standard library only.

:func:`write_json` (:func:`write_bytes`) writes to ``<path>.tmp``, flushes and fsyncs it, renames it over
``path`` and fsyncs the directory, so that after a crash at any moment the file is either the old one or the new
one, whole.  A failure (ENOSPC, EIO, a read-only directory) removes the temporary file before it raises; a
temporary file left by a killed process (kill -9 during a write) is removed by :func:`clean_stale` at start-up.
"""
from __future__ import annotations

import json
import os
from pathlib import Path


def tmp_path(path) -> str:
    """The temporary file a write of ``path`` goes through."""
    return f"{path}.tmp"


def write_json(path, data) -> int:
    """Write ``data`` as JSON to ``path`` atomically and durably; returns the bytes written.

    OSError (or a serialisation error) leaves ``path`` as it was and no temporary file behind.
    """
    return write_bytes(path, json.dumps(data, allow_nan=False).encode("utf-8"))


def write_bytes(path, data: bytes) -> int:
    """Write ``data`` to ``path`` atomically and durably (as :func:`write_json`); returns the bytes written."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        _unlink(tmp)
        raise
    _fsync_dir(Path(path).parent)
    return len(data)


def clean_stale(path) -> bool:
    """Remove a temporary file a killed writer left beside ``path``; True if there was one."""
    return _unlink(tmp_path(path))


def _unlink(p) -> bool:
    try:
        os.remove(p)
        return True
    except FileNotFoundError:
        return False
    except OSError:
        return False


def _fsync_dir(directory) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
