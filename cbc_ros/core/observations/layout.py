"""Observations as trackers deliver them: any subset of the ROI, at nodes or anywhere inside the mesh.

An observation holds k observed points (a :class:`Layout`) with their displacements, the manipulated
nodes with theirs (where the probe acts, known exactly; always nodes) and optionally a standard
deviation ``sigma`` (m) per point.  A point is either a ROI node or a rest position inside the ROI mesh;
the model's displacement there is the linear interpolation of its element's nodal displacements (the
barycentric rule of the force queries), so every layout is a sparse matrix ``W`` (k x n) with
``u_points = W u_nodes``: a node point is a row with a single 1.  Today's full field, every node once in
order, is :func:`full_layout`.

The output-error estimators fit ``sum_k sum_i w_i |(W u_k(C))_i - y_ki|^2`` with ``w_i = 1 / sigma_i^2``
(1 without sigma), over the *informative* points: those whose weights do not lie on manipulated or fixed
nodes only (the model knows their displacement whatever the compliance).  Observations that share a
probe set, a layout and the weights enter only through ``G = sum g g^T``, ``H = sum y g^T`` (observed
rows) and ``yy = sum y^T w y``: :class:`~cbc_ros.core.observations.stats.ObservationStats` streams these,
grouped.  Weights are absolute
(a point with sigma = 1 mm weighs 10^6 x a point with sigma = 1 m and 10^6 x a point without sigma), so a
stream should give sigma always or never.

A force/torque sensor on the probe adds ``force`` (p, d) N: the force the probe applies to the tissue at each
manipulated node (the nodal reaction of the body at the prescribed DOFs, so ``force . g > 0`` for a pushing
probe), with an optional ``sigma_f`` (N, per component); it pins the exterior's soft modes that
displacements see poorly (:mod:`cbc_ros.core.cbc.probe_force`).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..fem.locate import Locator, OutsideMeshError
from ..fem.mesh import Mesh, signed_volumes
from ..scene.model import RoiModel
from ..scene.surface import interface_faces
from .plausible import check_displacement, check_probe_force, check_sigma


class ObservationError(ValueError):
    """An observation that cannot be used; the estimate is left unchanged."""


class Layout:
    """Where an observation's ``k`` points are: ``node`` (k,) ROI node of each point (-1: off-node),
    ``points`` (k, d) rest positions (m), ``W`` (k, n) interpolation weights; ``key`` is equal for equal
    layouts, ``full`` says every ROI node is observed once, in order."""

    def __init__(self, node: np.ndarray, points: np.ndarray, W: sp.csr_matrix):
        self.node, self.points, self.W = node, points, W.tocsr()
        self.k = len(node)
        n = W.shape[1]
        self.full = self.k == n and bool(np.array_equal(node, np.arange(n)))
        h = hashlib.sha1(np.asarray(W.shape, np.int64).tobytes())
        for a in (self.W.indptr.astype(np.int64), self.W.indices.astype(np.int64), self.W.data):
            h.update(np.ascontiguousarray(a).tobytes())
        self.key = h.digest()

    def __repr__(self) -> str:
        return f"Layout({self.k} points, {int(np.sum(self.node < 0))} off-node, full={self.full})"


def full_layout(mesh: Mesh) -> Layout:
    """Every ROI node once, in order: the layout of a full-field observation."""
    n = mesh.n_nodes
    return Layout(np.arange(n), mesh.points, sp.identity(n, format="csr"))


def make_layout(mesh: Mesh, node=None, points=None, locator: Locator | None = None) -> Layout:
    """The layout of k points: ``node`` (k,) ROI node indices, -1 for a point located in the mesh from
    ``points`` (k, d) rest positions (m); ``node`` None: every point is located.  Raises
    :class:`ObservationError` naming the point (unknown or repeated node, point outside the mesh)."""
    n, d = mesh.n_nodes, mesh.dim
    if node is None and points is None:
        raise ObservationError("an observation layout needs node indices or rest positions")
    pts = None if points is None else np.asarray(points, float)
    k = len(pts) if node is None else len(np.ravel(node))
    if pts is not None and pts.shape != (k, d):
        raise ObservationError(f"observed positions must have shape ({k}, {d}), got {pts.shape}")
    nd = np.full(k, -1, np.int64) if node is None else np.ravel(np.asarray(node))
    if nd.size and nd.dtype.kind not in "iu":
        raise ObservationError(f"observed nodes must be integers, got dtype {nd.dtype}")
    nd = nd.astype(np.int64)
    bad = np.flatnonzero((nd < -1) | (nd >= n))
    if bad.size:
        raise ObservationError(f"observed point {bad[0]} names node {nd[bad[0]]}: the ROI has nodes 0..{n - 1} "
                               f"(-1: located by position)")
    on = nd >= 0
    vals, counts = np.unique(nd[on], return_counts=True)
    if np.any(counts > 1):
        raise ObservationError(f"observed node {vals[counts > 1][0]} repeats ({int((counts > 1).sum())} repeated)")
    off = np.flatnonzero(~on)
    rows = [np.flatnonzero(on)]
    cols, data = [nd[on]], [np.ones(int(on.sum()))]
    xyz = np.empty((k, d))
    xyz[on] = mesh.points[nd[on]]
    if off.size:
        if pts is None:
            raise ObservationError(f"observed point {off[0]} has no node and no position")
        p = pts[off]
        bad = np.flatnonzero(~np.isfinite(p).all(axis=1))
        if bad.size:
            raise ObservationError(f"observed point {off[bad[0]]} has a non-finite position {p[bad[0]].tolist()}")
        try:
            cell, w = (locator or Locator(mesh)).locate(p)
        except OutsideMeshError as exc:
            raise ObservationError(f"observed point {off[exc.index]} lies outside the ROI mesh: {exc}") from None
        rows.append(np.repeat(off, d + 1))
        cols.append(mesh.cells[cell].ravel())
        data.append((w / w.sum(axis=1, keepdims=True)).ravel())
        xyz[off] = p
    W = sp.csr_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))), shape=(k, n))
    W.eliminate_zeros()
    return Layout(nd, xyz, W)


def surface_nodes(roi: RoiModel) -> np.ndarray:
    """ROI nodes that a camera can see: every node of a boundary facet of the ROI that is not an interface
    facet (the free skin and the ROI's other non-interface faces), sorted."""
    faces = roi.mesh.boundary_facets()
    inner = interface_faces(roi)[0]
    key = lambda f: np.sort(f, axis=1)                        # noqa: E731
    both = np.concatenate([key(faces), key(inner)])
    _, inv, cnt = np.unique(both, axis=0, return_inverse=True, return_counts=True)
    visible = cnt[inv.ravel()[:len(faces)]] == 1
    return np.unique(faces[visible])


def random_markers(mesh: Mesh, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` rest positions (count, d) strictly inside cells of ``mesh``: cells drawn with probability
    proportional to their volume, barycentric coordinates uniform on the simplex and at least 1 % each
    (so no marker lies on a node, an edge or a face)."""
    count = int(count)
    if count < 1:
        raise ValueError(f"markers must be a positive count, got {count}")
    P = mesh.points[mesh.cells]
    vol = np.abs(signed_volumes(mesh.points, mesh.cells))
    cell = rng.choice(len(mesh.cells), size=count, p=vol / vol.sum())
    d1 = mesh.dim + 1
    lam = rng.dirichlet(np.ones(d1), size=count)
    lam = 0.01 + (1 - 0.01 * d1) * lam
    return np.einsum("ck,ckd->cd", lam, P[cell])


def tracker_layout(roi: RoiModel, observe: str, probes, markers: int = 30, rng=None) -> Layout:
    """What a tracker sees, with the ROI ``probes`` as node points (the probe's displacement is known at its
    node): ``observe`` 'nodes' (the full field), 'surface' (:func:`surface_nodes`) or 'markers' (``markers``
    points from :func:`random_markers` with generator ``rng``, after the probes).  ValueError for a ROI
    without a visible surface or an unknown ``observe``."""
    probes = np.unique(np.asarray(probes, np.int64))
    if observe == "nodes":
        return full_layout(roi.mesh)
    if observe == "surface":
        visible = surface_nodes(roi)
        if visible.size == 0:
            raise ValueError("the ROI has no boundary node off the interface")
        return make_layout(roi.mesh, np.union1d(visible, probes))
    if observe != "markers":
        raise ValueError(f"observe must be 'nodes', 'surface' or 'markers', got {observe!r}")
    points = random_markers(roi.mesh, markers, rng if rng is not None else np.random.default_rng())
    node = np.r_[probes, np.full(len(points), -1, np.int64)]
    return make_layout(roi.mesh, node, np.r_[roi.mesh.points[probes], points])


@dataclass
class Observation:
    """A validated observation: displacements ``u`` (k, d) m at the points of ``layout``, the manipulated
    ROI nodes (sorted) and their displacements ``g`` (p, d), per-point ``sigma`` (k,) m or None, the measured
    probe ``force`` (p, d) N in the order of ``manipulated`` (the force the probe applies to the tissue) or
    None, and its ``sigma_f`` (N per component) or None."""

    u: np.ndarray
    manipulated: np.ndarray
    layout: Layout
    g: np.ndarray
    sigma: np.ndarray | None = None
    force: np.ndarray | None = None
    sigma_f: float | None = None

    @property
    def field(self) -> np.ndarray | None:
        """The nodal field (n, d) when every node was observed in order, else None."""
        return self.u if self.layout.full else None


def check_observation(roi: RoiModel, u, manipulated=(), layout: Layout | None = None, sigma=None, force=None,
                      sigma_f=None) -> Observation:
    """Validate and normalise an observation; raises :class:`ObservationError` naming the problem.

    layout None: ``u`` (n, d) holds every ROI node.  Otherwise ``u`` (layout.k, d) holds the layout's points,
    and every manipulated node must be one of its node points (that row is the probe's displacement).
    ``force`` (p, d) N: the probe force at each manipulated node, rows in the order ``manipulated`` is given
    in (the Observation keeps them in its sorted order); ``sigma_f`` (N) only with a force.
    """
    n, d = roi.mesh.n_nodes, roi.dim
    if layout is None:
        layout = full_layout(roi.mesh)
    elif layout.W.shape[1] != n:
        raise ObservationError(f"the observation layout is for a mesh of {layout.W.shape[1]} nodes, the ROI has {n}")
    k = layout.k
    u = np.asarray(u, dtype=float)
    if u.shape != (k, d):
        what = "this ROI" if layout.full else "its layout"
        raise ObservationError(f"displacement must have shape ({k}, {d}) for {what}, got {u.shape}")
    check_displacement(roi, u, layout.node, ObservationError)
    m = np.asarray(manipulated).ravel()
    if m.size and (m.dtype.kind not in "iu" or m.min() < 0 or m.max() >= n):
        raise ObservationError(f"manipulated nodes must be integers in [0, {n}), got {m[:10].tolist()}")
    m = m.astype(np.int64)
    uniq, counts = np.unique(m, return_counts=True)
    if uniq.size != m.size:
        raise ObservationError(f"manipulated node(s) {uniq[counts > 1][:10].tolist()} repeat")
    if m.size >= n:
        raise ObservationError("every node is manipulated: nothing constrains the compliance")
    row = np.full(n, -1, np.int64)
    on = layout.node >= 0
    row[layout.node[on]] = np.flatnonzero(on)
    missing = uniq[row[uniq] < 0]
    if missing.size:
        raise ObservationError(f"manipulated node(s) {missing[:10].tolist()} are not node points of the observation: "
                               "the probe's displacement must be given at its nodes")
    if sigma is not None:
        sigma = np.asarray(sigma, float).ravel()
        if sigma.shape != (k,):
            raise ObservationError(f"sigma must have one value per observed point ({k}), got {sigma.size}")
        check_sigma(roi, sigma, ObservationError)
    force, sigma_f = check_probe_force(roi, force, sigma_f, m, ObservationError)
    return Observation(u, uniq, layout, u[row[uniq]], sigma, force, sigma_f)


def missing_nodes(obs: Observation, n: int) -> np.ndarray:
    """ROI nodes whose displacement ``obs`` does not give at a node point."""
    seen = np.zeros(n, bool)
    seen[obs.layout.node[obs.layout.node >= 0]] = True
    return np.flatnonzero(~seen)


def as_observation(roi: RoiModel, u, manipulated=(), layout: Layout | None = None, sigma=None, force=None,
                   sigma_f=None) -> Observation:
    """``u`` itself when it is an :class:`Observation` (of this ROI, its values plausible: an Observation
    built by hand passes the same bounds), else :func:`check_observation`."""
    if isinstance(u, Observation):
        if u.layout.W.shape[1] != roi.mesh.n_nodes:
            raise ObservationError(f"the observation is for a mesh of {u.layout.W.shape[1]} nodes, "
                                   f"the ROI has {roi.mesh.n_nodes}")
        check_displacement(roi, np.asarray(u.u, float), u.layout.node, ObservationError)
        check_displacement(roi, np.asarray(u.g, float), u.manipulated, ObservationError)
        if u.sigma is not None:
            check_sigma(roi, np.asarray(u.sigma, float), ObservationError)
        if u.force is not None or u.sigma_f is not None:
            check_probe_force(roi, u.force, u.sigma_f, np.asarray(u.manipulated, np.int64), ObservationError)
        return u
    return check_observation(roi, u, manipulated, layout, sigma, force, sigma_f)


def informative_rows(roi: RoiModel, obs: Observation) -> np.ndarray:
    """Points of ``obs`` whose interpolation weights reach a node that is neither manipulated nor fixed
    (the others tell nothing about the compliance: the model knows their displacement)."""
    held = np.zeros(roi.mesh.n_nodes, bool)
    held[obs.manipulated] = True
    held[roi.fixed] = True
    return np.flatnonzero(abs(obs.layout.W) @ (~held).astype(float) > 1e-12)


def require_information(roi: RoiModel, obs: Observation, n_unknowns: int, what: str) -> None:
    """Raise :class:`ObservationError` when a probed observation cannot constrain the estimate: none of its
    points is informative (all on the probe or fixed nodes), or it covers part of the ROI and its
    informative points carry fewer values than the ``n_unknowns`` that ``what`` fits.  A full field always
    constrains (the paper's setting: each interface node's springs are determined by the fields around it,
    over the observations)."""
    if obs.manipulated.size == 0:
        return
    d = roi.dim
    r = informative_rows(roi, obs).size
    if r == 0:
        raise ObservationError(f"all {obs.layout.k} observed points lie on the probe or on fixed nodes: "
                               "they say nothing about the compliance")
    if not obs.layout.full and r * d < n_unknowns:
        raise ObservationError(f"the observation has {r} informative points ({r * d} values), fewer than the "
                               f"{n_unknowns} unknowns of {what}: observe more points")
