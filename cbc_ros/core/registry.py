"""Named estimators, so experiments, benchmarks and nodes pick one by a string.

``paper_diag`` / ``paper_block``: the paper's equation-error fit (PSD-constrained);
``oe_diag`` / ``oe_block``: the output-error (displacement-space) fit of node-wise springs;
``oe_padding``: the output-error fit of a coupled compliance (moduli of condensed virtual paddings).  ``DEFAULT`` is the package's
default estimator (see docs/results.md, "Choosing an estimator").
"""
from __future__ import annotations

from .estimators import EquationErrorEstimator
from .output_error import OutputErrorEstimator
from .padding_fit import PaddingEstimator

ESTIMATORS = {
    "paper_diag": lambda roi, **kw: EquationErrorEstimator(roi, "diag", **kw),
    "paper_block": lambda roi, **kw: EquationErrorEstimator(roi, "block", **kw),
    "oe_diag": lambda roi, **kw: OutputErrorEstimator(roi, "diag", **kw),
    "oe_block": lambda roi, **kw: OutputErrorEstimator(roi, "block", **kw),
    "oe_padding": lambda roi, **kw: PaddingEstimator(roi, **kw),
}
DEFAULT = "oe_padding"


def accepts_partial(name: str) -> bool:
    """Whether estimator ``name`` fits observations of part of the ROI (:mod:`.observations`); raises
    ValueError for an unknown name."""
    return make_class(name).partial


def make_class(name: str):
    """The class of estimator ``name``."""
    classes = {"paper_diag": EquationErrorEstimator, "paper_block": EquationErrorEstimator,
               "oe_diag": OutputErrorEstimator, "oe_block": OutputErrorEstimator, "oe_padding": PaddingEstimator}
    if name not in classes:
        raise ValueError(f"unknown estimator {name!r}; choose one of {sorted(ESTIMATORS)}")
    return classes[name]


def make_estimator(name: str, roi, **kwargs):
    """A new streaming estimator by name (see ``ESTIMATORS``); raises ValueError for an unknown name."""
    try:
        factory = ESTIMATORS[name]
    except KeyError:
        raise ValueError(f"unknown estimator {name!r}; choose one of {sorted(ESTIMATORS)}") from None
    return factory(roi, **kwargs)
