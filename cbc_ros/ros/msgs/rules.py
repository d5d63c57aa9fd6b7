"""The rules every received cloud obeys, in one place: the codecs of :mod:`cbc_ros.ros` call these.

Every cloud carries x, y, z (m) in the ROI frame; 2D scenes use z = 0 and need zero out-of-plane
components (:func:`vectors`).  ``node`` fields are ROI node indices.  Without a ``node`` field, points are
matched to ROI nodes by position within ``tol`` (:func:`match_nodes`: observations, compliance) or
located in the ROI mesh (queries).  A cloud names the ROI frame (:func:`check_frame`), lists a node at
most once where that matters (:func:`unique_nodes`), and every problem raises :class:`MessageError` (a
:class:`CloudError`) naming it; nothing is half-applied.

Layouts (what the nodes send):

- observation: x y z (rest) ux uy uz float64, node uint32, manipulated uint8 (1 = probe applied here),
  optional sigma, optional probe force fx fy fz (NaN off the probe) and sigma_f (:mod:`.probe_force`); any
  subset of the ROI, at nodes or between them: :mod:`.observation_cloud`
- compliance: x y z float32, node uint32, kxx kyy kzz kxy kxz kyz float64 (N/m), one point per
  interface node; the same fields with zero points: "no estimate" (the estimator was reset):
  :mod:`.compliance_cloud`.  The coupled padding model has its own layout (thickness, group, weight):
  :mod:`.padding_cloud`
- force_query: x y z or node; fx fy fz (N).  Loads between nodes are spread by the shape functions.
- displacement_query: x y z or node; dx dy dz (m).  Prescribed at the vertex of the element holding
  the point that is nearest to it (Euclidean), if within ``snap`` (m; parameter ``snap_distance`` of
  the server and the scanner alike): the ROI solver prescribes nodal DOFs only, and a multi-point
  constraint ``sum_k w_k u_k = d`` is not supported.
- deformation: x y z (deformed) float32, ux uy uz float64, node uint32, one point per ROI node
- batches: a ``case`` field in a query numbers its load cases 0..q-1; the answer adds ``case`` uint32
  after ``node`` (:mod:`.cases`)
- contact_query: node or x y z at nodes, [case], fx fy fz or dx dy dz; its answer ``contact``: node,
  case uint32, ux uy uz, for displacements fx fy fz float64, one point per query point (:mod:`.cases`)

The query and deformation clouds are converted in :mod:`.queries`, the ROI's own cloud in
:mod:`.roi_cloud`, the deformation marker in :mod:`.marker`.
"""
from __future__ import annotations

import numpy as np

from .point_cloud import CloudError

XYZ = ("x", "y", "z")
FLOAT, INT = "float", {"uint", "int"}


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


def header_stamp(header) -> list:
    """``[sec, nanosec]`` of a message header (the form estimates carry in ``meta['stamp']``)."""
    return [int(header.stamp.sec), int(header.stamp.nanosec)]


def observation_stamp(header) -> tuple:
    """``(sec, nanosec)`` of an observation's header; MessageError for a stamp before the epoch (ROS time
    0; an unset stamp, 0, is accepted).  An older stamp than the estimate's is fine: the estimate keeps the
    newest stamp it has taken in (:mod:`cbc_ros.ros.runtime.fit_loop`)."""
    sec, nsec = int(header.stamp.sec), int(header.stamp.nanosec)
    if sec < 0:
        raise MessageError(f"observation header stamp {sec} s {nsec} ns is negative: observations must be "
                           "stamped at or after the epoch (ROS time 0)")
    return sec, nsec
