"""Point location in a simplex mesh: containing element and barycentric weights, vectorised.

The barycentric weights are the values of the element's linear shape functions at the point, so a
point force ``f`` at ``p`` is the nodal load ``w_k f`` on the element's nodes ``k`` (consistent: it
does the same work as ``f`` on every displacement field the mesh can represent).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


class OutsideMeshError(ValueError):
    """A point that lies in no element of the mesh: ``index`` is its position among the points asked."""

    def __init__(self, message: str, index: int = 0):
        super().__init__(message)
        self.index = index


def check_in_box(points, lo, hi, pad: float, index=None) -> None:
    """OutsideMeshError for the first of ``points`` (q, d) outside the box ``[lo - pad, hi + pad]`` or not
    finite, naming it by its position or by ``index[position]``."""
    with np.errstate(invalid="ignore"):
        inside = np.all((points >= lo - pad) & (points <= hi + pad), axis=1)
    if not inside.all():
        out = np.flatnonzero(~inside)
        i = int(out[0]) if index is None else int(index[out[0]])
        raise OutsideMeshError(f"point {i} at {points[out[0]].tolist()} m lies outside the ROI mesh "
                               f"({out.size} such points)", i)


class Locator:
    """Find, for points (q, d), the element containing each and its barycentric weights (q, d + 1).

    Candidates are the elements with the ``k`` nearest centroids; points that none of them contains
    are checked against every element, so the answer does not depend on ``k``.
    """

    def __init__(self, mesh, k: int = 16):
        X = mesh.points[mesh.cells]                           # (m, d+1, d)
        self.cells = mesh.cells
        self._x0 = X[:, 0, :]
        self._inv = np.linalg.inv(X[:, 1:, :] - X[:, :1, :])  # p - x0 = lam @ J  ->  lam = (p - x0) @ J^-1
        self._tree = cKDTree(X.mean(axis=1))
        self._k = min(k, len(mesh.cells))
        self.nodes = cKDTree(mesh.points)
        self.size = float(np.ptp(mesh.points, axis=0).max())
        self._lo, self._hi = mesh.points.min(axis=0), mesh.points.max(axis=0)

    def weights(self, cells: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Barycentric weights (..., d + 1) of ``points`` in ``cells`` (broadcast together)."""
        lam = np.einsum("...d,...de->...e", points - self._x0[cells], self._inv[cells])
        return np.concatenate([1.0 - lam.sum(axis=-1, keepdims=True), lam], axis=-1)

    def locate(self, points, rel_tol: float = 1e-9):
        """Containing element (q,) and weights (q, d + 1); raises OutsideMeshError for the first outside point."""
        points = np.atleast_2d(np.asarray(points, float))
        self._check_box(points, rel_tol)
        _, cand = self._tree.query(points, k=self._k)
        cand = np.minimum(cand.reshape(len(points), -1), len(self.cells) - 1)  # a missing neighbour is index m
        cell, best = self._best(cand, points)
        miss = np.flatnonzero(best < -rel_tol)
        for i in miss:                                         # rare: a point far from any centroid
            every = np.arange(len(self.cells))[None, :]
            c, b = self._best(every, points[i:i + 1])
            cell[i], best[i] = c[0], b[0]
        outside = np.flatnonzero(best < -rel_tol)
        if outside.size:
            i = int(outside[0])
            raise OutsideMeshError(f"point {i} at {points[i].tolist()} m lies outside the ROI mesh "
                                   f"({outside.size} such points)", i)
        return cell, np.clip(self.weights(cell, points), 0.0, None)

    def _check_box(self, points, rel_tol):
        """OutsideMeshError for the first point outside the mesh's bounding box (or not finite), before the
        k-d tree sees it: the tree answers an infinite distance (|x| >= 1e154) with an index past the end."""
        check_in_box(points, self._lo, self._hi, rel_tol * max(self.size, 1.0))

    def _best(self, cand, points):
        w = self.weights(cand, points[:, None, :])            # (q, k, d+1)
        score = w.min(axis=-1)
        j = score.argmax(axis=1)
        rows = np.arange(len(points))
        return cand[rows, j].copy(), score[rows, j]

    def spread(self, points, vectors, n_nodes: int) -> np.ndarray:
        """Nodal loads (n_nodes, d) equivalent to point loads ``vectors`` (q, d) at ``points``."""
        cell, w = self.locate(points)
        w = w / w.sum(axis=1, keepdims=True)
        out = np.zeros((n_nodes, np.shape(vectors)[1]))
        np.add.at(out, self.cells[cell], w[:, :, None] * np.asarray(vectors, float)[:, None, :])
        return out

    def nearest_vertex(self, points):
        """For each point: the vertex of its containing element nearest to it, and that distance (m).

        Nearest in the Euclidean sense, which is not the vertex of largest weight in a distorted element.
        """
        points = np.atleast_2d(np.asarray(points, float))
        cell, _ = self.locate(points)
        vertices = self.cells[cell]                                     # (q, d + 1)
        dist = np.linalg.norm(self.nodes.data[vertices] - points[:, None, :], axis=2)
        j = dist.argmin(axis=1)
        rows = np.arange(len(points))
        return vertices[rows, j], dist[rows, j]
