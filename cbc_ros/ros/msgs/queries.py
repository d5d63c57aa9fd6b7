"""Query and deformation clouds <-> core arrays: ``force_query`` and ``displacement_query`` in, the
``deformation`` answer out (layouts: :mod:`.rules`), the server's answer packer and the client's query
builder.  The rules every received cloud obeys (frame, node matching, errors) come from :mod:`.rules`.
"""
from __future__ import annotations

import array

import numpy as np
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from cbc_ros.core.fem.locate import OutsideMeshError
from .point_cloud import CloudError, cloud_to_arrays, create_cloud
from .rules import FLOAT, INT, XYZ, MessageError, check_frame, match_nodes, pad3, unique_nodes, vectors

U_NAMES = ("ux", "uy", "uz")
#: The predictive standard deviation per component (m) of an answer with uncertainty: d of them (2D: two).
SIGMA_NAMES = ("sigma_x", "sigma_y", "sigma_z")


class DeformationPacker:
    """Deformation clouds of one ROI, packed fast: the layout, the node column and the rest positions are
    laid out once; each answer writes only the deformed positions and the displacements into a buffer.

    Layout: x y z (deformed position, m), ux uy uz (m), all of ``dtype`` (float32 or float64), then node
    uint32; x first, so that ``read_points_numpy`` of sensor_msgs_py (which compares every requested field
    with the first one) decodes ``['x', 'y', 'z']`` and ``['ux', 'uy', 'uz']``.  With ``sigma``: then
    ``sigma_x sigma_y [sigma_z]`` (d fields, m, of ``dtype``), the answer's standard deviation per node and
    component (:class:`~cbc_ros.core.cbc.uncertainty.PredictiveStd`).
    Byte for byte the cloud of :func:`deformation_to_cloud`; every answer gets its own message and data.
    """

    def __init__(self, points, dtype=np.float32, sigma: bool = False):
        self._rest = pad3(points)
        n, self._shape = len(self._rest), np.shape(np.atleast_2d(points))
        self._dtype = np.dtype(dtype)
        zero = np.zeros(n)
        fields = {k: self._rest[:, a] for a, k in enumerate(XYZ)}
        fields.update({k: zero for k in U_NAMES})
        fields["node"] = np.arange(n)
        names = SIGMA_NAMES[:self._shape[1]] if sigma else ()
        fields.update({k: zero for k in names})
        types = {**dict.fromkeys(XYZ + U_NAMES + names, self._dtype), "node": np.uint32}
        self._template = create_cloud(Header(), fields, dtypes=types)
        self._buf = np.frombuffer(self._template.data, np.uint8).copy()
        offsets = {f.name: f.offset for f in self._template.fields}
        fmt = self._dtype.newbyteorder("<").str
        parts = [("xyz", "x", 3), ("u", "ux", 3)] + ([("s", names[0], len(names))] if sigma else [])
        view = self._buf.view(np.dtype({"names": [a for a, _, _ in parts], "formats": [(fmt, k) for _, _, k in parts],
                                        "offsets": [offsets[f] for _, f, _ in parts],
                                        "itemsize": self._template.point_step}))
        self._xyz, self._u = view["xyz"], view["u"]
        self._s = view["s"] if sigma else None

    def pack(self, header, u, sigma=None) -> object:
        """The cloud of every node at ``points + u`` with its displacement ``u`` (n, d) in m (and, for a
        packer with sigma, ``sigma`` (n, d) in m).

        Raises CloudError when a deformed position, a displacement or a sigma overflows the float type.
        """
        u = np.asarray(u, float)
        if u.shape != self._shape:
            raise ValueError(f"displacements must have shape {self._shape}, got {u.shape}")
        if (sigma is None) != (self._s is None):
            raise ValueError("sigma is given exactly when the packer has the sigma fields")
        d = u.shape[1]
        with np.errstate(over="ignore", invalid="ignore"):
            self._u[:, :d] = u
            np.add(self._rest[:, :d], u, out=self._xyz[:, :d], casting="same_kind")
            if sigma is not None:
                sigma = np.asarray(sigma, float).reshape(self._shape)
                self._s[:] = sigma
        finite = bool(np.isfinite(self._xyz).all() and np.isfinite(self._u).all()
                      and (sigma is None or np.isfinite(self._s).all()))
        if not finite:
            _check_overflow(self._xyz, self._rest[:, :d] + u, XYZ, self._dtype)
            _check_overflow(self._u, u, U_NAMES, self._dtype)
            if sigma is not None:
                _check_overflow(self._s, sigma, SIGMA_NAMES, self._dtype)
        t = self._template
        cloud = PointCloud2(header=header, height=1, width=t.width, fields=list(t.fields), is_bigendian=False,
                            point_step=t.point_step, row_step=t.row_step, is_dense=finite)
        data = array.array("B")
        data.frombytes(self._buf)
        cloud.data = data
        return cloud


def _check_overflow(packed, values, names, dtype):
    """Raise CloudError for the first value that is finite in float64 but not once packed as ``dtype``."""
    d = values.shape[1]
    lost = np.argwhere(~np.isfinite(packed[:, :d]) & np.isfinite(values))
    if lost.size:
        i, a = lost[0]
        raise CloudError(f"field {names[a]!r}: value {values[i, a]} at point {i} overflows {np.dtype(dtype)}")


def deformation_to_cloud(header, points, u, dtype=np.float32, sigma=None) -> object:
    """Deformation cloud: every ROI node at its deformed position, with its displacement (and its ``sigma``)."""
    return DeformationPacker(np.asarray(points, float), dtype, sigma is not None).pack(header, u, sigma)


def sigma_from_cloud(msg) -> np.ndarray | None:
    """``(p, d)`` the sigma fields of an answer (``deformation`` or ``contact``), in point order; None without."""
    names = [f.name for f in msg.fields if f.name in SIGMA_NAMES]
    if not names:
        return None
    names = [k for k in SIGMA_NAMES if k in names]
    cols = cloud_to_arrays(msg, dict.fromkeys(names, FLOAT), allow_empty=True)
    return np.stack([cols[k] for k in names], axis=1)


def deformation_from_cloud(msg):
    """``(node (q,), u (q, 3))`` from a deformation cloud (an empty cloud: a rejected query)."""
    cols = cloud_to_arrays(msg, {"node": INT, **dict.fromkeys(U_NAMES, FLOAT)}, allow_empty=True)
    return cols["node"], np.stack([cols[k] for k in U_NAMES], axis=1)


def _query_cols(msg, frame_id, names):
    check_frame(msg, frame_id)
    return cloud_to_arrays(msg, dict.fromkeys(names, FLOAT), {"node": INT, **dict.fromkeys(XYZ, FLOAT)})


#: The client's force query at nodes (:func:`query_to_cloud`): node uint32, fx fy fz float64, packed.
_NODE_FORCES = (("node", 0, 6, 1), ("fx", 4, 8, 1), ("fy", 12, 8, 1), ("fz", 20, 8, 1))
_NODE_FORCES_DTYPE = np.dtype({"names": ["node", "f"], "formats": ["<u4", ("<f8", 3)], "offsets": [0, 4],
                               "itemsize": 28})


def _node_forces_fast(msg, n: int, d: int):
    """Nodal forces (n, d) of a valid query in the client's layout ``_NODE_FORCES``; None for any other
    cloud and for any problem, which the full parser then reports."""
    k = msg.width * msg.height
    if (msg.is_bigendian or msg.point_step != 28 or msg.row_step != 28 * msg.width or k == 0
            or len(msg.data) != 28 * k
            or tuple((f.name, f.offset, f.datatype, f.count) for f in msg.fields) != _NODE_FORCES):
        return None
    points = np.frombuffer(msg.data, _NODE_FORCES_DTYPE, count=k)
    node, f = points["node"], points["f"]
    if node.max() >= n or not np.isfinite(f).all() or (d == 2 and f[:, 2].any()):
        return None
    out = np.zeros((n, d))
    np.add.at(out, node, f[:, :d])
    return out


def forces_from_cloud(msg, roi, locator, frame_id: str, tol: float) -> np.ndarray:
    """Nodal forces (n, d) in N of a force query; point loads between nodes spread by shape functions."""
    check_frame(msg, frame_id)
    n, d = roi.mesh.points.shape
    fast = _node_forces_fast(msg, n, d)
    if fast is not None:
        return fast
    cols = _query_cols(msg, frame_id, ("fx", "fy", "fz"))
    f = vectors(cols, ("fx", "fy", "fz"), d, "force")
    if "node" in cols:
        node = match_nodes(cols, roi.mesh.points, locator.nodes, tol, require_xyz=False)
        out = np.zeros((n, d))
        np.add.at(out, node, f)
        return out
    if not all(k in cols for k in XYZ):
        raise MessageError("a query needs a 'node' field or x, y, z")
    try:
        return locator.spread(vectors(cols, XYZ, d, "position"), f, n)
    except OutsideMeshError as exc:
        raise MessageError(str(exc)) from exc


def displacements_from_cloud(msg, roi, locator, frame_id: str, tol: float, snap: float):
    """``(nodes (k,), values (k, d))`` of a displacement query; see the module docstring for points."""
    cols = _query_cols(msg, frame_id, ("dx", "dy", "dz"))
    v = vectors(cols, ("dx", "dy", "dz"), roi.dim, "displacement")
    node = displacement_nodes(cols, roi, locator, tol, snap)
    unique_nodes(node, "displacement query")
    return node, v


def displacement_nodes(cols, roi, locator, tol: float, snap: float) -> np.ndarray:
    """The node of every point of a displacement query: its ``node`` field (with x y z within ``tol`` of it),
    or the vertex nearest to x y z of the element holding the point, within ``snap`` m (:mod:`.rules`)."""
    if "node" in cols:
        return match_nodes(cols, roi.mesh.points, locator.nodes, tol, require_xyz=False)
    if not all(k in cols for k in XYZ):
        raise MessageError("a query needs a 'node' field or x, y, z")
    try:
        node, dist = locator.nearest_vertex(vectors(cols, XYZ, roi.dim, "position"))
    except OutsideMeshError as exc:
        raise MessageError(str(exc)) from exc
    if dist.max() > snap:
        i = int(dist.argmax())
        raise MessageError(f"point {i} is {dist[i]:.3g} m from the nearest node of its element (snap distance "
                           f"{snap} m): displacement is prescribed at nodes only")
    return node


def query_to_cloud(header, kind: str, vectors, nodes=None, points=None) -> object:
    """A force ('force') or displacement ('displacement') query cloud at ROI nodes or at points."""
    names = ("fx", "fy", "fz") if kind == "force" else ("dx", "dy", "dz")
    V = pad3(vectors)
    fields, types = {}, {}
    if points is not None:
        P = pad3(points)
        fields.update({k: P[:, a] for a, k in enumerate(XYZ)})
    if nodes is not None:
        fields["node"] = np.asarray(nodes, np.int64).ravel()
        types["node"] = np.uint32
    if not fields:
        raise ValueError("a query needs nodes or points")
    fields.update({k: V[:, a] for a, k in enumerate(names)})
    return create_cloud(header, fields, dtypes=types)
