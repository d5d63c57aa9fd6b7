"""Changed bodies for the tracking experiment: the same ROI on an exterior made stiffer or softer, or held
by an extra node set (a retractor, a second instrument).

The ground truth of a changed body is the full model rebuilt with the change (a new
:class:`~cbc_ros.core.scene.model.Scene` on the same mesh and ROI cells, so the ROI's nodes, cells and own
stiffness are unchanged, :mod:`cbc_ros.core.scene.changes`) and its ROI response to the same palpations.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from cbc_ros.core.scene.changes import held_exterior, scaled_exterior
from cbc_ros.core.scene.model import Scene

CHANGES = {"stiffer x3": ("scale", 3.0), "softer x1/3": ("scale", 1.0 / 3.0), "held region": ("held", None)}
HELD_RADIUS = 0.4      # held region: exterior nodes within this fraction of the ROI's smallest extent ...
HELD_OFFSET = 0.75     # ... of a point this fraction of the ROI's x extent beside its centre, at 3/4 height


def held_nodes(scene: Scene) -> np.ndarray:
    """Exterior nodes (full numbering, not ROI nodes) of the held region (module constants); raises
    ValueError when the region holds none."""
    pts = scene.full.points
    roi_pts = scene.roi.mesh.points
    lo, hi = roi_pts.min(axis=0), roi_pts.max(axis=0)
    centre = 0.5 * (lo + hi)
    centre[0] += HELD_OFFSET * (hi[0] - lo[0])
    centre[-1] = lo[-1] + 0.75 * (hi[-1] - lo[-1])
    near = np.linalg.norm(pts - centre, axis=1) <= HELD_RADIUS * float(np.min(hi - lo))
    outside = np.ones(len(pts), bool)
    outside[scene.sub.node_map] = False
    nodes = np.flatnonzero(near & outside)
    if nodes.size == 0:
        raise ValueError(f"the held region around {centre.tolist()} m holds no exterior node")
    return nodes


def changed(exp, change: str):
    """A copy of the experiment scene ``exp`` with the body changed by ``change`` (a key of ``CHANGES``)."""
    if change not in CHANGES:
        raise ValueError(f"change must be one of {sorted(CHANGES)}, got {change!r}")
    kind, factor = CHANGES[change]
    sc = exp.scene
    if kind == "scale":
        scene = scaled_exterior(sc, factor)
    else:
        scene = held_exterior(sc, held_nodes(sc))
    if not np.array_equal(scene.sub.node_map, sc.sub.node_map):
        raise ValueError(f"change {change!r} altered the ROI's node numbering")
    return dataclasses.replace(exp, scene=scene, meta=dict(exp.meta, change=change))
