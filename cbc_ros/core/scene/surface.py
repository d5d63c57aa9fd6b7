"""The ROI's interface surface, and a coarse version of it for ROIs with many interface nodes.

A padding (:mod:`cbc_ros.core.cbc.padding`) is extruded from a surface: the ROI's own interface faces while the ROI is
coarse, a coarser surface once its interface has more than ``max_nodes`` nodes.  The coarse surface
comes from vertex clustering (Rossignac and Borrel) in the ROI's frame: fine nodes fall into the cells
of a grid of spacing ``s`` (fixed and moving nodes apart), each cluster becomes one coarse node at the
area-weighted centroid of its fine nodes, and each fine face whose nodes fall into ``d`` different
clusters becomes a coarse face.  ``s`` grows until at most ``max_nodes`` moving clusters remain.

The coarse padding's compliance ``C_c`` acts on the coarse nodes' displacements, which the restriction
``P`` (coarse DOFs x ROI DOFs) takes from the fine ones as area-weighted cluster means: ``C = P^T C_c P``.
Rigid motions are restricted exactly (the mean of a linear field is its value at the centroid), and a
cluster of one node is that node: below ``max_nodes`` nothing changes.  Fine detail of the interface
displacement within a cluster is resisted by the ROI's own elements only, which is why the spacing is
kept near the scale on which the exterior's compliance varies (module :mod:`cbc_ros.core.cbc.padding`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .frame import roi_frame
from .model import RoiModel

MAX_NODES = 300            # moving interface nodes before the padding is built on a coarse surface


@dataclass
class Surface:
    """Faces ``faces`` (f, d) over ``points`` (p, d), unit outward ``normals``, ``sizes`` (areas); ``held``
    (p,) marks the points that stay at zero (the ROI's fixed nodes); ``frame`` the ROI frame."""

    points: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    sizes: np.ndarray
    held: np.ndarray
    frame: np.ndarray


def _face_geometry(points, faces, inside):
    """Unit normals pointing away from ``inside`` points (f, d) and sizes of ``faces``."""
    p = points
    if faces.shape[1] == 2:
        t = p[faces[:, 1]] - p[faces[:, 0]]
        n = np.stack([t[:, 1], -t[:, 0]], axis=1)
    else:
        n = 0.5 * np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])
    n[np.einsum("ij,ij->i", n, p[faces[:, 0]] - inside) < 0] *= -1
    size = np.linalg.norm(n, axis=1)
    return n / np.where(size > 0, size, 1.0)[:, None], size


def interface_faces(roi: RoiModel):
    """Boundary facets of the ROI where the rest of the body attaches: every node an interface or fixed
    node, at least one an interface node, and not a piece of free skin.  A facet is free skin when it
    shares an edge (a node in 2D) with a facet that has a free surface node and faces the same way
    (normals within 45 degrees): at a corner of a cut, the skin facet whose nodes all lie on the cut's
    edges.  Returns ``(faces (f, d), normals (f, d) unit outward, sizes (f,))``."""
    faces, opposite = roi.mesh.boundary_facets(opposite=True)
    p = roi.mesh.points
    normals, sizes = _face_geometry(p, faces, p[opposite])
    attached = np.isin(faces, np.union1d(roi.interface, roi.fixed)).all(axis=1)
    candidate = attached & np.isin(faces, roi.interface).any(axis=1)
    skin = _skin_neighbours(faces, normals, candidate, ~attached)
    keep = candidate & ~skin
    return faces[keep], normals[keep], sizes[keep]


def _skin_neighbours(faces, normals, candidate, skin) -> np.ndarray:
    """Candidates that share a (d-1)-node sub-facet with a skin facet of a similar direction."""
    d = faces.shape[1]
    subs = [np.delete(faces, j, axis=1) for j in range(d)] if d > 2 else [faces[:, :1], faces[:, 1:]]
    keys = np.sort(np.concatenate(subs), axis=1)
    owner = np.tile(np.arange(len(faces)), len(subs))
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    inv_s, own_s = inv[order], owner[order]
    out = np.zeros(len(faces), bool)
    # pairs of facets sharing a sub-facet (a boundary edge is shared by exactly two boundary facets)
    same = np.flatnonzero(inv_s[1:] == inv_s[:-1])
    a, b = own_s[same], own_s[same + 1]
    close = np.einsum("ij,ij->i", normals[a], normals[b]) > np.cos(np.pi / 4)
    for x, y in ((a, b), (b, a)):
        hit = close & candidate[x] & skin[y]
        out[x[hit]] = True
    return out


def interface_surface(roi: RoiModel):
    """The ROI's interface as a :class:`Surface` over ROI-local points, with the ROI node of every point:
    ``(surface, nodes)``, built once per ROI object (the padding basis, its thickness scale, the compliance
    clouds' parser and the baselines all read it).  Raises ValueError when the ROI has no interface faces."""
    cached = roi.__dict__.get("_interface_surface")
    if cached is None:
        cached = roi.__dict__["_interface_surface"] = _interface_surface(roi)
    return cached


def _interface_surface(roi: RoiModel):
    faces, normals, sizes = interface_faces(roi)
    if faces.size == 0:
        raise ValueError("the ROI has no interface faces (boundary facets whose nodes are interface or fixed "
                         "nodes, at least one interface): a padding cannot be attached")
    nodes = np.unique(faces)
    local = np.full(roi.mesh.n_nodes, -1)
    local[nodes] = np.arange(nodes.size)
    boundary, opposite = roi.mesh.boundary_facets(opposite=True)
    p = roi.mesh.points
    frame = roi_frame(normals, sizes, roi.up, _face_geometry(p, boundary, p[opposite]))
    surf = Surface(roi.mesh.points[nodes], local[faces], normals, sizes, np.isin(nodes, roi.fixed), frame)
    return surf, nodes


def nodal_areas(surf: Surface) -> np.ndarray:
    """Each point's share of the faces around it (a third of each triangle, half of each edge)."""
    share = np.zeros(len(surf.points))
    for k in range(surf.faces.shape[1]):
        np.add.at(share, surf.faces[:, k], surf.sizes / surf.faces.shape[1])
    return share


def coarsen(surf: Surface, max_nodes: int = MAX_NODES):
    """A coarse surface with at most ``max_nodes`` moving points, and ``cluster`` (p,): the coarse point of
    every fine point (-1 where its cluster lies on no coarse face).  Returns ``(surf, None)`` unchanged when
    the surface already has at most ``max_nodes`` moving points."""
    moving = int(np.sum(~surf.held))
    if moving <= max_nodes:
        return surf, None
    d = surf.points.shape[1]
    area = nodal_areas(surf)
    x = surf.points @ surf.frame
    spacing = (area[~surf.held].sum() / max_nodes) ** (1.0 / (d - 1))
    while True:
        cell = np.floor((x - x.min(axis=0)) / spacing).astype(np.int64)
        key = np.column_stack([cell, surf.held.astype(np.int64)])
        _, cluster = np.unique(key, axis=0, return_inverse=True)
        cluster = cluster.ravel()
        if np.unique(cluster[~surf.held]).size <= max_nodes:
            break
        spacing *= 1.1
    return _clustered(surf, cluster, area)


def _clustered(surf: Surface, cluster: np.ndarray, area: np.ndarray):
    d = surf.points.shape[1]
    k = cluster.max() + 1
    weight = np.bincount(cluster, area, k)
    centroid = np.stack([np.bincount(cluster, area * surf.points[:, a], k) for a in range(d)], 1) / weight[:, None]
    held = np.bincount(cluster, surf.held, k) > 0
    cf = cluster[surf.faces]
    distinct = np.all(np.sort(cf, axis=1)[:, 1:] != np.sort(cf, axis=1)[:, :-1], axis=1)
    cf, fine_n = cf[distinct], surf.normals[distinct] * surf.sizes[distinct, None]
    key = np.sort(cf, axis=1)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    direction = np.zeros((first.size, d))
    np.add.at(direction, inv.ravel(), fine_n)
    cf = cf[first]
    normals, sizes = _face_geometry(centroid, cf, centroid[cf[:, 0]] - direction)
    ok = sizes > 1e-9 * np.sqrt(weight.max())
    cf, normals, sizes = cf[ok], normals[ok], sizes[ok]
    used = np.unique(cf)
    renum = np.full(k, -1)
    renum[used] = np.arange(used.size)
    coarse = Surface(centroid[used], renum[cf], normals, sizes, held[used], surf.frame)
    return coarse, renum[cluster]


def restriction(rows: np.ndarray, area: np.ndarray, cols: np.ndarray, d: int, shape) -> sp.csr_matrix:
    """``P`` (coarse DOFs x ROI DOFs): coarse moving point ``rows[i]`` (-1: none) takes ``area[i] / sum
    area`` of the displacement of fine point i (ROI node ``cols[i]``)."""
    keep = rows >= 0
    r, c, a = rows[keep], cols[keep], area[keep]
    total = np.bincount(r, a, shape[0] // d)
    w = a / total[r]
    R = (r[:, None] * d + np.arange(d)).ravel()
    C = (c[:, None] * d + np.arange(d)).ravel()
    return sp.csr_matrix((np.repeat(w, d), (R, C)), shape=shape)
