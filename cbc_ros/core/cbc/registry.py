"""Named estimators, so experiments, benchmarks and nodes pick one by a string.

``paper_diag`` / ``paper_block``: the paper's equation-error fit (PSD-constrained);
``oe_diag`` / ``oe_block``: the output-error (displacement-space) fit of node-wise springs;
``oe_padding``: the output-error fit of a coupled compliance (moduli of condensed virtual paddings, on a series
floating base where the data need one: :mod:`.series_fit`); ``oe_padding_plain``: the paddings alone (the
default before the base, kept for comparison).  ``DEFAULT`` is the package's
default estimator (see docs/results.md, "Choosing an estimator").
"""
from __future__ import annotations

from .estimators import EquationErrorEstimator
from .output_error import OutputErrorEstimator
from .padding_fit import PaddingEstimator
from .series_fit import SeriesPaddingEstimator

#: name -> (class, the arguments that make it that estimator)
ESTIMATORS = {
    "paper_diag": (EquationErrorEstimator, {"model": "diag"}),
    "paper_block": (EquationErrorEstimator, {"model": "block"}),
    "oe_diag": (OutputErrorEstimator, {"model": "diag"}),
    "oe_block": (OutputErrorEstimator, {"model": "block"}),
    "oe_padding": (SeriesPaddingEstimator, {}),
    "oe_padding_plain": (PaddingEstimator, {}),
}
DEFAULT = "oe_padding"


def _entry(name: str):
    try:
        return ESTIMATORS[name]
    except KeyError:
        raise ValueError(f"unknown estimator {name!r}; choose one of {sorted(ESTIMATORS)}") from None


def accepts_partial(name: str) -> bool:
    """Whether estimator ``name`` fits observations of part of the ROI (:mod:`cbc_ros.core.observations.layout`); raises
    ValueError for an unknown name."""
    return _entry(name)[0].partial


def make_estimator(name: str, roi, forget_half_life: float = 0.0, **kwargs):
    """A new streaming estimator by name (see ``ESTIMATORS``); raises ValueError for an unknown name.
    forget_half_life: observations after which an observation's weight halves (0: never forget,
    :func:`~cbc_ros.core.observations.stats.forget_factor`).  Every estimator's ``update`` takes a probe
    ``force`` and ``sigma_f``; ``oe_diag`` and ``oe_block`` fit it (keyword ``force_weight``,
    :func:`~cbc_ros.core.cbc.probe_force.force_factor`), the others keep (``oe_padding``) or ignore it."""
    cls, fixed = _entry(name)
    return cls(roi, **fixed, forget_half_life=forget_half_life, **kwargs)
