"""The probe's reaction force as the ROI model predicts it, its misfit against a force sensor, and the rule
that weighs that misfit against the displacements'.

Prediction.  With the probe displacement g prescribed at the probe DOFs m, the ROI solve of ``A = K + C`` has
``u_f = X_f g`` on the free DOFs f (``A_ff X_f = -A_fm``) and the reaction at the probe
``r_m = A_mm g + A_mf u_f = S g`` with ``S = A_mm - A_mf A_ff^-1 A_fm``: the ROI stiffness with the compliance
springs, condensed onto the probe DOFs (symmetric PSD).  ``r_m`` is the force the probe applies to the
tissue; with the exact C it is the full model's reaction (the condensation is exact).  The unit fields
``X`` (X_m = I, X_f as above, zero at fixed DOFs) give ``S = X^T A X``, and since the fields make the energy
stationary, ``dS = X^T dA X``.

Misfit.  Over the observations of a probe set that carry a force f (weights ``w_f = 1 / sigma_f^2``, or 1),
``sum w_f |f - S g|^2 = ff - 2 <S, HF> + <S GF, S>`` from the streamed sums ``GF = sum w_f g g^T``,
``HF = sum w_f f g^T``, ``ff = sum w_f f.f`` (:class:`~cbc_ros.core.observations.stats.Group`); its
derivative in S is ``M = 2 (S GF - HF)``, so in a compliance block ``C_i`` (DOFs of node i) it is
``X_i sym(M) X_i^T``.

Weighting (:func:`force_factor`, one rule for every estimator that fits forces).  The objective is
``sum w |y - y^|^2 + lambda sum w_f |f - f^|^2``:

- when every displacement group carries ``sigma`` and every force observation ``sigma_f``, both terms are
  chi^2 and ``lambda = force_weight`` (1: maximum likelihood for Gaussian errors);
- otherwise the weights are not comparable (m against N), and each term is normalised by its own sum of
  squares: ``lambda = force_weight * yy / ff``, i.e. ``misfit_u / yy + force_weight * misfit_f / ff``
  (``yy = sum w y.y``, ``ff = sum w_f f.f``), so the force data weigh as much as the displacement data at
  ``force_weight`` 1, whatever their units.  With ``ff = 0`` (every measured force zero) there is nothing
  to normalise by and the force term is left out.
"""
from __future__ import annotations

import numpy as np

from ..linalg.solve import factorize, node_dofs

DEFAULT_FORCE_WEIGHT = 1.0


def force_factor(stats, force_weight: float = DEFAULT_FORCE_WEIGHT) -> float:
    """``lambda`` (module docstring) for the streamed ``stats``
    (:class:`~cbc_ros.core.observations.stats.ObservationStats`); 0 without force observations."""
    w = float(force_weight)
    if not (np.isfinite(w) and w >= 0):
        raise ValueError(f"force_weight must be a finite number >= 0, got {force_weight!r}")
    groups = list(stats.groups.values())
    ff = stats.norm_f()
    if w == 0 or not any(g.nf for g in groups) or ff <= 0:
        return 0.0
    chi2 = all(g.sigma is not None for g in groups) and all(g.nf_sigma == g.nf for g in groups)
    return w if chi2 else w * stats.norm() / ff


def force_sums(groups) -> tuple | None:
    """``(GF, HF, ff)`` summed over a probe set's ``groups``; None when none carries a force."""
    groups = [g for g in groups if g.nf]
    if not groups:
        return None
    return sum(g.GF for g in groups), sum(g.HF for g in groups), float(sum(g.ff for g in groups))


def probe_stiffness(A, m: np.ndarray, free: np.ndarray, Xf: np.ndarray) -> np.ndarray:
    """``S = A_mm + A_mf X_f`` (q x q, symmetrised) from the unit fields ``X_f = -A_ff^-1 A_fm``."""
    A_m = A[m]
    S = A_m[:, m].toarray() + A_m[:, free] @ Xf
    return 0.5 * (S + S.T)


def misfit(S: np.ndarray, sums) -> tuple[float, np.ndarray]:
    """``(sum w_f |f - S g|^2, sym(dL/dS))`` from ``sums = (GF, HF, ff)``."""
    GF, HF, ff = sums
    SG = S @ GF
    M = SG - HF
    return float(ff - 2.0 * np.sum(S * HF) + np.sum(SG * S)), M + M.T


def force_misfit(stats, compliance_matrix) -> float:
    """``sum w_f |f - S g|^2`` over every force observation in ``stats``, predicted by the ROI with the
    compliance ``compliance_matrix`` (sparse, over all ROI DOFs; e.g. ``Compliance.matrix(n)`` or the exact
    one, :func:`~cbc_ros.core.cbc.condensation.exact_compliance_matrix`): one factorisation per probe set."""
    roi, d = stats.roi, stats.roi.dim
    A = (roi.K + compliance_matrix).tocsr()
    total = 0.0
    for key, groups in stats.by_probe().items():
        sums = force_sums(groups)
        if sums is None:
            continue
        m = node_dofs(np.asarray(key, np.int64), d)
        free = stats.free_dofs(np.asarray(key))
        A_f = A[free]
        Xf = factorize(A_f[:, free].tocsc())(-A_f[:, m].toarray())
        total += misfit(probe_stiffness(A, m, free, Xf), sums)[0]
    return total
