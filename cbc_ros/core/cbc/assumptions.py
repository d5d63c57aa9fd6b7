"""What an observation assumes, and the part of it that can be checked from the observation alone.

Every estimator reads an observation as a static equilibrium of the whole body in which the only external
loads act at the *manipulated* ROI nodes (the probe); every other node, in the ROI and outside it, carries
no load (NOTES, "the method in one page": ``f = 0`` on every row that is not manipulated).  A load
anywhere else (a second tool, a hand, gravity changing with pose, a contact that is not flagged) is read as
compliance and biases the estimate.

Checked here (:func:`check_assumptions`):

- at least one manipulated node: with no load at all and the body held, the displacements are zero, and an
  observation without a manipulated node is either at rest (no information) or driven by a load it does not
  name;
- no manipulated node is a fixed (held) node: a held node cannot be moved by a probe;
- optionally (``load_tolerance`` > 0), no load at the free-surface and interior nodes: the compliance is
  zero there, so equilibrium leaves ``(K u)_i = 0`` at every such node that is not manipulated.
  :func:`unloaded_residual` compares the largest ``|(K u)_i|`` there with the largest at the manipulated
  nodes (the probe's force).  Noise-free observations give about 1e-13; with SNR-20 noise ``K`` amplifies
  the noise to 2-8 (the shipped scenes), so the check suits clean data only and is off by default.

Not checkable from one observation, so documented (docs/interfaces.md): loads on the interface nodes or
outside the ROI (they look exactly like a different compliance), and loads at free-surface or interior
nodes that measurement noise hides.
"""
from __future__ import annotations

import numpy as np

from .estimators import ObservationError


def unloaded_residual(roi, u, manipulated):
    """``(ratio, node)``: the largest nodal ``|K u|`` at free-surface and interior nodes that are not
    manipulated, relative to the largest at the manipulated nodes, and the node where it occurs
    (``(0.0, -1)`` when there is no such node; ``inf`` when the manipulated nodes carry no force)."""
    u = np.asarray(u, float)
    m = np.asarray(manipulated, np.int64).ravel()
    r = np.linalg.norm((roi.K @ u.ravel()).reshape(u.shape), axis=1)
    free = np.setdiff1d(np.union1d(roi.classes["surface"], roi.classes["interior"]), m)
    if free.size == 0:
        return 0.0, -1
    i = int(free[r[free].argmax()])
    scale = r[m].max(initial=0.0)
    return (r[i] / scale if scale > 0 else (np.inf if r[i] > 0 else 0.0)), i


def check_assumptions(roi, u, manipulated, load_tolerance: float = 0.0, layout=None) -> None:
    """Raise :class:`ObservationError` for an observation that breaks the no-other-load assumption
    (``load_tolerance`` > 0: also :func:`unloaded_residual` above it, which needs every node's displacement).
    ``layout`` (:class:`~cbc_ros.core.observations.layout.Layout`, None: every node in order) places the rows of
    ``u``."""
    m = np.asarray(manipulated, np.int64).ravel()
    partial = layout is not None and not layout.full
    if m.size == 0:
        mag = np.linalg.norm(np.asarray(u, float), axis=1)
        i = int(mag.argmax()) if mag.size else 0
        where = f"point {i}" if partial and layout.node[i] < 0 else f"node {layout.node[i] if partial else i}"
        moved = f"largest displacement {mag[i]:.3g} m at {where}" if mag.size and mag[i] > 0 else "at rest"
        raise ObservationError("observation has no manipulated node (field 'manipulated' all 0): an estimate "
                               "needs the probed node(s) flagged, since every other node is assumed free of "
                               f"external load ({moved})")
    held = np.intersect1d(m, roi.fixed)
    if held.size:
        raise ObservationError(f"manipulated node(s) {held[:10].tolist()} are fixed (held) nodes of the ROI: "
                               "a probe cannot move them")
    if load_tolerance > 0:
        if partial:
            raise ObservationError(f"the load check (load_tolerance {load_tolerance}) needs every ROI node's "
                                   f"displacement; the observation has {layout.k} points")
        ratio, i = unloaded_residual(roi, u, m)
        if ratio > load_tolerance:
            raise ObservationError(f"node {i} (free surface or interior, not manipulated) is out of equilibrium: "
                                   f"|K u| there is {ratio:.3g} x the largest at the manipulated node(s) "
                                   f"(load_tolerance {load_tolerance}): an unflagged load, or noise")
