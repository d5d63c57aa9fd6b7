"""Scenes: a full model with an ROI inside it, and the ROI model that stands on its own.

ROI node classes (ROI numbering, disjoint, in this priority): ``fixed`` (zero displacement in the full
model), ``interface`` (shared with cells outside the ROI: where compliance acts), ``surface`` (other nodes
on the ROI boundary: free skin) and ``interior``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..fem.assembly import stiffness
from ..fem.materials import as_materials
from ..fem.mesh import Mesh, validate_mesh
from ..fem.submodel import SubModel, extract_submodel
from .frame import unit_up


@dataclass
class RoiModel:
    """An ROI mesh with its materials, its own fixed nodes and the interface node set.

    This is all that real use has: no full model, just the ROI and where it meets the rest of the
    body.  Node indices are ROI node numbers.
    """

    mesh: Mesh
    materials: dict
    fixed: np.ndarray
    interface: np.ndarray
    plane: str = "strain"
    thickness: float = 1.0
    up: object = None                 # the scene's vertical (unit vector; None: the last coordinate axis)

    def __post_init__(self):
        self.materials = as_materials(self.materials)
        validate_mesh(self.mesh, self.materials)
        self.up = unit_up(self.up, self.mesh.dim)
        n = self.mesh.n_nodes
        self.fixed = _node_array(self.fixed, n, "fixed")
        self.interface = np.setdiff1d(_node_array(self.interface, n, "interface"), self.fixed)

    @property
    def dim(self) -> int:
        """Spatial dimension."""
        return self.mesh.dim

    @cached_property
    def K(self):
        """The ROI's own stiffness (its elements only), sparse CSR, N/m."""
        return stiffness(self.mesh, self.materials, self.plane, self.thickness)

    @cached_property
    def classes(self) -> dict:
        """``{'fixed', 'interface', 'surface', 'interior'}`` -> sorted ROI node indices."""
        bnd = self.mesh.boundary_nodes()
        taken = np.union1d(self.fixed, self.interface)
        surface = np.setdiff1d(bnd, taken)
        interior = np.setdiff1d(np.arange(self.mesh.n_nodes), np.union1d(taken, surface))
        return {"fixed": self.fixed, "interface": self.interface, "surface": surface, "interior": interior}


@dataclass
class Scene:
    """A full model (mesh, materials, fixed nodes) and an ROI given by a cell mask.

    ``sub`` maps between full and ROI node numbers; ``roi`` is the ROI model with its interface and
    fixed nodes derived from the full model.
    """

    full: Mesh
    materials: dict
    fixed: np.ndarray
    roi_cells: np.ndarray
    plane: str = "strain"
    thickness: float = 1.0
    up: object = None
    roi: RoiModel = field(init=False)
    sub: SubModel = field(init=False)

    def __post_init__(self):
        self.materials = as_materials(self.materials)
        validate_mesh(self.full, self.materials)
        self.fixed = _node_array(self.fixed, self.full.n_nodes, "fixed")
        self.sub = extract_submodel(self.full, self.roi_cells)
        roi_fixed = self.sub.full_to_sub[self.fixed]
        roi_fixed = roi_fixed[roi_fixed >= 0]
        interface = self.sub.interface_nodes(self.full)
        self.roi = RoiModel(self.sub.mesh, self.materials, roi_fixed, interface, self.plane, self.thickness,
                           self.up)

    @property
    def dim(self) -> int:
        """Spatial dimension."""
        return self.full.dim

    @cached_property
    def K_full(self):
        """Stiffness of the full model, sparse CSR, N/m."""
        return stiffness(self.full, self.materials, self.plane, self.thickness)

    @cached_property
    def exterior(self) -> SubModel:
        """The full model's cells outside the ROI, as a sub-model of the full mesh."""
        mask = np.ones(len(self.full.cells), bool)
        mask[self.sub.cell_map] = False
        return extract_submodel(self.full, mask)


def _node_array(nodes, n: int, name: str) -> np.ndarray:
    nodes = np.unique(np.asarray(nodes, dtype=np.int64).ravel())
    if nodes.size and (nodes[0] < 0 or nodes[-1] >= n):
        bad = nodes[(nodes < 0) | (nodes >= n)]
        raise ValueError(f"{name} node(s) {bad[:10].tolist()} outside [0, {n})")
    return nodes
