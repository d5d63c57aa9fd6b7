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
- no manipulated node is a fixed (held) node: a held node cannot be moved by a probe.

Not checkable from one observation, so documented (docs/interfaces.md): loads on the interface nodes or
outside the ROI (they look exactly like a different compliance), and loads at free-surface or interior
nodes that measurement noise hides (``K u`` there is zero without noise, but ``K`` amplifies noise).
"""
from __future__ import annotations

import numpy as np

from .estimators import ObservationError


def check_assumptions(roi, u, manipulated) -> None:
    """Raise :class:`ObservationError` for an observation that breaks the no-other-load assumption."""
    m = np.asarray(manipulated, np.int64).ravel()
    if m.size == 0:
        mag = np.linalg.norm(np.asarray(u, float), axis=1)
        i = int(mag.argmax()) if mag.size else 0
        moved = f"largest displacement {mag[i]:.3g} m at node {i}" if mag.size and mag[i] > 0 else "at rest"
        raise ObservationError("observation has no manipulated node (field 'manipulated' all 0): an estimate "
                               "needs the probed node(s) flagged, since every other node is assumed free of "
                               f"external load ({moved})")
    held = np.intersect1d(m, roi.fixed)
    if held.size:
        raise ObservationError(f"manipulated node(s) {held[:10].tolist()} are fixed (held) nodes of the ROI: "
                               "a probe cannot move them")
