"""A coupled compliance model class: condensed virtual paddings, one per held face group.

Node-wise springs cannot carry load from one interface node to another, and with the few independent
observations a probe gives (one node: d fields) no fit can make them transfer to another probe site
(docs/results.md, "Choosing an estimator").  This module builds a small dictionary of coupled, symmetric PSD
interface stiffnesses ``C_k`` (N/m per Pa of modulus) that an estimator combines with non-negative
weights (moduli, Pa): ``C = sum_k w_k C_k`` (:mod:`.padding_fit`).

Each ``C_k`` is the exact static condensation onto the interface of a *virtual padding*: a layer of
linear elements extruded outward from the ROI's interface faces along smoothed vertex normals, of
thickness ``H`` and unit Young's modulus (Poisson's ratio of the ROI), whose far face is held on one
group of faces (faces grouped by the sign and axis of their outward normal in the ROI's own frame,
:mod:`cbc_ros.core.scene.frame`: ``-z`` faces away from the scene's ``up``) and free elsewhere, or held
everywhere (group ``all``), or held on one group in a single displacement component tangential to it
(*shear-held*, ``-x:z``: the far face of the ``-x`` faces keeps its z displacement at zero and slides freely
in x and y).  A padding held below and free at the sides carries a side's vertical load down to its base,
as surrounding tissue does; a shear-held side carries vertical load
through shear without resisting the side's lateral bulging, which a fully held far face would (on the 3D
phantom the shear-held variants took the deep needle's error from 13.2 % to 1.7 %, docs/results.md "Choosing an
estimator").  The weights say how stiff each such path is.  The padding never enters the ROI solve: only
its condensed ``C`` does.

One sparse factorisation per thickness condenses the padding onto interface + far-face DOFs, a second
condensation eliminates every far DOF, and each variant's ``C_k`` adds the energy of holding its far DOFs
(:func:`_held_variants`).  An ROI with more than :data:`~cbc_ros.core.scene.surface.MAX_NODES` moving interface
nodes gets its padding on a coarse surface, and ``C = P^T (sum_k w_k C_k) P`` through the restriction P
(:mod:`cbc_ros.core.scene.surface`): the basis' memory and the fit's dense algebra stay bounded whatever the ROI's size.
"""
from __future__ import annotations

import logging
import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ..fem.assembly import stiffness
from ..fem.materials import Material
from ..fem.mesh import Mesh, MeshError, orient_cells
from ..linalg.solve import node_dofs
from ..scene.frame import AXES, face_groups, frame_extent
from ..scene.model import RoiModel
from ..scene.surface import MAX_NODES, Surface, coarsen, interface_surface, nodal_areas, restriction
from .condensation import schur_complement
from .padding_basis import PaddingBasis

log = logging.getLogger(__name__)

THICKNESSES = (0.5, 1.0)           # default padding thicknesses, fractions of the ROI's median extent
_CACHED_BASES = 4                  # padding bases kept per ROI object by cached_basis
LAYER_TIE = 1e-9                   # thickness / spacing within this above an integer: that many layers


def label_key(label) -> str:
    """The name of a basis label ``(thickness_m, group)``, as in ``meta['weights_Pa']`` of an estimate."""
    return f"{label[0]:.4g} m {label[1]}"


def median_extent(roi: RoiModel, frame: np.ndarray | None = None) -> float:
    """The length the padding thicknesses are fractions of: the median of the sides of the ROI's bounding
    box in its frame (:func:`~cbc_ros.core.scene.surface.interface_surface`; default: that frame)."""
    if frame is None:
        frame = interface_surface(roi)[0].frame
    return float(np.median(frame_extent(roi.mesh.points, frame)))


def vertex_normals(faces, normals, sizes, n_points: int, smoothing: int = 2) -> np.ndarray:
    """Size-weighted unit normals at every point (zero off the faces), smoothed ``smoothing`` times by
    averaging over the faces around each vertex (straightens the normals of a ragged, voxel-like cut)."""
    face_n = normals
    for _ in range(smoothing + 1):
        acc = np.zeros((n_points, normals.shape[1]))
        for k in range(faces.shape[1]):
            np.add.at(acc, faces[:, k], face_n * sizes[:, None])
        length = np.linalg.norm(acc, axis=1, keepdims=True)
        vn = np.divide(acc, length, out=np.zeros_like(acc), where=length > 0)
        face_n = vn[faces].mean(axis=1)
    return vn


def _prisms(faces_local, m: int, layers: int, d: int) -> np.ndarray:
    """Simplices filling the extruded layers (vertex v of layer l is ``l m + v``).  Each prism is split by
    the sorted-vertex rule, so neighbouring prisms share their quadrilateral faces' diagonals."""
    f = np.sort(faces_local, axis=1)
    out = []
    for layer in range(layers):
        lo = f + layer * m
        hi = lo + m
        if d == 2:
            a, b = lo.T
            out += [np.stack([a, b, hi[:, 1]], 1), np.stack([a, hi[:, 0], hi[:, 1]], 1)]
        else:
            a, b, c = lo.T
            a2, b2, c2 = hi.T
            out += [np.stack([a, b, c, c2], 1), np.stack([a, b, b2, c2], 1), np.stack([a, a2, b2, c2], 1)]
    return np.concatenate(out)


def padding_layer(surf: Surface, thickness: float):
    """The padding extruded from ``surf``: ``(Mesh, layers)``; layer 0 is the surface's points.  ``layers``
    is ``ceil(thickness / spacing)`` (at least 2; spacing: the median face size), where a ratio within
    ``LAYER_TIE`` above an integer counts as that integer: the rounding of a rotated scene's face sizes
    (3.0000000000000004 for 3) must not add a layer."""
    d = surf.points.shape[1]
    vn = vertex_normals(surf.faces, surf.normals, surf.sizes, len(surf.points))
    flat = np.flatnonzero(~np.any(vn, axis=1))
    if flat.size:
        raise ValueError(f"padding: the interface faces around interface point {flat[0]} point in opposite "
                         f"directions (no outward normal; {flat.size} such points): the interface is too thin "
                         "there to extrude a padding")
    spacing = float(np.median(surf.sizes if d == 2 else np.sqrt(2.0 * surf.sizes)))
    layers = max(2, int(np.ceil(thickness / spacing - LAYER_TIE)))    # a tie is not a layer more
    offsets = np.linspace(0.0, thickness, layers + 1)
    points = np.concatenate([surf.points + s * vn for s in offsets])
    cells = orient_cells(points, _prisms(surf.faces, len(surf.points), layers, d))
    return Mesh(points, cells, np.ones(len(cells), np.int64), {}), layers


def _poisson(roi: RoiModel) -> float:
    """Poisson's ratio of the padding: the median over the ROI's elements."""
    labels, counts = np.unique(roi.mesh.labels, return_counts=True)
    return float(np.median(np.repeat([roi.materials[int(k)].nu for k in labels], counts)))


def cached_basis(roi: RoiModel, thicknesses=THICKNESSES, max_nodes: int = MAX_NODES) -> PaddingBasis:
    """:func:`padding_basis` of ``roi``, built once per ROI object, thicknesses and ``max_nodes`` (kept on
    the ROI)."""
    cache = roi.__dict__.setdefault("_padding_bases", {})
    key = tuple(float(t) for t in thicknesses) + ((int(max_nodes),) if max_nodes != MAX_NODES else ())
    if key not in cache:
        while len(cache) >= _CACHED_BASES:            # oldest first out: a stream of other thickness sets
            cache.pop(next(iter(cache)))              # cannot grow the ROI's memory without bound
        cache[key] = padding_basis(roi, tuple(float(t) for t in thicknesses), max_nodes=max_nodes)
    return cache[key]


def padding_basis(roi: RoiModel, thicknesses=THICKNESSES, groups=None, max_nodes: int = MAX_NODES) -> PaddingBasis:
    """The dictionary of condensed paddings of ``roi``: for each thickness (fraction of the ROI's median
    extent in its frame) one matrix per face group held (``groups``: default every group present), one
    held everywhere (``all``), when the ROI has fixed nodes on its interface faces one whose far face is
    free (``free``: held only where it continues the ROI's fixed boundary), and one per group and
    tangential frame axis held in that component only (:func:`shear_groups`: 12 in 3D with six groups, 4
    in 2D).  Padding nodes extruded from the ROI's fixed nodes are held in every layer, so the padding
    continues the ROI's held boundary (a column standing on a fixed base gets side paddings that stand on
    it too).  With more than ``max_nodes`` moving interface nodes the padding is built on a coarse
    surface (:func:`~cbc_ros.core.scene.surface.coarsen`).  Raises ValueError when the ROI has no interface faces."""
    fine, nodes = interface_surface(roi)
    surf, cluster = coarsen(fine, max_nodes)
    d, frame = roi.dim, fine.frame
    extent = median_extent(roi, frame)
    labels_f = face_groups(surf.normals, frame)
    present = sorted(set(labels_f.tolist())) if groups is None else list(groups)
    material = {1: Material(1.0, _poisson(roi))}
    moving = np.flatnonzero(~surf.held)                              # layer-0 points that are not held
    m, k = len(surf.points), moving.size
    position = np.full(m, -1)
    position[moving] = np.arange(k)
    held_on = {g: np.isin(moving, surf.faces[labels_f == g]) for g in present}
    variants = present + ["all"] + (["free"] if k < m else []) + shear_groups(present, d)
    upper = np.triu_indices(k * d)                                   # PaddingBasis.packed's layout
    mats, labels = [], []
    for frac in thicknesses:
        H = float(frac) * extent
        mesh, layers = padding_layer(surf, H)
        try:
            K = sp.csr_matrix(stiffness(mesh, material, roi.plane, roi.thickness))
        except MeshError as exc:
            raise ValueError(f"padding of thickness {H:.4g} m: {exc} (the interface is too ragged for "
                             "this thickness; try smaller thicknesses)") from exc
        inner = (np.arange(1, layers)[:, None] * m + moving).ravel()
        far = layers * m + moving
        S = schur_complement(K, node_dofs(np.concatenate([moving, far]), d), node_dofs(inner, d))
        S = _far_in_frame(0.5 * (S + S.T), k * d, frame)
        for g, C in zip(variants, _held_variants(S, k * d, [_held_far(g, held_on, k, d) for g in variants])):
            mats.append(C[upper])
            labels.append((H, g))
        log.info("padding %.4g m: %d layers, %d elements, %d basis matrices on %d interface points", H, layers,
                 len(mesh.cells), len(variants), k)
    fine_moving = np.flatnonzero(~fine.held)
    P = None
    if cluster is not None:
        c = cluster[fine_moving]
        rows = np.where(c >= 0, position[np.maximum(c, 0)], -1)
        P = restriction(rows, nodal_areas(fine)[fine_moving], nodes[fine_moving], d, (k * d, roi.mesh.n_dofs))
    return PaddingBasis(nodes[fine_moving], np.stack(mats), labels, k * d, P)


def _far_in_frame(S: np.ndarray, n0: int, frame: np.ndarray) -> np.ndarray:
    """S with its far-face DOFs (after the first ``n0``) expressed in the frame's axes (``F^T u`` per node),
    so that holding a frame component is holding a DOF.  The identity frame leaves S unchanged."""
    if np.array_equal(frame, np.eye(len(frame))):
        return S
    d = len(frame)
    S = S.copy()
    S[:, n0:] = (S[:, n0:].reshape(len(S), -1, d) @ frame).reshape(len(S), -1)
    S[n0:, :] = np.einsum("ba,nbj->naj", frame, S[n0:, :].reshape(-1, d, len(S))).reshape(-1, len(S))
    return S


def shear_groups(present, d: int) -> list:
    """Labels ``'<group>:<axis>'`` of the shear-held variants: the far face of ``group`` held in the one
    displacement component ``axis`` tangential to it, free in the others (``'-x:z'``: the far face of the
    ``-x`` faces slides freely in x and y but does not move in z)."""
    return [f"{g}:{AXES[b]}" for g in present for b in range(d) if AXES[b] != g[1]]


def _held_far(g: str, held_on: dict, n_moving: int, d: int) -> np.ndarray:
    """Far-face DOFs (positions among the moving far nodes' DOFs) held by variant ``g``."""
    held = np.zeros((n_moving, d), bool)
    if g == "all":
        held[:] = True
    elif ":" in g:
        group, axis = g.split(":")
        held[held_on[group], AXES.index(axis)] = True
    elif g != "free":
        held[held_on[g]] = True
    return np.flatnonzero(held.ravel())


def _held_variants(S: np.ndarray, n_keep: int, helds):
    """The interface block of S for each set of held far DOFs (the other far DOFs condensed out), from one
    condensation of every far DOF: with ``Y = S_FF^-1`` and ``X = Y S_FI``, holding the far DOFs h adds
    the constraint's energy, ``C_h = C_free + X_h^T (Y_hh)^-1 X_h`` (``C_free = S_II - S_IF X``): one
    factorisation of the far block, then a small one of |h| per variant."""
    I = np.arange(n_keep)
    F = np.arange(n_keep, len(S))
    S_II = S[np.ix_(I, I)]
    factor = sla.cho_factor(S[np.ix_(F, F)])
    Y = sla.cho_solve(factor, np.eye(F.size))
    X = Y @ S[np.ix_(F, I)]
    C_free = S_II - S[np.ix_(I, F)] @ X
    for h in helds:
        if h.size == F.size:
            C = S_II.copy()                          # everything held: nothing condensed (no cancellation)
        elif h.size == 0:
            C = C_free.copy()
        else:
            Xh = X[h]
            C = C_free + Xh.T @ sla.cho_solve(sla.cho_factor(Y[np.ix_(h, h)]), Xh)
        yield 0.5 * (C + C.T)
