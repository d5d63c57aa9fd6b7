"""Sub-models: the part of a mesh made of selected cells, with node maps to and from the full mesh."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mesh import Mesh


@dataclass
class SubModel:
    """A sub-mesh with ``node_map[i]`` = full-mesh node of sub-node i and ``cell_map`` likewise.

    ``full_to_sub[j]`` is the sub-node of full node j, or -1 where node j is not in the sub-model.
    """

    mesh: Mesh
    node_map: np.ndarray
    cell_map: np.ndarray
    full_to_sub: np.ndarray

    def to_sub(self, full_nodes) -> np.ndarray:
        """Sub-model indices of full-mesh nodes; raises ValueError for a node outside the sub-model."""
        full_nodes = np.asarray(full_nodes, dtype=np.int64)
        sub = self.full_to_sub[full_nodes]
        if np.any(sub < 0):
            raise ValueError(f"full-mesh node(s) {full_nodes[sub < 0][:10].tolist()} are not in the sub-model")
        return sub

    def interface_nodes(self, full: Mesh) -> np.ndarray:
        """Sub-nodes shared with full-mesh cells outside the sub-model (the interface)."""
        outside = np.ones(len(full.cells), bool)
        outside[self.cell_map] = False
        ext_nodes = np.unique(full.cells[outside])
        sub = self.full_to_sub[ext_nodes]
        return np.sort(sub[sub >= 0])


def extract_submodel(mesh: Mesh, cell_mask) -> SubModel:
    """The sub-model made of the cells where ``cell_mask`` is true (or of the given cell indices).

    Node sets are restricted to the sub-model's nodes and renumbered.
    """
    cell_mask = np.asarray(cell_mask)
    m = len(mesh.cells)
    if cell_mask.dtype == bool and cell_mask.shape != (m,):
        raise ValueError(f"cell mask must have shape ({m},) (one entry per cell), got {cell_mask.shape}")
    cells_idx = np.flatnonzero(cell_mask) if cell_mask.dtype == bool else np.unique(cell_mask.astype(np.int64))
    if cells_idx.size and (cells_idx[0] < 0 or cells_idx[-1] >= m):
        bad = cells_idx[0] if cells_idx[0] < 0 else cells_idx[-1]
        raise ValueError(f"cell indices must lie in [0, {m}), got {bad}")
    if cells_idx.size == 0:
        raise ValueError("sub-model selection contains no cells")
    cells = mesh.cells[cells_idx]
    node_map = np.unique(cells)
    full_to_sub = np.full(mesh.n_nodes, -1, dtype=np.int64)
    full_to_sub[node_map] = np.arange(node_map.size)
    sets = {}
    for name, nodes in mesh.node_sets.items():
        s = full_to_sub[nodes]
        sets[name] = s[s >= 0]
    sub = Mesh(mesh.points[node_map], full_to_sub[cells], mesh.labels[cells_idx], sets)
    return SubModel(sub, node_map, cells_idx, full_to_sub)


def cells_in_box(mesh: Mesh, lo, hi, tol: float = 1e-9) -> np.ndarray:
    """Mask of cells whose nodes all lie in the axis-aligned box [lo, hi] (tol relative to the box)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    eps = tol * max(np.max(hi - lo), 1e-300)
    inside = np.all((mesh.points >= lo - eps) & (mesh.points <= hi + eps), axis=1)
    return inside[mesh.cells].all(axis=1)


def cells_in_sphere(mesh: Mesh, center, radius: float) -> np.ndarray:
    """Mask of cells whose nodes all lie within ``radius`` of ``center``."""
    inside = np.linalg.norm(mesh.points - np.asarray(center, float), axis=1) <= radius * (1 + 1e-12)
    return inside[mesh.cells].all(axis=1)


def cells_with_labels(mesh: Mesh, labels) -> np.ndarray:
    """Mask of cells whose material label is in ``labels``."""
    return np.isin(mesh.labels, np.asarray(list(labels), dtype=np.int64))


def cells_of_nodes(mesh: Mesh, nodes) -> np.ndarray:
    """Mask of cells whose nodes all belong to ``nodes``."""
    member = np.zeros(mesh.n_nodes, bool)
    member[np.asarray(nodes, dtype=np.int64)] = True
    return member[mesh.cells].all(axis=1)
