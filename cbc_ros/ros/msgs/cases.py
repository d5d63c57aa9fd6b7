"""Batch and contact-only clouds <-> :class:`~cbc_ros.core.cbc.cases.LoadCases`: the ``case`` field of
``force_query`` / ``displacement_query`` (many load cases, one answer), the ``contact_query`` topic
(answers at the query's own nodes only, on ``contact``) and their answers.  Layouts: docs/interfaces.md.

A batch or contact query addresses nodes: a ``node`` field, or x y z within ``tol`` of a node (forces)
or within ``snap`` of an element's vertex (displacements, the rule of :mod:`.queries`).  ``case`` (any
integer field) numbers the load cases 0..q-1, each with at least one point, q <= :data:`MAX_CASES`;
without it every point belongs to case 0.  Every problem raises :class:`~.rules.MessageError` naming it.
"""
from __future__ import annotations

import array

import numpy as np
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from cbc_ros.core.cbc.cases import LoadCases
from .point_cloud import cloud_to_arrays, create_cloud
from .queries import SIGMA_NAMES, U_NAMES, displacement_nodes
from .rules import FLOAT, INT, XYZ, MessageError, check_frame, match_nodes, pad3, vectors

CASE = "case"
MAX_CASES = 10000
F_NAMES, D_NAMES = ("fx", "fy", "fz"), ("dx", "dy", "dz")
NAMES = {"force": F_NAMES, "displacement": D_NAMES}


def has_case(msg) -> bool:
    """True when the cloud has a ``case`` field (a batch)."""
    return any(f.name == CASE for f in msg.fields)


def contact_kind(msg) -> str:
    """'force' (fields fx fy fz) or 'displacement' (dx dy dz) of a ``contact_query``; MessageError otherwise."""
    names = {f.name for f in msg.fields}
    kinds = [k for k, fields in NAMES.items() if names & set(fields)]
    if len(kinds) != 1:
        raise MessageError(f"a contact query has fields fx fy fz (forces) or dx dy dz (displacements), "
                           f"not {'both' if kinds else 'neither'}; cloud has {sorted(names)}")
    return kinds[0]


def _client_layout(kind: str, case: bool):
    """The fields of :func:`cases_to_cloud`'s clouds (node, [case], 3 float64 values) and their dtype."""
    head = (("node", 0, 6, 1), (CASE, 4, 6, 1)) if case else (("node", 0, 6, 1),)
    at = 4 * len(head)
    fields = head + tuple((k, at + 8 * a, 8, 1) for a, k in enumerate(NAMES[kind]))
    names, formats = ["node", CASE][:len(head)] + ["v"], ["<u4"] * len(head) + [("<f8", 3)]
    dtype = np.dtype({"names": names, "formats": formats, "offsets": [0, 4][:len(head)] + [at], "itemsize": at + 24})
    return fields, dtype


_LAYOUTS = {(kind, case): _client_layout(kind, case) for kind in NAMES for case in (False, True)}


def _fast(msg, kind: str, n: int, d: int):
    """``(node, case or None, values)`` of a valid cloud in a layout of :func:`cases_to_cloud`; None for any
    other cloud and for any problem (the full parser then reports it)."""
    p = msg.width * msg.height
    fields, dtype = _LAYOUTS[(kind, len(msg.fields) == 5)] if len(msg.fields) in (4, 5) else (None, None)
    if (dtype is None or msg.is_bigendian or msg.point_step != dtype.itemsize or p == 0
            or msg.row_step != dtype.itemsize * msg.width or len(msg.data) != dtype.itemsize * p
            or tuple((f.name, f.offset, f.datatype, f.count) for f in msg.fields) != fields):
        return None
    points = np.frombuffer(msg.data, dtype, count=p)
    node, v = points["node"].astype(np.int64), points["v"]
    if node.max() >= n or not np.isfinite(v).all() or (d == 2 and v[:, 2].any()):
        return None
    case = points[CASE].astype(np.int64) if CASE in dtype.names else None
    return node, case, v[:, :d].copy()


def cases_from_cloud(msg, roi, locator, frame_id: str, tol: float, snap: float, kind: str) -> LoadCases:
    """The load cases of a batch or contact query of ``kind`` ('force' / 'displacement')."""
    check_frame(msg, frame_id)
    names, d = NAMES[kind], roi.dim
    fast = _fast(msg, kind, roi.mesh.n_nodes, d)
    if fast is not None:
        node, case, values = fast
        case, q = _cases(case, node.size)
        if kind == "displacement":
            _unique_per_case(node, case)
        return LoadCases(kind, node, values, case, q)
    cols = cloud_to_arrays(msg, dict.fromkeys(names, FLOAT), {"node": INT, CASE: INT, **dict.fromkeys(XYZ, FLOAT)})
    values = vectors(cols, names, d, kind)
    if kind == "displacement":
        node = displacement_nodes(cols, roi, locator, tol, snap)
    elif "node" in cols or all(k in cols for k in XYZ):
        node = match_nodes(cols, roi.mesh.points, locator.nodes, tol, require_xyz=False)
    else:
        raise MessageError("a batch or contact force query needs a 'node' field or x, y, z at nodes")
    case, q = _cases(cols.get(CASE), node.size)
    if kind == "displacement":
        _unique_per_case(node, case)
    return LoadCases(kind, node, values, case, q)


def _cases(case, p: int):
    """Case of every point (p,) and their number; MessageError naming the field ``case``."""
    if case is None:
        return np.zeros(p, np.int64), 1
    if case.min() < 0 or case.max() >= MAX_CASES:
        i = int(np.flatnonzero((case < 0) | (case >= MAX_CASES))[0])
        raise MessageError(f"field 'case': value {case[i]} at point {i} is outside 0..{MAX_CASES - 1}")
    q = int(case.max()) + 1
    empty = np.flatnonzero(np.bincount(case, minlength=q) == 0)
    if empty.size:
        raise MessageError(f"field 'case': cases are numbered 0..{q - 1} without gaps; case {empty[0]} has no "
                           f"point ({empty.size} missing)")
    return case, q


def _unique_per_case(node, case):
    order = np.lexsort((node, case))
    same = (np.diff(node[order]) == 0) & (np.diff(case[order]) == 0)
    if same.any():
        i = order[int(np.flatnonzero(same)[0])]
        raise MessageError(f"duplicate node {node[i]} in case {case[i]} of a displacement query")


class ContactPacker:
    """``contact`` answers packed fast: one layout per (points, reactions or not, sigma or not), built once and
    reused; each answer fills a new buffer.  Byte for byte the clouds of :func:`contact_to_cloud`."""

    def __init__(self):
        self._templates = {}

    def pack(self, header, cases: LoadCases, contact, reactions=None, sigma=None) -> object:
        """The answer cloud (see :func:`contact_to_cloud`)."""
        p, with_f, with_s = cases.node.size, reactions is not None, sigma is not None
        entry = self._templates.get((p, with_f, with_s))
        if entry is None:
            if len(self._templates) >= 64:         # queries of many sizes: start again
                self._templates.clear()
            t = _contact_cloud(Header(), cases, contact, reactions, sigma)
            entry = self._templates[(p, with_f, with_s)] = (t, _contact_dtype(t))
        t, dtype = entry
        out = np.zeros(p, dtype)
        out["node"], out[CASE] = cases.node, cases.case
        d = np.shape(contact)[1]
        out["u"][:, :d] = contact
        if with_f:
            out["f"][:, :d] = reactions
        if with_s:
            out["s"] = sigma
        dense = all(np.isfinite(out[k]).all() for k in dtype.names if k not in ("node", CASE))
        cloud = PointCloud2(header=header, height=1, width=p, fields=list(t.fields), is_bigendian=False,
                            point_step=t.point_step, row_step=t.row_step, is_dense=bool(dense))
        data = array.array("B")
        data.frombytes(out.view(np.uint8))
        cloud.data = data
        return cloud


def _contact_dtype(t):
    offsets = {f.name: f.offset for f in t.fields}
    names, formats, offs = ["node", CASE, "u"], ["<u4", "<u4", ("<f8", 3)], [0, 4, offsets["ux"]]
    if "fx" in offsets:
        names, formats, offs = names + ["f"], formats + [("<f8", 3)], offs + [offsets["fx"]]
    sigma = [k for k in SIGMA_NAMES if k in offsets]
    if sigma:
        names, formats, offs = names + ["s"], formats + [("<f8", len(sigma))], offs + [offsets[sigma[0]]]
    return np.dtype({"names": names, "formats": formats, "offsets": offs, "itemsize": t.point_step})


def contact_to_cloud(header, cases: LoadCases, contact, reactions=None, sigma=None) -> object:
    """The ``contact`` answer: per query point (query order) node uint32, case uint32, ux uy uz float64,
    for displacement queries fx fy fz float64 (the reactions), and with ``sigma`` (p, d) the displacement's
    standard deviation ``sigma_x sigma_y [sigma_z]`` float64 (m)."""
    return _contact_cloud(header, cases, contact, reactions, sigma)


def _contact_cloud(header, cases, contact, reactions, sigma=None):
    fields = {"node": cases.node, CASE: cases.case}
    types = {"node": np.uint32, CASE: np.uint32}
    U = pad3(contact)
    fields.update({k: U[:, a] for a, k in enumerate(U_NAMES)})
    if reactions is not None:
        R = pad3(reactions)
        fields.update({k: R[:, a] for a, k in enumerate(F_NAMES)})
    if sigma is not None:
        S = np.asarray(sigma, float)
        fields.update({k: S[:, a] for a, k in enumerate(SIGMA_NAMES[:S.shape[1]])})
    return create_cloud(header, fields, dtypes=types)


def empty_contact(header) -> object:
    """A rejected contact query's answer: the layout with no points."""
    fields = {"node": np.zeros(0, np.uint32), CASE: np.zeros(0, np.uint32), **{k: np.zeros(0) for k in U_NAMES}}
    return create_cloud(header, fields)


def contact_from_cloud(msg) -> dict:
    """``{'node', 'case', 'u', 'f'}`` of a ``contact`` answer (f None for a force query's answer)."""
    cols = cloud_to_arrays(msg, {"node": INT, **dict.fromkeys(U_NAMES, FLOAT)},
                           {CASE: INT, **dict.fromkeys(F_NAMES, FLOAT)}, allow_empty=True)
    node = cols["node"]
    return {"node": node, "case": cols.get(CASE, np.zeros(node.size, np.int64)),
            "u": np.stack([cols[k] for k in U_NAMES], axis=1),
            "f": np.stack([cols[k] for k in F_NAMES], axis=1) if "fx" in cols else None}


def batch_deformation_to_cloud(header, points, u, dtype=np.float32, sigma=None) -> object:
    """A batch's ``deformation`` answer: the deformation layout of :mod:`.queries` per case, case after case,
    with ``case`` uint32 after ``node``; ``u`` (q, n, d); with ``sigma`` (q, n, d) the fields ``sigma_x
    sigma_y [sigma_z]`` of ``dtype`` after ``case``."""
    u = np.asarray(u, float)
    q, n, d = u.shape
    rest = np.tile(pad3(points), (q, 1))
    U = pad3(u.reshape(q * n, d))
    fields = {k: rest[:, a] + U[:, a] for a, k in enumerate(XYZ)}
    fields.update({k: U[:, a] for a, k in enumerate(U_NAMES)})
    fields["node"] = np.tile(np.arange(n), q)
    fields[CASE] = np.repeat(np.arange(q), n)
    names = SIGMA_NAMES[:d] if sigma is not None else ()
    if sigma is not None:
        S = np.asarray(sigma, float).reshape(q * n, d)
        fields.update({k: S[:, a] for a, k in enumerate(names)})
    types = {**dict.fromkeys(XYZ + U_NAMES + names, np.dtype(dtype)), "node": np.uint32, CASE: np.uint32}
    return create_cloud(header, fields, dtypes=types)


def batch_from_cloud(msg):
    """``(case (p,), node (p,), u (p, 3))`` of a ``deformation`` answer (case zeros for a single answer)."""
    cols = cloud_to_arrays(msg, {"node": INT, **dict.fromkeys(U_NAMES, FLOAT)}, {CASE: INT}, allow_empty=True)
    node = cols["node"]
    return cols.get(CASE, np.zeros(node.size, np.int64)), node, np.stack([cols[k] for k in U_NAMES], axis=1)


def cases_to_cloud(header, kind: str, vectors, nodes, case=None) -> object:
    """A batch / contact query at ROI ``nodes`` (p,): node uint32, [case uint32], then fx fy fz or dx dy dz
    float64 (``vectors`` (p, d))."""
    V = pad3(vectors)
    fields = {"node": np.asarray(nodes, np.int64).ravel()}
    types = {"node": np.uint32}
    if case is not None:
        fields[CASE], types[CASE] = np.asarray(case, np.int64).ravel(), np.uint32
    fields.update({k: V[:, a] for a, k in enumerate(NAMES[kind])})
    return create_cloud(header, fields, dtypes=types)
