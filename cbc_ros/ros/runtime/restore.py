"""The estimator node's start-up from its state file and journal; no Node (the node passes its parts).

:func:`restore` loads the state file into the estimator (a file that does not fit, or whose estimate the
compliance cloud refuses, is ignored with a warning and the estimator starts empty), and reads the journal's
records newer than the estimate (``meta.journal_seq``): those the node replays on its worker.  The node
publishes the restored estimate's cloud itself.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from . import persist, state
from .journal import replay_items


@dataclass
class Restored:
    """What :func:`restore` found: the estimate (None: none), its cloud, the last journal record it includes
    (``after``) and the newer journal records as worker items (``replay``)."""

    comp: object = None
    msg: object = None
    after: int = 0
    replay: list = field(default_factory=list)


def restore(path: str, estimator, journal, cloud, log, roi, bounds, layouts) -> Restored:
    """Load ``path`` into ``estimator`` (``cloud(comp, stamp)`` makes its message) and read ``journal``."""
    out = Restored()
    if not path:
        return out
    if persist.clean_stale(path):
        log.warning(f"removed {persist.tmp_path(path)}, left by an interrupted save")
    try:
        comp = state.load(path, estimator)
        msg = comp is not None and cloud(comp, comp.meta["stamp"])     # a file the cloud refuses: ignored
    except Exception as exc:  # noqa: BLE001  (whatever is wrong with the file, the node starts without it)
        log.warning(f"ignoring state file {path}: {type(exc).__name__}: {exc}")
        estimator.reset()
        comp = msg = None
    if comp is not None:
        out.comp, out.msg = comp, msg
        log.info(f"restored {estimator.n_observations} observations from {path}")
    out.after = comp.meta.get("journal_seq", 0) if comp is not None else 0
    out.replay = _replayable(journal, path, out.after, roi, bounds, layouts, log)
    return out


def _replayable(journal, path: str, after: int, roi, bounds, layouts, log) -> list:
    """The journal's records after ``after`` as worker items (the bad ones left out, with a warning)."""
    try:
        records, problem = journal.read(roi.mesh.n_nodes, roi.dim, after)
    except OSError as exc:
        records, problem = [], f"unreadable ({exc})"
    items, bad = replay_items(records, bounds, roi.mesh.n_nodes, layouts)
    if problem or bad:
        log.warning(f"journal {journal.path}: {bad} record(s) left out{'; ' + problem if problem else ''}")
    if items:
        log.info(f"replaying {len(items)} journaled observation(s) not yet in {path}")
    return items

