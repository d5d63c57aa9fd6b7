"""The probe-force fields of the observation cloud (:mod:`.observation_cloud`): ``fx fy fz`` and ``sigma_f``.

A force/torque sensor on the probe measures the force the probe applies to the tissue at its node(s).  The
cloud carries it on the manipulated points (docs/interfaces.md, "observation"):

- ``fx fy fz`` (float, N): all three or none.  Finite at every manipulated point: a manipulated point without
  a force, when the fields exist, is an error (a sensor reads every probe node or none), never "no force".
  At the other points NaN (no measurement; what the scanner and :func:`force_columns` send) or 0; any other
  value is an error, since the estimators assume no external load off the probe.
- ``sigma_f`` (float, N): the force's standard deviation per component, only with the force fields; read at
  the manipulated points, where it must be one finite value (the core checks that it is positive and
  plausible, :func:`cbc_ros.core.observations.plausible.check_sigma_f`); ignored elsewhere.

Plain functions, no Node; columns as :func:`~.point_cloud.cloud_to_arrays` returns them, read without its
finiteness check (NaN is the "no force here" value).
"""
from __future__ import annotations

import numpy as np

from .rules import FLOAT, MessageError, pad3, vectors

F_NAMES = ("fx", "fy", "fz")
#: The optional fields (name -> kind) an observation cloud may carry for the probe force.
FIELDS = {**dict.fromkeys(F_NAMES, FLOAT), "sigma_f": FLOAT}


def probe_force(cols, probe, d):
    """``(force (p, d) at the rows ``probe``, sigma_f)`` from the cloud's columns ``cols`` (module
    docstring; ``d`` the ROI's dimension: in 2D fz must be 0); (None, None) without the fields; MessageError
    naming the field, the point and the value."""
    have = [k for k in F_NAMES if k in cols]
    if not have:
        if "sigma_f" in cols:
            raise MessageError("field 'sigma_f' is given without the force fields fx, fy, fz")
        return None, None
    if len(have) < 3:
        raise MessageError(f"force fields must come together (fx, fy, fz), the cloud has only {have}")
    F = np.stack([cols[k] for k in F_NAMES], axis=1)
    elsewhere = np.ones(len(F), bool)
    elsewhere[probe] = False
    stray = np.flatnonzero(elsewhere & ~np.all(np.isnan(F) | (F == 0), axis=1))
    if stray.size:
        i = int(stray[0])
        raise MessageError(f"point {i} is not manipulated but carries the force {F[i].tolist()} N: only the probe "
                           "is loaded; send NaN (or 0) there")
    f = F[probe]
    bad = np.flatnonzero(~np.isfinite(f).all(axis=1))
    if bad.size:
        i = int(probe[bad[0]])
        raise MessageError(f"manipulated point {i} has no finite force ({F[i].tolist()} N): with fields fx, fy, fz "
                           "every manipulated point must carry its measured force")
    f = vectors(dict(zip(F_NAMES, f.T)), F_NAMES, d, "force")
    if "sigma_f" not in cols or probe.size == 0:
        return f, None
    s = cols["sigma_f"][probe]
    if not np.isfinite(s).all() or np.any(s != s[0]):
        i = int(probe[np.flatnonzero(~np.isfinite(s) | (s != s[0]))[0]])
        raise MessageError(f"field 'sigma_f' must be one finite value at every manipulated point: point {i} has "
                           f"{cols['sigma_f'][i]}, point {int(probe[0])} {s[0]}")
    return f, float(s[0])


def force_columns(node, manipulated, force, sigma_f=None) -> dict:
    """``fx fy fz`` (and ``sigma_f``) columns for a cloud whose points have the ROI nodes ``node``: the rows of
    ``force`` (p, d) N at the points of their ``manipulated`` nodes (p,), NaN elsewhere."""
    m = np.asarray(manipulated, np.int64).ravel()
    sorter = np.argsort(node)
    rows = sorter[np.minimum(np.searchsorted(node, m, sorter=sorter), len(node) - 1)]
    if not np.array_equal(np.asarray(node)[rows], m):
        raise ValueError(f"manipulated node(s) {np.setdiff1d(m, node)[:10].tolist()} are not points of the cloud")
    F = np.full((len(node), 3), np.nan)
    F[rows] = pad3(force)
    out = dict(zip(F_NAMES, F.T))
    if sigma_f is not None:
        out["sigma_f"] = np.where(np.isin(np.arange(len(node)), rows), float(sigma_f), np.nan)
    return out
