"""Estimator persistence: the estimate plus the estimator's sufficient statistics in one JSON file.

The file is the :class:`Compliance` format (``cbc_ros.core.cbc.compliance``) with two more ``meta`` keys:
``estimator_state`` (the statistics, below) and ``stamp`` ([sec, nanosec] of the newest observation in
it).  The state is the core estimator's ``state()`` plus ``kind`` ('equation_error' or 'output_error').
The padding model (an output-error fit, ``kind`` 'output_error') is saved as a coupled compliance: the
file's ``model`` is 'coupled' and its ``matrix`` the dense stiffness on the padding basis' nodes.

Writes go through :mod:`.persist` (atomic, fsynced, no temporary file left after a failure).  :func:`load`
validates every field before anything is used: the file's size, JSON without NaN or infinities, the
compliance (its own ``from_dict``), ``meta.stamp`` (a ROS time not before the epoch: 0 <= int32 seconds,
nanoseconds below 1e9), ``meta.journal_seq`` (an integer in [0, 2^63)),
``meta.estimator_state`` (a JSON object whose ``n_observations`` is a non-negative integer; the rest is
checked by the estimator's own ``load_state``).  A file that does not fit raises ValueError with the reason
and leaves the estimator reset.
"""
from __future__ import annotations

import json
import os

import numpy as np

from cbc_ros.core.cbc import registry
from cbc_ros.core.cbc.compliance import Compliance, CoupledCompliance
from cbc_ros.core.cbc.estimators import EquationErrorEstimator
from . import persist
from .params import ParameterError, check_estimator_observe

MAX_FILE_BYTES = 1 << 30                        # a larger state file is refused unread
STAMP_SEC = (0, 2**31 - 1)                     # a ROS time's int32 seconds, not before the epoch
MAX_JOURNAL_SEQ = 2**63 - 1                     # the journal's uint64 seq, kept clear of its top bit

ESTIMATORS = ("output_error", "equation_error")
#: The core estimator (``cbc_ros.core.cbc.registry``) of each node ``(estimator, model)`` combination.
REGISTRY_NAMES = {("output_error", "padding"): "oe_padding", ("output_error", "diag"): "oe_diag",
                  ("output_error", "block"): "oe_block", ("equation_error", "diag"): "paper_diag",
                  ("equation_error", "block"): "paper_block"}


def registry_name(kind: str, model: str) -> str:
    """The core estimator's registry name for the node's ``estimator`` and ``model`` parameters."""
    try:
        return REGISTRY_NAMES[(kind, model)]
    except KeyError:
        raise ValueError(f"no estimator {kind!r} with model {model!r}; the combinations: "
                         f"{sorted(REGISTRY_NAMES)}") from None


def make_estimator(kind: str, roi, model: str, alpha: float, forget_half_life: float = 0.0,
                   force_weight: float = 1.0):
    """The core estimator ``kind`` ('output_error' or 'equation_error') of ``model`` ('diag', 'block' or
    'padding': output_error only; ``alpha`` is not used by it) for ``roi``, forgetting with
    ``forget_half_life`` (observations; 0: never); ``force_weight``: the probe-force misfit's weight
    (output_error, every model: the estimators that fit forces; :func:`cbc_ros.core.cbc.probe_force.force_factor`)."""
    h = forget_half_life
    if kind not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {kind!r}")
    if model not in ("diag", "block", "padding"):
        raise ValueError(f"model must be 'diag', 'block' or 'padding', got {model!r}")
    if model == "padding":
        if kind != "output_error":
            raise ValueError(f"model 'padding' needs estimator 'output_error', got {kind!r}")
        return registry.make_estimator("oe_padding", roi, h, force_weight=force_weight)
    if kind == "output_error":
        return registry.make_estimator(registry_name(kind, model), roi, h, alpha=alpha, force_weight=force_weight)
    return registry.make_estimator(registry_name(kind, model), roi, h)


def _kind(est) -> str:
    inner = getattr(est, "estimator", est)          # a ChangeDetector stands in for the estimator it wraps
    return "equation_error" if isinstance(inner, EquationErrorEstimator) else "output_error"


def estimator_state(est) -> dict:
    """JSON-ready statistics of an estimator (restored by :func:`load_estimator_state`)."""
    return {"kind": _kind(est), **est.state()}


def load_estimator_state(est, state: dict) -> None:
    """Restore :func:`estimator_state` output into ``est``; ValueError (est unchanged) on a mismatch."""
    kind = _kind(est)
    if state.get("kind") != kind:
        raise ValueError(f"saved state is for estimator {state.get('kind')!r}, this one is {kind!r}")
    est.load_state({k: v for k, v in state.items() if k != "kind"})


def save(path: str, comp: Compliance, est, stamp, journal_seq: int = 0) -> int:
    """Write the estimate and the estimator state atomically and durably; returns the bytes written.
    ``journal_seq``: the last observation journal record (:mod:`.journal`) the statistics contain."""
    meta = dict(comp.meta, estimator_state=estimator_state(est), stamp=[int(stamp[0]), int(stamp[1])],
                journal_seq=int(journal_seq))
    if isinstance(comp, CoupledCompliance):
        data = CoupledCompliance(comp.nodes, comp.coupled, comp.dim, meta, comp.restriction).to_dict()
    else:
        data = Compliance(comp.nodes, comp.blocks, comp.model, meta).to_dict()
    return persist.write_json(path, data)


def _finite_float(text: str) -> float:
    x = float(text)
    if not np.isfinite(x):
        raise ValueError(f"number {text} is out of the float64 range")
    return x


def _refuse_constant(name: str):
    raise ValueError(f"non-finite number {name} in the file")


def read(path: str) -> dict:
    """The parsed JSON of a state file; ValueError naming what is wrong with it."""
    size = os.path.getsize(path)
    if size > MAX_FILE_BYTES:
        raise ValueError(f"it has {size} bytes; at most {MAX_FILE_BYTES} are read")
    try:
        with open(path, "rb") as fh:
            return json.loads(fh.read().decode("utf-8"), parse_float=_finite_float,
                              parse_constant=_refuse_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"not a JSON file ({exc})") from None
    except RecursionError:
        raise ValueError("its JSON is nested too deeply") from None


def check_stamp(stamp) -> list:
    """``[sec, nanosec]`` as a ROS time not before the epoch (0 <= int32 seconds, 0 <= nanoseconds < 1e9);
    ValueError otherwise."""
    if not isinstance(stamp, list) or len(stamp) != 2 or not all(type(x) is int for x in stamp):
        raise ValueError(f"meta.stamp must be [sec, nanosec] (two integers), got {_short(stamp)}")
    sec, nsec = stamp
    if not STAMP_SEC[0] <= sec <= STAMP_SEC[1] or not 0 <= nsec < 10**9:
        raise ValueError(f"meta.stamp {stamp} is not a ROS time at or after the epoch (0 <= seconds < 2^31, "
                         "0 <= nanoseconds < 1e9)")
    return [sec, nsec]


def _check_meta(meta) -> None:
    if not isinstance(meta, dict):
        raise ValueError(f"field 'meta' must be a JSON object, got {_short(meta)}")
    state = meta.get("estimator_state")
    if not isinstance(state, dict):
        raise ValueError(f"meta.estimator_state must be a JSON object, got {_short(state)}")
    n = state.get("n_observations", 0)
    if type(n) is not int or n < 0:
        raise ValueError(f"meta.estimator_state.n_observations must be an integer >= 0, got {_short(n)}")
    check_stamp(meta.get("stamp"))
    seq = meta.get("journal_seq", 0)
    if type(seq) is not int or not 0 <= seq <= MAX_JOURNAL_SEQ:
        raise ValueError(f"meta.journal_seq must be an integer in [0, 2^63), got {_short(seq)}")


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def load(path: str, est) -> Compliance | None:
    """The saved estimate (its state loaded into ``est``), None without a file; ValueError if unusable
    (``est`` is then as before: the caller resets it)."""
    if not os.path.exists(path):
        return None
    data = read(path)
    if not isinstance(data, dict):
        raise ValueError(f"it holds a JSON {type(data).__name__}, not an object")
    _check_meta(data.get("meta"))
    comp = Compliance.from_dict(data)
    if comp.model != est.model:
        raise ValueError(f"it holds a {comp.model!r} compliance; this estimator makes {est.model!r} ones")
    if comp.dim != est.roi.dim or not np.array_equal(comp.nodes, est.nodes):
        raise ValueError("it holds springs for another interface node set")
    load_estimator_state(est, comp.meta["estimator_state"])
    if est.n_observations != comp.meta["estimator_state"].get("n_observations", est.n_observations):
        raise ValueError("its estimator state does not restore its own observation count")
    comp.meta["stamp"] = check_stamp(comp.meta["stamp"])
    return comp


def make_directory(path: str) -> None:
    """Make the state file's directory (at start-up, so that the first journal append finds it);
    ParameterError naming ``state_file`` and the reason when it cannot be made."""
    directory = os.path.dirname(path) or "."
    try:
        os.makedirs(directory, exist_ok=True)
    except OSError as exc:
        raise ParameterError(f"parameter 'state_file' {path!r}: its directory {directory!r} cannot be made "
                             f"({exc.strerror or exc}); give a writable path, or persist:=false") from None
    if not os.access(directory, os.W_OK | os.X_OK):
        raise ParameterError(f"parameter 'state_file' {path!r}: its directory {directory!r} cannot be written; "
                             "give a writable path, or persist:=false")


def remove(path: str) -> None:
    """Delete the state file if there is one."""
    try:
        os.remove(path)
    except FileNotFoundError:
        pass


def check_observe(kind: str, model: str, observe: str, load_tolerance: float) -> None:
    """ParameterError when the estimator cannot take the declared ``observe`` layout (module docstring)."""
    partial = [f"{k} (model {m})" for (k, m), name in REGISTRY_NAMES.items() if registry.accepts_partial(name)]
    check_estimator_observe(kind, model, observe, registry_name(kind, model), registry.accepts_partial, partial)
    if observe != "nodes" and load_tolerance > 0:
        raise ParameterError(f"parameter 'load_tolerance' {load_tolerance}: the load check needs every ROI node's "
                             f"displacement, and 'observe' is {observe!r}; set load_tolerance 0")
