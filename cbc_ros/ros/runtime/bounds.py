"""Plausibility bounds on what the nodes take in: displacements (observations, displacement queries) and
forces (force queries); plain functions, no Node.

A message can be well-formed and finite and still absurd: ``u = 1e300`` m passes every layout check, and
once in the estimator's statistics it makes every later fit fail.  The bounds follow from the scene unless
the user sets them (parameters ``max_displacement`` and ``max_force``, 0 = from the scene; the force bound
also holds for an observation's measured probe force):

- displacement: the ROI's largest extent.  A node moving by the size of the whole ROI is far outside
  linear elasticity (the model's strains would be of order one), so no real observation comes near it.
- force: the largest diagonal entry of the ROI's stiffness times the ROI's largest extent, i.e. the force
  that would move the stiffest node by the ROI's extent against its own stiffness.  Answers to such forces
  stay many orders of magnitude below float32's range (the deformation cloud's positions are float32).

The core refuses observed displacements beyond 1000 times the ROI's extent whatever ``max_displacement``
says (:mod:`cbc_ros.core.observations.plausible`, so that a Python user of the core is protected too): for
observations a larger parameter does not loosen that; for displacement queries the parameter is the bound.

A value beyond its bound raises :class:`~cbc_ros.ros.msgs.rules.MessageError` naming the point and the value.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbc_ros.core.observations.plausible import roi_extent
from ..msgs.rules import MessageError
from .params import Spec

PARAMS = [
    Spec("max_displacement", 0.0, "m: largest displacement (per point, Euclidean) accepted in an observation or "
         "a displacement query; 0: the ROI's largest extent (observations: never more than 1000 times it, the "
         "core's own bound)", 0.0, 1e300),
    Spec("max_force", 0.0, "N: largest force (per point) accepted in a force query or as an observation's "
         "measured probe force; 0: the ROI's largest stiffness diagonal times its largest extent", 0.0, 1e300),
]


@dataclass(frozen=True)
class Bounds:
    """Largest accepted displacement (m) and force (N) magnitudes, per point."""

    displacement: float
    force: float

    @classmethod
    def for_roi(cls, roi, max_displacement: float = 0.0, max_force: float = 0.0) -> "Bounds":
        """The user's bounds where given (> 0), else the scene's defaults (module docstring)."""
        extent = roi_extent(roi)
        disp = max_displacement if max_displacement > 0 else extent
        force = max_force if max_force > 0 else float(np.abs(roi.K.diagonal()).max()) * extent
        return cls(float(disp), float(force))

    @classmethod
    def from_params(cls, roi, p: dict) -> "Bounds":
        """Bounds from the declared ``PARAMS`` values ``p``."""
        return cls.for_roi(roi, p["max_displacement"], p["max_force"])

    def check_displacements(self, u, what: str = "displacement") -> None:
        """MessageError if a row of ``u`` (q, d) m is longer than the displacement bound."""
        _check(u, self.displacement, what, "m", "max_displacement")

    def check_forces(self, f, what: str = "force") -> None:
        """MessageError if a row of ``f`` (q, d) N is longer than the force bound."""
        _check(f, self.force, what, "N", "max_force")

    def check_observation(self, obs) -> None:
        """MessageError if an observation's displacements, or its probe force (if measured), exceed the bounds."""
        self.check_displacements(obs.u)
        if getattr(obs, "force", None) is not None:
            self.check_forces(obs.force, "probe force")

    def as_dict(self) -> dict:
        """For ~/status: the bounds in use."""
        return {"max_displacement_m": self.displacement, "max_force_N": self.force}


def _check(v, bound: float, what: str, unit: str, param: str) -> None:
    v = np.asarray(v, float)
    if v.size == 0:
        return
    size = np.hypot.reduce(v.reshape(len(v), -1), axis=1)     # no overflow of the squares
    bad = np.flatnonzero(~(size <= bound))                      # NaN and inf included
    if bad.size:
        i = int(bad[0])
        raise MessageError(f"{what} of point {i} is {size[i]:.6g} {unit}, beyond the plausibility bound "
                           f"{bound:.6g} {unit} (parameter {param}; {bad.size} such points)")
