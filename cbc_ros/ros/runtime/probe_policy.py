"""Where the phantom scanner palpates next: its grid, or the estimator's suggestion (parameter ``probe_policy``).
No Node here: :mod:`cbc_ros.ros.nodes.scanner_node` feeds the messages in and asks before each scan.

``grid`` (the default): scan k palpates probe ``k mod P`` in direction ``k mod D`` (``palpation_points`` x the
distinct directions of ``palpation_grid``).

``suggested``: the scanner subscribes to :data:`SUGGESTIONS` (``compliance_estimator/suggestions``, the
estimator's latched ``~/suggestions`` in the same namespace; remap it for another estimator) and palpates the
top entry of the newest ranking: its ``point`` snapped to the nearest full-mesh node of the ROI that is not held
(as ``palpation_points`` are), moved by ``palpation_magnitude`` along its ``direction``.  The rule that keeps
the loop going and never repeats a stale suggestion: a ranking is **fresh** when the estimate it comes from
(its ``stamp``) is at least as new as the scanner's newest scan (the estimate holds that palpation), and a scan
uses the newest ranking only while it is fresh.  So each ranking is used at most once (the scan it steers is
newer than it), and a scan that comes before the ranking of the previous scan (the estimator still fitting or
ranking), or before any ranking, or after a reset (an empty ranking), palpates the grid's next site instead:
the grid keeps its own count, so the fallbacks walk through the grid in order.  Each fallback is logged with
its reason and named in the scan's response, as is the suggestion a scan follows.  A ranking that cannot be
read (not JSON, another frame, a point or direction of the wrong size) is logged and counted in ``refused``,
and the previous one stays the newest.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from .params import Spec

POLICIES = ("grid", "suggested")
PROBE_POLICY = Spec("probe_policy", "grid", "'grid': palpation_points x palpation_grid in turn; 'suggested': the "
                    "top entry of the estimator's newest ranking (topic compliance_estimator/suggestions) while it is "
                    "at least as new as the last scan, else the grid's next site")
#: The topic the scanner takes rankings from (relative: the estimator node's ``~/suggestions`` in its namespace).
SUGGESTIONS = "compliance_estimator/suggestions"


@dataclass(frozen=True)
class Suggestion:
    """The top entry of a ranking: the estimate's ``stamp`` (sec, nanosec), ``point`` (m), unit ``direction``,
    the estimator's ROI ``node``, its expected ``reduction`` and ``objective`` before it."""

    stamp: tuple
    point: np.ndarray
    direction: np.ndarray
    node: int
    reduction: float
    objective: float

    def describe(self) -> str:
        """In words, for a log line or the scan's response."""
        return (f"ROI node {self.node} along {np.round(self.direction, 3).tolist()}, ranked for the estimate of "
                f"stamp {list(self.stamp)}: expected reduction {100 * self.reduction:.3g} %, objective "
                f"{self.objective:.3g}")


def _vector(entry: dict, key: str, dim: int) -> np.ndarray:
    v = np.asarray(entry.get(key), dtype=float)
    if v.shape != (dim,) or not np.isfinite(v).all():
        raise ValueError(f"top entry's {key!r} {entry.get(key)!r} is not {dim} finite numbers")
    return v


def parse_suggestion(text: str, dim: int, frame_id: str) -> Suggestion | None:
    """The top entry of a ranking message (:mod:`cbc_ros.ros.runtime.suggestions`); None for an empty ranking
    (the estimator has no estimate); ValueError naming what is wrong."""
    try:
        msg = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"not JSON ({exc})") from None
    if not isinstance(msg, dict):
        raise ValueError(f"not a JSON object: {type(msg).__name__}")
    if msg.get("frame_id") != frame_id:
        raise ValueError(f"frame_id {msg.get('frame_id')!r}, the scanner's is {frame_id!r}")
    ranking = msg.get("ranking")
    if not isinstance(ranking, list):
        raise ValueError("no 'ranking' list")
    if not ranking or msg.get("stamp") is None:
        return None
    stamp = msg["stamp"]
    if not (isinstance(stamp, list) and len(stamp) == 2 and all(isinstance(s, int) for s in stamp)):
        raise ValueError(f"stamp {stamp!r} is not [sec, nanosec]")
    best = ranking[0]
    if not isinstance(best, dict):
        raise ValueError("the top entry is not an object")
    direction = _vector(best, "direction", dim)
    if not np.linalg.norm(direction) > 0:
        raise ValueError("the top entry's direction is zero")
    return Suggestion(tuple(stamp), _vector(best, "point", dim), direction / np.linalg.norm(direction),
                      int(best.get("node", -1)), float(best.get("reduction", np.nan)),
                      float(msg.get("objective", np.nan)))


class SuggestionFollower:
    """The newest ranking received and the rule of the module docstring."""

    def __init__(self, dim: int, frame_id: str, logger):
        self._dim, self._frame, self._log = dim, frame_id, logger
        self.newest = None                    # the newest Suggestion (None: none, or an empty ranking)
        self.n_received = self.n_refused = 0

    def receive(self, msg) -> None:
        """Subscription callback (std_msgs/String)."""
        self.n_received += 1
        try:
            self.newest = parse_suggestion(msg.data, self._dim, self._frame)
        except ValueError as exc:
            self.n_refused += 1
            self._log.warning(f"suggestion refused, the previous one stays: {exc}")

    def choose(self, last_scan) -> tuple:
        """``(Suggestion, '')`` when the newest ranking is fresh against ``last_scan`` (the stamp of the
        scanner's newest scan, None before the first), else ``(None, why the grid palpates)``."""
        s = self.newest
        if s is None:
            return None, "no suggestion yet" if self.n_received == 0 else "the estimator has no ranking (no estimate)"
        if last_scan is not None and tuple(s.stamp) < tuple(last_scan):
            return None, (f"the newest suggestion (estimate of stamp {list(s.stamp)}) is older than the last scan "
                          f"(stamp {list(last_scan)}): already used, or the estimator has not ranked that scan yet")
        return s, ""
