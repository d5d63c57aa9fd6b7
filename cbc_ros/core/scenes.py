"""Scenes from configuration, conventional boundary conditions, palpation and needle loads.

A scene configuration is a flat dictionary (the ROS nodes fill it from their ``scene.*`` parameters):

``mesh_file``       meshio file (empty: a structured box from ``box_lengths`` / ``box_divisions``)
``mesh_scale``      file units -> metres (1e-3 for mm)
``material_labels``, ``youngs_modulus`` (Pa), ``poisson_ratio``: one material per cell label
``fixed_sets``      names of node sets held at zero displacement in the full model
``roi_field``       integer cell-data field, nonzero = ROI cell; or else
``roi_box``         ``[lo_0, .., lo_d-1, hi_0, .., hi_d-1]`` (m): cells with every node in the box
``plane``, ``thickness``: 2D only (plane strain/stress, thickness in m)
"""
from __future__ import annotations

import logging

import numpy as np

from .mesh import MeshError, box_mesh, load_mesh
from .scene import RoiModel, Scene
from .submodel import cells_in_box

log = logging.getLogger(__name__)

#: Conventional ROI boundary conditions (NOTES item 9) understood by :func:`conventional_boundary`.
CONVENTIONAL = ("only_bone", "bottom", "all_fix", "all")

DEFAULTS = {"mesh_file": "", "mesh_scale": 1.0, "box_lengths": [0.14, 0.14, 0.16],
            "box_divisions": [14, 14, 16], "material_labels": [1], "youngs_modulus": [1e4],
            "poisson_ratio": [0.49], "fixed_sets": ["min2"], "roi_field": "",
            "roi_box": [0.04, 0.04, 0.08, 0.10, 0.10, 0.16], "plane": "strain", "thickness": 1.0}


def scene_from_config(config: dict) -> Scene:
    """Build the :class:`Scene` a configuration describes; raises ValueError naming the bad key."""
    cfg = dict(DEFAULTS, **config)
    unknown = sorted(set(config) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"unknown scene key(s) {unknown}; known: {sorted(DEFAULTS)}")
    mesh = _mesh(cfg)
    materials = _materials(cfg)
    fixed = _fixed_nodes(mesh, cfg["fixed_sets"])
    roi = _roi_cells(mesh, cfg)
    scene = Scene(mesh, materials, fixed, roi, cfg["plane"], float(cfg["thickness"]))
    log.info("scene: %d nodes, %d cells; ROI %d nodes (%d interface)", mesh.n_nodes, len(mesh.cells),
             scene.roi.mesh.n_nodes, scene.roi.interface.size)
    return scene


def _mesh(cfg):
    if cfg["mesh_file"]:
        return load_mesh(cfg["mesh_file"], scale=float(cfg["mesh_scale"]))
    lengths, div = list(cfg["box_lengths"]), list(cfg["box_divisions"])
    if len(lengths) not in (2, 3) or len(div) != len(lengths):
        raise ValueError(f"box_lengths {lengths} and box_divisions {div} must both have 2 or 3 entries")
    if min(lengths) <= 0 or min(div) < 1:
        raise ValueError(f"box_lengths {lengths} must be > 0 and box_divisions {div} >= 1")
    return box_mesh(lengths, div)


def _materials(cfg):
    labels, E, nu = (list(cfg[k]) for k in ("material_labels", "youngs_modulus", "poisson_ratio"))
    if not labels or not len(labels) == len(E) == len(nu):
        raise ValueError(f"material_labels {labels}, youngs_modulus {E} and poisson_ratio {nu} must be "
                         "non-empty and of equal length")
    return {int(k): (float(e), float(n)) for k, e, n in zip(labels, E, nu)}


def _fixed_nodes(mesh, names):
    missing = [n for n in names if n not in mesh.node_sets]
    if missing:
        raise ValueError(f"fixed_sets {missing} are not node sets of the mesh (have {sorted(mesh.node_sets)})")
    sets = [mesh.node_sets[n] for n in names]
    return np.unique(np.concatenate(sets)) if sets else np.empty(0, np.int64)


def _roi_cells(mesh, cfg):
    if cfg["roi_field"]:
        if not cfg["mesh_file"]:
            raise ValueError("roi_field needs a mesh_file with that cell data")
        flags = load_mesh(cfg["mesh_file"], scale=float(cfg["mesh_scale"]), label_key=cfg["roi_field"]).labels
        mask = flags != 0
    else:
        box = np.asarray(cfg["roi_box"], float)
        if box.size != 2 * mesh.dim:
            raise ValueError(f"roi_box needs {2 * mesh.dim} numbers (lo then hi) for a {mesh.dim}D mesh, "
                             f"got {box.size}")
        mask = cells_in_box(mesh, box[:mesh.dim], box[mesh.dim:])
    if not mask.any():
        raise MeshError("the ROI selection contains no cells")
    return mask


def conventional_boundary(roi: RoiModel, name: str, free_set: str = "skin", rel_tol: float = 1e-6) -> dict:
    """``{'fixed': [...], 'normal': [...]}`` keyword arguments of ``RoiSolver`` for a conventional BC.

    only_bone: nothing beyond the ROI's own fixed nodes; bottom: the ROI's lowest face (minimum of the
    last coordinate) fixed; all_fix: bottom plus zero normal displacement on the side faces of the
    ROI's bounding box; all: every ROI boundary node fixed except those in node set ``free_set``.
    """
    pts = roi.mesh.points
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    tol = rel_tol * float(np.max(hi - lo))
    d = roi.dim
    bottom = np.flatnonzero(pts[:, d - 1] <= lo[d - 1] + tol)
    if name == "only_bone":
        return {"fixed": [], "normal": []}
    if name == "bottom":
        return {"fixed": [bottom], "normal": []}
    if name == "all_fix":
        normal = []
        for a in range(d - 1):
            for side in (lo[a], hi[a]):
                nodes = np.setdiff1d(np.flatnonzero(np.abs(pts[:, a] - side) <= tol), bottom)
                normal.append((nodes, a))
        return {"fixed": [bottom], "normal": normal}
    if name == "all":
        if free_set not in roi.mesh.node_sets:
            raise ValueError(f"boundary 'all' needs node set {free_set!r} (have {sorted(roi.mesh.node_sets)})")
        held = np.setdiff1d(roi.mesh.boundary_nodes(), roi.mesh.node_sets[free_set])
        return {"fixed": [held], "normal": []}
    raise ValueError(f"unknown conventional boundary {name!r}; known: {list(CONVENTIONAL)}")


def palpation_directions(dim: int, grid) -> np.ndarray:
    """Unit palpation directions (NOTES item 6), shape (k, dim), as the experiments use them.

    2D: ``(cos(pi i/M), sin(pi i/M))`` for i = 1..M, M = grid[0].  3D: ``theta_i = pi i/m``,
    ``phi_j = pi j/n`` for i = 1..m, j = 1..n (i-major), direction ``(sin t cos p, sin t sin p, cos t)``.
    """
    grid = [int(g) for g in np.atleast_1d(grid)]
    if len(grid) != dim - 1 or min(grid) < 1:
        raise ValueError(f"palpation grid must be {'[M]' if dim == 2 else '[m, n]'} of positive counts, got {grid}")
    if dim == 2:
        t = np.pi * np.arange(1, grid[0] + 1) / grid[0]
        return np.stack([np.cos(t), np.sin(t)], axis=1)
    t = np.repeat(np.pi * np.arange(1, grid[0] + 1) / grid[0], grid[1])
    p = np.tile(np.pi * np.arange(1, grid[1] + 1) / grid[1], grid[0])
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=1)


def needle_forces(points: np.ndarray, entry, tip, radius: float, total: float) -> np.ndarray:
    """Nodal friction forces (n, d) of a straight needle from ``entry`` to ``tip``.

    Nodes within ``radius`` of the shaft segment get a force along the insertion direction, weighted
    by the inverse of their distance to the shaft (floored at radius / 10), with magnitudes summing to
    ``total`` (N).  Raises ValueError if no node lies within the radius.
    """
    entry, tip = np.asarray(entry, float), np.asarray(tip, float)
    axis = tip - entry
    length = np.linalg.norm(axis)
    if length == 0:
        raise ValueError("needle entry and tip coincide")
    axis /= length
    rel = points - entry
    s = np.clip(rel @ axis, 0.0, length)
    dist = np.linalg.norm(rel - s[:, None] * axis, axis=1)
    near = dist <= radius
    if not near.any():
        raise ValueError(f"no node within {radius} m of the needle shaft")
    w = np.where(near, 1.0 / np.maximum(dist, radius / 10), 0.0)
    return (total * w / w.sum())[:, None] * axis
