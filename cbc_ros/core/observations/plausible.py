"""Plausibility bounds on what an estimator takes in, relative to the ROI's size; plain functions.

An observation can be well-formed and finite and still absurd, and some absurd values poison the streamed
statistics for every later fit (the guard of the ROS node sees only a finite estimate):

- displacement (m, per point, Euclidean): at most ``MAX_DISPLACEMENT_RELATIVE`` (1000) times the ROI's
  largest extent.  ``u = 1e300`` used to pass, and its squares made every later fit of the estimator fail
  ("Eigenvalues did not converge").  The core's model is linear, so it guards the numbers, not the
  physics: its users (and its tests of scale invariance) may scale fields freely, so the bound is far
  above any elastic deformation.  The ROS nodes' own bound guards the physics: by default the ROI's
  extent itself (:mod:`cbc_ros.ros.runtime.bounds`, parameter ``max_displacement``), checked first.
- ``sigma`` (m, per point): at least ``SIGMA_MIN_RELATIVE`` (1e-9) times the ROI's largest extent, i.e.
  80 pm for an 80 mm ROI, below the resolution of any tracker.  A point's weight is ``1 / sigma^2``, so
  the floor keeps every weighted square ``w u^2`` below 1e24 (with the displacement bound above),
  far from float64's range; ``sigma = 1e-160`` used to make every weight infinite and every later save
  fail ("Out of range float values are not JSON compliant").
- probe force (N, per manipulated node, Euclidean): at most :func:`force_ceiling`, the ROI's largest
  stiffness diagonal times :func:`displacement_ceiling` (the force that would move the stiffest node that
  far against its own stiffness: the displacement bound's counterpart, with the same margin).  ``sigma_f``
  (N, one per observation): at least ``SIGMA_MIN_RELATIVE`` times that stiffness times the ROI's extent
  (:func:`sigma_f_floor`), so that ``f^2 / sigma_f^2`` stays below 1e24 as for the displacements.

Every check raises :class:`~cbc_ros.core.observations.layout.ObservationError` (a ValueError) naming the
field, the point and the value.
"""
from __future__ import annotations

import numpy as np

SIGMA_MIN_RELATIVE = 1e-9              # smallest sigma, relative to the ROI's largest extent
MAX_DISPLACEMENT_RELATIVE = 1e3        # largest displacement, relative to the ROI's largest extent


def roi_extent(roi) -> float:
    """The ROI's largest bounding-box edge (m)."""
    return float(np.ptp(roi.mesh.points, axis=0).max())


def displacement_ceiling(roi) -> float:
    """The largest displacement (m, per point) accepted for ``roi``: ``MAX_DISPLACEMENT_RELATIVE`` times its
    extent."""
    return MAX_DISPLACEMENT_RELATIVE * roi_extent(roi)


def sigma_floor(roi) -> float:
    """The smallest ``sigma`` (m) accepted for ``roi``: ``SIGMA_MIN_RELATIVE`` times its extent."""
    return SIGMA_MIN_RELATIVE * roi_extent(roi)


def stiffness_scale(roi) -> float:
    """The ROI's largest stiffness diagonal (N/m): the force per metre of its stiffest node."""
    return float(np.abs(roi.K.diagonal()).max())


def force_ceiling(roi) -> float:
    """The largest probe force (N, per node) accepted for ``roi``: :func:`stiffness_scale` times
    :func:`displacement_ceiling`."""
    return stiffness_scale(roi) * displacement_ceiling(roi)


def sigma_f_floor(roi) -> float:
    """The smallest ``sigma_f`` (N) accepted for ``roi``: ``SIGMA_MIN_RELATIVE`` times
    :func:`stiffness_scale` times the ROI's extent."""
    return SIGMA_MIN_RELATIVE * stiffness_scale(roi) * roi_extent(roi)


def check_displacement(roi, u: np.ndarray, node: np.ndarray, error=ValueError) -> None:
    """Raise ``error`` naming the first point of ``u`` (k, d) m that is not finite or moves farther than
    :func:`displacement_ceiling`; ``node`` (k,) its ROI node (-1: a point between nodes)."""
    if u.size == 0:
        return
    size = np.hypot.reduce(u.reshape(len(u), -1), axis=1)          # no overflow of the squares
    ceiling = displacement_ceiling(roi)
    bad = np.flatnonzero(~(size <= ceiling))                        # NaN and inf included
    if bad.size:
        i = int(bad[0])
        where = f"node {node[i]}" if node[i] >= 0 else f"point {i}"
        if not np.isfinite(u[i]).all():
            raise error(f"displacement of {where} is not finite: {u[i].tolist()} ({bad.size} such points)")
        raise error(f"displacement of {where} is {size[i]:.6g} m, beyond the plausibility bound {ceiling:.6g} m "
                    f"({MAX_DISPLACEMENT_RELATIVE:g} times the ROI's extent {roi_extent(roi):.3g} m; {bad.size} "
                    "such points)")


def check_sigma(roi, sigma: np.ndarray, error=ValueError) -> None:
    """Raise ``error`` naming the first point whose ``sigma`` (k,) m is not finite, not positive or below
    :func:`sigma_floor`."""
    bad = np.flatnonzero(~(np.isfinite(sigma) & (sigma > 0)))
    if bad.size:
        raise error(f"sigma of point {bad[0]} must be a positive finite number of metres, got {sigma[bad[0]]}")
    floor = sigma_floor(roi)
    bad = np.flatnonzero(sigma < floor)
    if bad.size:
        i = int(bad[0])
        raise error(f"sigma of point {i} is {sigma[i]:g} m, below the plausible floor {floor:.3g} m "
                    f"({SIGMA_MIN_RELATIVE:g} of the ROI's extent {roi_extent(roi):.3g} m; {bad.size} such "
                    "points): its weight 1/sigma^2 would overflow the estimator's statistics")


def check_force(roi, force: np.ndarray, node: np.ndarray, error=ValueError) -> None:
    """Raise ``error`` naming the first manipulated node whose probe force (row of ``force`` (p, d) N, ``node``
    (p,) its ROI node) is not finite or is larger than :func:`force_ceiling`."""
    if force.size == 0:
        return
    size = np.hypot.reduce(force.reshape(len(force), -1), axis=1)
    ceiling = force_ceiling(roi)
    bad = np.flatnonzero(~(size <= ceiling))
    if bad.size:
        i = int(bad[0])
        if not np.isfinite(force[i]).all():
            raise error(f"force at manipulated node {node[i]} is not finite: {force[i].tolist()} ({bad.size} such "
                        "nodes)")
        raise error(f"force at manipulated node {node[i]} is {size[i]:.6g} N, beyond the plausibility bound "
                    f"{ceiling:.6g} N (the ROI's largest stiffness diagonal {stiffness_scale(roi):.3g} N/m times "
                    f"{MAX_DISPLACEMENT_RELATIVE:g} times its extent {roi_extent(roi):.3g} m)")


def check_sigma_f(roi, sigma_f, error=ValueError) -> float:
    """``sigma_f`` (N) as a float; raise ``error`` naming the value unless it is one finite number, positive and
    at least :func:`sigma_f_floor`."""
    value = np.asarray(sigma_f, float) if np.ndim(sigma_f) == 0 else None
    if value is None:
        raise error(f"sigma_f must be one number (N, per force component), got shape {np.shape(sigma_f)}")
    value = float(value)
    if not (np.isfinite(value) and value > 0):
        raise error(f"sigma_f must be a positive finite number of newtons, got {value}")
    floor = sigma_f_floor(roi)
    if value < floor:
        raise error(f"sigma_f is {value:g} N, below the plausible floor {floor:.3g} N ({SIGMA_MIN_RELATIVE:g} of the "
                    f"ROI's largest stiffness diagonal times its extent): its weight 1/sigma_f^2 would overflow "
                    "the estimator's statistics")
    return value


def check_probe_force(roi, force, sigma_f, manipulated: np.ndarray, error=ValueError):
    """``(force (p, d) in sorted node order, sigma_f)`` for the ``manipulated`` nodes (p,) as given (force rows in
    that order; ``(None, None)`` without a force); raise ``error`` naming the field and value for a force
    without manipulated nodes, of another shape, not finite or beyond :func:`force_ceiling`, a ``sigma_f``
    without a force or failing :func:`check_sigma_f`."""
    if force is None:
        if sigma_f is not None:
            raise error(f"sigma_f {sigma_f!r} is given without a force")
        return None, None
    f = np.asarray(force, float)
    m = np.asarray(manipulated).ravel()
    if m.size == 0:
        raise error(f"a force (shape {f.shape}) is given but no node is manipulated: the force is the probe's, at "
                    "its nodes")
    if f.shape != (m.size, roi.dim):
        raise error(f"force must have shape ({m.size}, {roi.dim}) (one row per manipulated node), got {f.shape}")
    order = np.argsort(m, kind="stable")
    f = f[order]
    check_force(roi, f, m[order], error)
    return f, None if sigma_f is None else check_sigma_f(roi, sigma_f, error)
