"""Estimator persistence: the estimate plus the estimator's sufficient statistics in one JSON file.

The file is the :class:`Compliance` format (``cbc_ros.core.compliance``) with two more ``meta`` keys:
``estimator_state`` (the statistics, below) and ``stamp`` ([sec, nanosec] of the newest observation in
it).  The state is the core estimator's ``state()`` plus ``kind`` ('equation_error' or 'output_error').
The padding model (an output-error fit, ``kind`` 'output_error') is saved as a coupled compliance: the
file's ``model`` is 'coupled' and its ``matrix`` the dense stiffness on the padding basis' nodes.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..core import registry
from ..core.compliance import Compliance, CoupledCompliance
from ..core.estimators import EquationErrorEstimator

ESTIMATORS = ("output_error", "equation_error")


def make_estimator(kind: str, roi, model: str, alpha: float):
    """The core estimator ``kind`` ('output_error' or 'equation_error') of ``model`` ('diag', 'block' or
    'padding': output_error only; ``alpha`` is not used by it) for ``roi``."""
    if kind not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {kind!r}")
    if model not in ("diag", "block", "padding"):
        raise ValueError(f"model must be 'diag', 'block' or 'padding', got {model!r}")
    if model == "padding":
        if kind != "output_error":
            raise ValueError(f"model 'padding' needs estimator 'output_error', got {kind!r}")
        return registry.make_estimator("oe_padding", roi)
    if kind == "output_error":
        return registry.make_estimator(f"oe_{model}", roi, alpha=alpha)
    return registry.make_estimator(f"paper_{model}", roi)


def _kind(est) -> str:
    return "equation_error" if isinstance(est, EquationErrorEstimator) else "output_error"


def estimator_state(est) -> dict:
    """JSON-ready statistics of an estimator (restored by :func:`load_estimator_state`)."""
    return {"kind": _kind(est), **est.state()}


def load_estimator_state(est, state: dict) -> None:
    """Restore :func:`estimator_state` output into ``est``; ValueError (est unchanged) on a mismatch."""
    kind = _kind(est)
    if state.get("kind") != kind:
        raise ValueError(f"saved state is for estimator {state.get('kind')!r}, this one is {kind!r}")
    est.load_state({k: v for k, v in state.items() if k != "kind"})


def save(path: str, comp: Compliance, est, stamp) -> None:
    """Write the estimate and the estimator state atomically (parent directories created)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    meta = dict(comp.meta, estimator_state=estimator_state(est), stamp=list(stamp))
    if isinstance(comp, CoupledCompliance):
        CoupledCompliance(comp.nodes, comp.coupled, comp.dim, meta, comp.restriction).save(path)
    else:
        Compliance(comp.nodes, comp.blocks, comp.model, meta).save(path)


def load(path: str, est) -> Compliance | None:
    """The saved estimate (its state loaded into ``est``), None without a file; ValueError if unusable."""
    if not os.path.exists(path):
        return None
    comp = Compliance.load(path)
    if comp.model != est.model:
        raise ValueError(f"it holds a {comp.model!r} compliance; this estimator makes {est.model!r} ones")
    if comp.dim != est.roi.dim or not np.array_equal(comp.nodes, est.nodes):
        raise ValueError("it holds springs for another interface node set")
    load_estimator_state(est, comp.meta.get("estimator_state", {}))
    return comp


def remove(path: str) -> None:
    """Delete the state file if there is one."""
    try:
        os.remove(path)
    except FileNotFoundError:
        pass
