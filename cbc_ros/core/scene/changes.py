"""The same ROI on a changed body: the exterior made stiffer or softer, or held by extra nodes (a retractor,
a second instrument, a fixation).  Each returns a new :class:`~cbc_ros.core.scene.model.Scene` on the same
mesh and ROI cells, so the ROI's nodes, cells and own stiffness stay as they were; what changes is the
exterior, and so the compliance the ROI feels (the ground truth of the tracking experiment, and what the
phantom scanner serves after a change).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..fem.materials import Material
from .model import Scene


def exterior_cells(scene: Scene) -> np.ndarray:
    """Boolean mask of the full model's cells outside the ROI."""
    mask = np.ones(len(scene.full.cells), bool)
    mask[scene.sub.cell_map] = False
    return mask


def scaled_exterior(scene: Scene, factor: float) -> Scene:
    """``scene`` with every exterior cell's Young's modulus times ``factor`` (those cells get new labels,
    ``label + offset`` above every label in use); ValueError naming the factor unless finite and > 0."""
    if not np.isfinite(factor) or factor <= 0:
        raise ValueError(f"exterior stiffness factor must be finite and > 0, got {factor!r}")
    if factor == 1.0:
        return scene
    full, ext = scene.full, exterior_cells(scene)
    offset = int(max(scene.materials)) + 1
    labels = full.labels.copy()
    labels[ext] += offset
    materials = dict(scene.materials)
    for k in np.unique(full.labels[ext]):
        m = scene.materials[int(k)]
        materials[int(k) + offset] = Material(m.E * factor, m.nu)
    return Scene(dataclasses.replace(full, labels=labels), materials, scene.fixed, scene.roi_cells, scene.plane,
                 scene.thickness, scene.up)


def held_exterior(scene: Scene, nodes) -> Scene:
    """``scene`` with the full-model ``nodes`` held at zero as well; ValueError naming the nodes that are
    ROI nodes (holding those would change the ROI model itself) or out of range."""
    nodes = np.unique(np.asarray(nodes, np.int64).ravel())
    if nodes.size and (nodes[0] < 0 or nodes[-1] >= scene.full.n_nodes):
        raise ValueError(f"held node(s) {nodes[(nodes < 0) | (nodes >= scene.full.n_nodes)][:10].tolist()} "
                         f"outside [0, {scene.full.n_nodes})")
    inside = nodes[scene.sub.full_to_sub[nodes] >= 0]
    if inside.size:
        raise ValueError(f"held node(s) {inside[:10].tolist()} are ROI nodes; hold exterior nodes only")
    return Scene(scene.full, scene.materials, np.union1d(scene.fixed, nodes), scene.roi_cells, scene.plane,
                 scene.thickness, scene.up)
