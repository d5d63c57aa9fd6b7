"""The observation cloud (topic ``observations``) <-> core :class:`~cbc_ros.core.observations.layout.Observation`.

Plain functions and a cache, no Node.  A cloud holds any subset of the ROI, each point at a node or anywhere
inside the ROI mesh (docs/interfaces.md, "observation"):

- required: ``x y z`` rest position (m), ``ux uy uz`` displacement (m), float;
- ``node`` (int, optional): the point's ROI node, or the sentinel -1 (signed field) / 4294967295 (uint32
  field): "located by x y z".  A node point must lie within ``tol`` of its node.  A point without a node
  (no field, or the sentinel) within ``tol`` of a node *is* that node; otherwise it is located in the ROI
  mesh and its displacement is the barycentric interpolation of its element's nodal displacements (outside
  the mesh: rejected, naming the point);
- ``manipulated`` (int 0/1, optional): where the probe acts; such a point must be a node;
- ``sigma`` (float, m, optional): the point's standard deviation, > 0; the fit weighs it by 1 / sigma^2;
- ``fx fy fz`` (float, N, optional, all three or none): the force the probe applies to the tissue, measured
  by a force sensor on it: finite at every manipulated point (a manipulated point without one is an error,
  not "no force"); elsewhere NaN (no measurement: what the scanner sends) or 0, any other value is an error
  (a load where none is assumed); ``sigma_f`` (float, N, optional, only with the force): its standard
  deviation per component, one value, equal at every manipulated point (read there only); :mod:`.probe_force`.

Each node at most once.  A cloud that gives every ROI node once through node points, in any order, is the
full field (today's layout; it is put in node order).  Locating points costs a k-d tree query per point, so
:class:`LayoutCache` keeps the last few layouts keyed by the bytes of the ``node`` and ``x y z`` columns: a
tracker that sends the same points every frame is located once.
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np
from scipy.spatial import cKDTree

from cbc_ros.core.cbc.estimators import ObservationError, check_observation
from cbc_ros.core.fem.locate import Locator, OutsideMeshError, check_in_box
from cbc_ros.core.observations.layout import Layout, full_layout, make_layout
from .point_cloud import cloud_to_arrays, create_cloud
from .probe_force import FIELDS as FORCE_FIELDS, force_columns, probe_force
from .rules import FLOAT, INT, XYZ, MessageError, check_frame, pad3, vectors

U_NAMES = ("ux", "uy", "uz")
OFF_NODE = (-1, 2**32 - 1)               # the ``node`` value of an off-node point: signed / uint32 field
#: Points accepted in one observation (checked before the cloud's columns are converted).  Locating a point
#: costs about 7 us (the 3D phantom's ROI, ``python -m cbc_ros.bench observations``): a cloud of new points
#: at the cap takes about a second, once (then its layout is cached).
MAX_POINTS = 1 << 17


class LayoutCache:
    """Layouts of observation clouds on ``roi``, the ``size`` most recently used ones kept."""

    def __init__(self, roi, tol: float, locator: Locator | None = None, size: int = 8, tree=None):
        self.roi, self.tol, self.size = roi, float(tol), int(size)
        self._locator = locator
        self.tree = tree if tree is not None else (locator.nodes if locator is not None else cKDTree(roi.mesh.points))
        self._full = full_layout(roi.mesh)
        self._layouts: OrderedDict = OrderedDict()
        self.hits = self.misses = 0

    @property
    def locator(self) -> Locator:
        """The ROI mesh's point locator (built on the first off-node point)."""
        if self._locator is None:
            self._locator = Locator(self.roi.mesh)
        return self._locator

    def get(self, cols: dict, xyz: np.ndarray) -> tuple[Layout, np.ndarray | None]:
        """``(layout, order)`` of the cloud's points: ``order`` None, or the permutation that puts a full field
        given out of order into node order (row ``i`` of the layout is point ``order[i]``)."""
        h = hashlib.sha1(xyz.tobytes())
        if "node" in cols:
            h.update(b"node")
            h.update(cols["node"].tobytes())
        return self._cached(h.digest(), lambda: self._build(cols, xyz))

    def _cached(self, key, build):
        hit = self._layouts.get(key)
        if hit is not None:
            self._layouts.move_to_end(key)
            self.hits += 1
            return hit
        self.misses += 1
        value = build()
        self._layouts[key] = value
        if len(self._layouts) > self.size:
            self._layouts.popitem(last=False)
        return value

    def observation(self, u, manipulated, node, points, sigma=None, force=None, sigma_f=None):
        """A validated observation from arrays (a journal record): ``node`` (k,) with -1 for points located
        from ``points`` (k, d), the probe ``force`` (p, d) and ``sigma_f``; ObservationError naming the
        problem."""
        node = np.asarray(node, np.int64)
        h = hashlib.sha1(b"arrays" + node.tobytes())
        off = node < 0
        h.update(np.ascontiguousarray(np.asarray(points, float)[off]).tobytes())
        layout, _ = self._cached(h.digest(), lambda: (make_layout(self.roi.mesh, node, points, self.locator), None))
        return check_observation(self.roi, u, manipulated, layout, sigma, force, sigma_f)

    def _build(self, cols, xyz):
        pts = self.roi.mesh.points
        n = len(pts)
        node = self._nodes(cols, xyz)
        on = node >= 0
        vals, counts = np.unique(node[on], return_counts=True)
        if np.any(counts > 1):
            v = vals[counts > 1][0]
            where = np.flatnonzero(node == v)[:2].tolist()
            raise MessageError(f"duplicate node {v} in observation (points {where}; "
                               f"{int((counts > 1).sum())} repeated)")
        if on.all() and node.size == n:                       # every node once: the full field
            order = np.argsort(node)
            return self._full, (None if np.array_equal(order, np.arange(n)) else order)
        try:
            return make_layout(self.roi.mesh, node, xyz, self.locator), None
        except ObservationError as exc:
            raise MessageError(str(exc)) from None

    def _nodes(self, cols, xyz) -> np.ndarray:
        """The ROI node of every point (-1: off-node), checked against its position."""
        pts = self.roi.mesh.points
        n = len(pts)
        if "node" in cols:
            node = cols["node"].copy()
            node[np.isin(node, OFF_NODE)] = -1
            bad = np.flatnonzero((node < -1) | (node >= n))
            if bad.size:
                i = int(bad[0])
                raise MessageError(f"unknown node {node[i]} at point {i}: the ROI has nodes 0..{n - 1} "
                                   f"(-1 or {OFF_NODE[1]}: located by x, y, z)")
            named = np.flatnonzero(node >= 0)
            off = np.linalg.norm(xyz[named] - pts[node[named]], axis=1)
            if off.size and off.max() > self.tol:
                j = int(off.argmax())
                i = int(named[j])
                raise MessageError(f"point {i} names node {node[i]} at {pts[node[i]].tolist()} m but lies at "
                                   f"{xyz[i].tolist()} m ({off[j]:.3g} m > tolerance {self.tol} m)")
        else:
            node = np.full(len(xyz), -1, np.int64)
        free = np.flatnonzero(node < 0)
        if free.size:
            dist, near = self.tree.query(_bounded(xyz[free], self.tree, free, self.tol))
            snap = dist <= self.tol
            node[free[snap]] = near[snap]
        return node


def _bounded(points, tree, index, tol: float) -> np.ndarray:
    """``points``, or MessageError for the first one outside the ROI's bounding box or not finite (the k-d
    tree answers a coordinate of 1e154 or more with an index past the end)."""
    pad = max(tol, 1e-9 * max(float(np.max(tree.maxes - tree.mins)), 1.0))
    try:
        check_in_box(points, tree.mins, tree.maxes, pad, index)
    except OutsideMeshError as exc:
        raise MessageError(f"observed {exc}") from None
    return points


def observation_from_cloud(msg, roi, tree, frame_id: str, tol: float, cache: LayoutCache | None = None):
    """Validated :class:`Observation` from an observation cloud (module docstring); MessageError naming the
    problem.  ``tree`` (a k-d tree of the ROI nodes, or a :class:`Locator`) serves clouds of nodes only when
    no ``cache`` is given; off-node points need the cache's locator (a temporary one is built)."""
    check_frame(msg, frame_id)
    q = int(msg.width) * int(msg.height)
    if q > MAX_POINTS:
        raise MessageError(f"observation has {q} points; at most {MAX_POINTS} are accepted")
    required = dict.fromkeys(XYZ + U_NAMES, FLOAT)
    cols = cloud_to_arrays(msg, required, {"node": INT, "manipulated": INT, "sigma": FLOAT})
    d = roi.dim
    xyz = vectors(cols, XYZ, d, "position")
    u = vectors(cols, U_NAMES, d, "displacement")
    if cache is None:
        loc = tree if isinstance(tree, Locator) else None
        cache = LayoutCache(roi, tol, loc, size=1, tree=None if loc is not None else tree)
    layout, order = cache.get(cols, np.ascontiguousarray(xyz))
    flags = cols.get("manipulated", np.zeros(len(xyz), np.int64))
    if np.any((flags != 0) & (flags != 1)):
        raise MessageError(f"field 'manipulated' must be 0 or 1, got {sorted(set(flags.tolist()) - {0, 1})[:5]}")
    sigma = cols.get("sigma")
    extra = cloud_to_arrays(msg, {}, FORCE_FIELDS, check_finite=False)      # NaN off the probe
    if order is not None:
        u, flags, sigma = u[order], flags[order], (None if sigma is None else sigma[order])
        extra = {k: v[order] for k, v in extra.items()}
    probe = np.flatnonzero(flags == 1)
    off = probe[layout.node[probe] < 0]                  # never in a full field (all node points)
    if off.size:
        i = int(off[0])
        raise MessageError(f"point {i} is flagged manipulated but is not a ROI node (none within {tol} m): the "
                           "probe's displacement must be given at its node(s)")
    force, sigma_f = probe_force(extra, probe, d)
    try:
        return check_observation(roi, u, layout.node[probe], layout, sigma, force, sigma_f)
    except ObservationError as exc:
        raise MessageError(str(exc)) from exc


def observation_to_cloud(header, points, u, manipulated, layout: Layout | None = None, sigma=None, force=None,
                         sigma_f=None) -> object:
    """Observation cloud.  ``layout`` None (or full): every ROI node at rest (``points``, n x d) with its
    displacement ``u`` (n, d), ``node`` 0..n-1, point_step 53; otherwise the layout's points with ``u``
    (k, d), ``node`` of node points and 4294967295 for off-node ones.  ``manipulated`` ROI nodes are flagged;
    ``sigma`` (k,) m, when given, is sent as a float64 field ``sigma``; the probe ``force`` (p, d) N, rows in
    the order of ``manipulated``, as float64 fields ``fx fy fz`` (NaN at the other points), and with it
    ``sigma_f`` (N) as a float64 field of that value at the manipulated points (NaN elsewhere)."""
    if layout is None or layout.full:
        X, node = pad3(points), np.arange(len(points))
    else:
        X = pad3(layout.points)
        node = np.where(layout.node >= 0, layout.node, OFF_NODE[1])
    U = pad3(u)
    if len(U) != len(X):
        raise ValueError(f"{len(U)} displacements for {len(X)} observed points")
    flags = np.isin(node, np.asarray(manipulated, np.int64)).astype(np.uint8)
    fields = {"x": X[:, 0], "y": X[:, 1], "z": X[:, 2], "ux": U[:, 0], "uy": U[:, 1], "uz": U[:, 2],
              "node": node, "manipulated": flags}
    if sigma is not None:
        fields["sigma"] = np.asarray(sigma, float)
    if force is not None:
        fields.update(force_columns(node, manipulated, force, sigma_f))
    return create_cloud(header, fields, dtypes={"node": np.uint32})

