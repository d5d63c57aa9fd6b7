"""The server's model: a factorised ROI solver, its response columns and its predictive spread, replaced whole.

Parameter ``uncertainty`` (default false): with it, each model built from an estimate that carries the
parameter covariance (the estimator's ``publish_uncertainty``, :mod:`cbc_ros.ros.msgs.padding_cloud`) also
builds its :class:`~cbc_ros.core.cbc.uncertainty.PredictiveStd` (on the model-build worker, once per model),
and every answer of that model carries ``sigma_x sigma_y [sigma_z]``: the standard deviation of each node's
displacement per component of the ROI frame (m; displacement queries hold their prescribed nodes, whose sigma
is 0).  A contact-only answer needs the full field for it: the contact fast path is off while the model has
a spread.  A model without one answers without sigma fields, and :attr:`Model.spread_note` says why.
"""
from __future__ import annotations

from dataclasses import dataclass

from cbc_ros.core.cbc.cases import LoadCases, answer, answer_with_std
from cbc_ros.core.cbc.compliance import CoupledCompliance
from cbc_ros.core.cbc.padding import cached_basis
from cbc_ros.core.cbc.responses import Responses
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.cbc.uncertainty import PredictiveStd
from .params import ParameterError, Spec

UNCERTAINTY = Spec("uncertainty", False, "answer with the predictive standard deviation of every node's "
                   "displacement (sigma_x sigma_y [sigma_z] fields, m) when the estimate in use carries a parameter "
                   "covariance (the estimator's publish_uncertainty); contact queries then take the general path")
OFF = "parameter 'uncertainty' is false"


@dataclass(frozen=True)
class Model:
    """A factorised ROI model and where it came from."""

    solver: RoiSolver
    version: int
    source: str
    stamp: tuple | None = None                 # of the compliance; None: a conventional boundary
    responses: Responses | None = None         # columns on the loadable nodes; None: every query solves
    spread: PredictiveStd | None = None        # the answers' standard deviation; None: answers without sigma
    spread_note: str | None = OFF              # why there is no spread (None: there is one)

    def forces(self, forces):
        """Displacements for nodal forces (n, d): a product on loadable nodes, else the solve."""
        return self.responses.solve(forces) if self.responses else self.solver.solve(forces=forces)

    def displace(self, nodes, values):
        """Displacements for prescribed ``values`` (k, d) at ``nodes`` (k,): capacitance or the solve."""
        return self.responses.displace(nodes, values)[0] if self.responses else \
            self.solver.solve(nodes=nodes, values=values)

    def sigma(self, u, held=None):
        """The standard deviation (n, d) of the answer ``u`` (n, d) (``held``: the prescribed nodes); None
        without a spread."""
        return None if self.spread is None else self.spread.std(u, held)

    def cases(self, cases: LoadCases, contact: bool, counts: dict | None = None):
        """``(Answer, sigma or None)`` of a batch or contact-only query (:func:`~cbc_ros.core.cbc.cases.answer`;
        with a spread :func:`~cbc_ros.core.cbc.cases.answer_with_std`)."""
        if self.spread is None:
            return answer(self.solver, self.responses, cases, contact, counts), None
        return answer_with_std(self.solver, self.responses, self.spread, cases, contact, counts)


def spread_of(enabled: bool, roi, comp, solver, fractions=None) -> tuple:
    """``(PredictiveStd or None, why not or None)`` of the model ``solver`` on ``comp`` (None: a conventional
    boundary; ``fractions``: the padding basis' thickness fractions of a padding cloud; None: node-wise springs)."""
    if not enabled:
        return None, OFF
    if comp is None:
        return None, "a conventional boundary has no estimate and no covariance"
    if fractions is None or not isinstance(comp, CoupledCompliance):
        return None, (f"model {comp.model!r} (node-wise springs) carries no covariance: only the padding model "
                      "has one")
    if (comp.meta.get("uncertainty") or {}).get("covariance") is None:
        return None, ("the estimate in use carries no parameter covariance (the estimator publishes one with "
                      "publish_uncertainty: true)")
    try:
        return PredictiveStd.of(solver, cached_basis(roi, fractions), comp), None
    except Exception as exc:  # noqa: BLE001  (the model is served without sigma, never dropped for it)
        return None, f"the spread could not be built: {type(exc).__name__}: {exc}"


def loadable(roi, name: str):
    """The ``loadable`` parameter as ``Responses`` takes it: 'skin', 'all', a node set's nodes, or None."""
    if name in ("skin", "all"):
        return name
    if name == "":
        return None
    if name not in roi.mesh.node_sets:
        raise ParameterError(f"parameter 'loadable' must be 'skin', 'all', '' or a node set of the ROI mesh "
                             f"{sorted(roi.mesh.node_sets)}, got {name!r}")
    return roi.mesh.node_sets[name]


def status(model: Model | None, enabled: bool) -> dict:
    """``~/status`` ``uncertainty``: ``enabled``, ``sigma`` (the answers carry sigma fields), ``parameters``
    (of the covariance), ``directions`` and ``palpation`` (a displacement query's model-error terms or None),
    or ``reason``."""
    if model is None:
        return {"enabled": enabled, "sigma": False, "reason": "no model yet" if enabled else OFF}
    if model.spread is None:
        return {"enabled": enabled, "sigma": False, "reason": model.spread_note}
    return {"enabled": enabled, "sigma": True, "parameters": int(model.spread.sens.size),
            "directions": int(model.spread.L.shape[1]),
            "palpation": None if model.spread.palpation is None else list(model.spread.palpation)}

