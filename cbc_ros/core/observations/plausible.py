"""Plausibility bounds on what an estimator takes in, relative to the ROI's size; plain functions.

An observation can be well-formed and finite and still absurd, and some absurd values poison the streamed
statistics for every later fit (the guard of the ROS node sees only a finite estimate):

- ``sigma`` (m, per point): at least ``SIGMA_MIN_RELATIVE`` (1e-9) times the ROI's largest extent, i.e.
  80 pm for an 80 mm ROI, below the resolution of any tracker.  A point's weight is ``1 / sigma^2``, so
  the floor keeps every weighted square ``w u^2`` below about 1e18 (with the displacement bound below),
  far from float64's range; ``sigma = 1e-160`` used to make every weight infinite and every later save
  fail ("Out of range float values are not JSON compliant").

Every check raises :class:`~cbc_ros.core.observations.layout.ObservationError` (a ValueError) naming the
field, the point and the value.
"""
from __future__ import annotations

import numpy as np

SIGMA_MIN_RELATIVE = 1e-9              # smallest sigma, relative to the ROI's largest extent


def roi_extent(roi) -> float:
    """The ROI's largest bounding-box edge (m)."""
    return float(np.ptp(roi.mesh.points, axis=0).max())


def sigma_floor(roi) -> float:
    """The smallest ``sigma`` (m) accepted for ``roi``: ``SIGMA_MIN_RELATIVE`` times its extent."""
    return SIGMA_MIN_RELATIVE * roi_extent(roi)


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
