"""The node-wise ``compliance`` cloud <-> :class:`~cbc_ros.core.cbc.compliance.Compliance`; plain functions, no Node.

Layout: x y z float32, node uint32, kxx kyy kzz kxy kxz kyz float64 (N/m), one point per interface node;
the same fields with zero points: "no estimate" (the estimator was reset).  The rules every received
cloud obeys (frame, node matching) are :mod:`.rules`.
"""
from __future__ import annotations

import numpy as np

from cbc_ros.core.cbc.compliance import Compliance, CoupledCompliance
from .point_cloud import cloud_to_arrays, create_cloud
from .rules import FLOAT, INT, XYZ, MessageError, check_frame, header_stamp, match_nodes, pad3, unique_nodes

_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
K_NAMES = ("kxx", "kyy", "kzz", "kxy", "kxz", "kyz")


def compliance_to_cloud(header, comp: Compliance | None, points) -> object:
    """Compliance cloud: one point per interface node with its spring block (N/m); None: no points.

    A :class:`CoupledCompliance` raises ValueError: its node blocks alone would drop the coupling (send
    a padding estimate with :func:`cbc_ros.ros.msgs.padding_cloud.padding_to_cloud`).
    """
    if isinstance(comp, CoupledCompliance):
        raise ValueError("a coupled compliance cannot be sent as node-wise springs (the coupling between "
                         "interface nodes would be lost): use padding_cloud.padding_to_cloud")
    if comp is None:
        comp = Compliance(np.zeros(0, np.int64), np.zeros((0, points.shape[1], points.shape[1])))
    d = comp.dim
    xyz = pad3(points[comp.nodes])
    fields = {k: xyz[:, a] for a, k in enumerate(XYZ)}
    fields["node"] = comp.nodes
    for name, (a, b) in zip(K_NAMES, _PAIRS):
        fields[name] = comp.blocks[:, a, b] if max(a, b) < d else np.zeros(comp.nodes.size)
    types = dict.fromkeys(XYZ, np.float32)
    types["node"] = np.uint32
    return create_cloud(header, fields, dtypes=types)


def compliance_from_cloud(msg, roi, tree, frame_id: str, tol: float, model: str = "block",
                          allow_empty: bool = False) -> Compliance | None:
    """Validated PSD :class:`Compliance` on exactly the ROI's interface nodes.

    A cloud with the compliance fields and no points means "no estimate": None if ``allow_empty``,
    else MessageError.
    """
    check_frame(msg, frame_id)
    cols = cloud_to_arrays(msg, dict.fromkeys(K_NAMES, FLOAT), {"node": INT, **dict.fromkeys(XYZ, FLOAT)},
                           allow_empty=allow_empty)
    if len(cols[K_NAMES[0]]) == 0:
        return None
    node = match_nodes(cols, roi.mesh.points, tree, tol, require_xyz=False)
    unique_nodes(node, "compliance")
    if not np.array_equal(np.sort(node), roi.interface):
        extra, lack = np.setdiff1d(node, roi.interface), np.setdiff1d(roi.interface, node)
        raise MessageError(f"compliance must cover the {roi.interface.size} interface nodes exactly, got "
                           f"{node.size} points (not interface: {extra[:5].tolist()}, missing: {lack[:5].tolist()})")
    d = roi.dim
    blocks = np.zeros((node.size, d, d))
    for name, (a, b) in zip(K_NAMES, _PAIRS):
        if max(a, b) < d:
            blocks[:, a, b] = blocks[:, b, a] = cols[name]
        elif np.any(cols[name] != 0):
            raise MessageError(f"field {name!r} must be 0 in a 2D scene")
    low = np.linalg.eigvalsh(blocks).min(axis=1) if node.size else np.zeros(0)
    scale = np.abs(blocks).max(initial=0.0)
    if low.size and low.min() < -1e-9 * scale:
        i = int(low.argmin())
        raise MessageError(f"compliance block of node {node[i]} is not positive semi-definite "
                           f"(eigenvalue {low[i]:.4g} N/m)")
    order = np.argsort(node)
    return Compliance(node[order], blocks[order], model, {"stamp": header_stamp(msg.header)})
