"""PointCloud2 messages of the cbc_ros interfaces <-> core arrays; plain functions, no Node.

Every cloud carries x, y, z (m) in the ROI frame; 2D scenes use z = 0 and need zero out-of-plane
components.  ``node`` fields are ROI node indices.  Without a ``node`` field, points are matched to
ROI nodes by position within ``tol`` (observations, compliance) or located in the ROI mesh (queries).
Every problem raises :class:`MessageError` (a :class:`CloudError`) naming it; nothing is half-applied.

Layouts (what the nodes send):

- observation: x y z (rest) ux uy uz float64, node uint32, manipulated uint8 (1 = probe applied here),
  optional sigma; any subset of the ROI, at nodes or between them: :mod:`.observation_cloud`
- compliance: x y z float32, node uint32, kxx kyy kzz kxy kxz kyz float64 (N/m), one point per
  interface node; the same fields with zero points: "no estimate" (the estimator was reset).  The
  coupled padding model has its own layout (thickness, group, weight): :mod:`.padding_messages`
- force_query: x y z or node; fx fy fz (N).  Loads between nodes are spread by the shape functions.
- displacement_query: x y z or node; dx dy dz (m).  Prescribed at the vertex of the element holding
  the point that is nearest to it (Euclidean), if within ``snap`` (m; parameter ``snap_distance`` of
  the server and the scanner alike): the ROI solver prescribes nodal DOFs only, and a multi-point
  constraint ``sum_k w_k u_k = d`` is not supported.
- deformation: x y z (deformed) float32, ux uy uz float64, node uint32, one point per ROI node

The query and deformation clouds are converted in :mod:`.queries`, the observation cloud in
:mod:`.observation_cloud`; this module holds the node-wise compliance cloud and the rules every cloud shares
(frame, node matching).
"""
from __future__ import annotations

import numpy as np

from ..core.compliance import Compliance, CoupledCompliance
from .point_cloud import CloudError, cloud_to_arrays, create_cloud

XYZ = ("x", "y", "z")
FLOAT, INT = "float", {"uint", "int"}
_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
K_NAMES = ("kxx", "kyy", "kzz", "kxy", "kxz", "kyz")


class MessageError(CloudError):
    """A message that is well-formed PointCloud2 but does not fit this ROI or interface."""


def check_frame(msg, frame_id: str) -> None:
    """Raise MessageError when the message's frame is not ``frame_id``."""
    if msg.header.frame_id != frame_id:
        raise MessageError(f"frame_id {msg.header.frame_id!r} is not the ROI frame {frame_id!r}")


def vectors(cols, names, d, what):
    v = np.stack([cols[k] for k in names], axis=1)
    if d == 2 and np.any(v[:, 2] != 0):
        i = int(np.flatnonzero(v[:, 2])[0])
        raise MessageError(f"{what} of point {i} has out-of-plane component {names[2]} = {v[i, 2]} in a 2D scene")
    return v[:, :d]


def _nodes_from_field(cols, n):
    node = cols["node"]
    bad = np.flatnonzero((node < 0) | (node >= n))
    if bad.size:
        raise MessageError(f"unknown node {node[bad[0]]} at point {bad[0]}: the ROI has nodes 0..{n - 1}")
    return node


def match_nodes(cols, points, tree, tol: float, require_xyz: bool = True) -> np.ndarray:
    """ROI node of every point, from the ``node`` field (checked against x, y, z) or by position."""
    n, d = points.shape
    has_xyz = all(k in cols for k in XYZ)
    if "node" not in cols and not has_xyz:
        raise MessageError("points need a 'node' field or x, y, z")
    if require_xyz and not has_xyz:
        raise MessageError("missing position field(s) x, y, z")
    xyz = vectors(cols, XYZ, d, "position") if has_xyz else None
    if "node" in cols:
        node = _nodes_from_field(cols, n)
        if xyz is not None:
            off = np.linalg.norm(xyz - points[node], axis=1)
            if off.size and off.max() > tol:
                i = int(off.argmax())
                raise MessageError(f"point {i} names node {node[i]} at {points[node[i]].tolist()} m but lies at "
                                   f"{xyz[i].tolist()} m ({off[i]:.3g} m > tolerance {tol} m)")
        return node
    dist, node = tree.query(xyz)
    if dist.max() > tol:
        i = int(dist.argmax())
        raise MessageError(f"point {i} at {xyz[i].tolist()} m is {dist[i]:.3g} m from the nearest ROI node "
                           f"(tolerance {tol} m): unknown node")
    return node.astype(np.int64)


def pad3(a) -> np.ndarray:
    """(q, d) rows as (q, 3), zero beyond d (clouds always carry x, y, z components)."""
    a = np.atleast_2d(np.asarray(a, float))
    out = np.zeros((len(a), 3))
    out[:, :a.shape[1]] = a
    return out


def unique_nodes(node, what):
    vals, counts = np.unique(node, return_counts=True)
    if np.any(counts > 1):
        raise MessageError(f"duplicate node {vals[counts > 1][0]} in {what} ({int((counts > 1).sum())} repeated)")


def compliance_to_cloud(header, comp: Compliance | None, points) -> object:
    """Compliance cloud: one point per interface node with its spring block (N/m); None: no points.

    A :class:`CoupledCompliance` raises ValueError: its node blocks alone would drop the coupling (send
    a padding estimate with :func:`cbc_ros.ros.padding_messages.padding_to_cloud`).
    """
    if isinstance(comp, CoupledCompliance):
        raise ValueError("a coupled compliance cannot be sent as node-wise springs (the coupling between "
                         "interface nodes would be lost): use padding_messages.padding_to_cloud")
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


def header_stamp(header) -> list:
    """``[sec, nanosec]`` of a message header (the form estimates carry in ``meta['stamp']``)."""
    return [int(header.stamp.sec), int(header.stamp.nanosec)]
