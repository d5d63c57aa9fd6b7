"""Scenes from configuration and the conventional ROI boundary conditions.

Palpation directions, observation noise and the needle load are in :mod:`.interactions`.

A scene configuration is a flat dictionary (the ROS nodes fill it from their ``scene.*`` parameters):

``mesh_file``       meshio file (empty: a structured box from ``box_lengths`` / ``box_divisions``)
``mesh_scale``      file units -> metres (1e-3 for mm)
``material_labels``, ``youngs_modulus`` (Pa), ``poisson_ratio``: one material per cell label
``fixed_sets``      names of node sets held at zero displacement in the full model
``roi_field``       integer cell-data field, nonzero = ROI cell; or else
``roi_box``         ``[lo_0, .., lo_d-1, hi_0, .., hi_d-1]`` (m): cells with every node in the box
``plane``, ``thickness``: 2D only (plane strain/stress, thickness in m)
``up``              the scene's vertical, a vector (empty: the last coordinate axis); the ROI's frame
                    (:mod:`.frame`) and the baselines' bottom face follow it
"""
from __future__ import annotations

import logging

import numpy as np

from .mesh import MeshError, box_mesh, load_mesh
from .scene import RoiModel, Scene
from .submodel import cells_in_box
from .surface import interface_surface

log = logging.getLogger(__name__)

#: Conventional ROI boundary conditions (NOTES item 9) understood by :func:`conventional_boundary`.
CONVENTIONAL = ("only_bone", "bottom", "all_fix", "all")

DEFAULTS = {"mesh_file": "", "mesh_scale": 1.0, "box_lengths": [0.14, 0.14, 0.16],
            "box_divisions": [14, 14, 16], "material_labels": [1], "youngs_modulus": [1e4],
            "poisson_ratio": [0.49], "fixed_sets": ["min2"], "roi_field": "",
            "roi_box": [0.04, 0.04, 0.08, 0.10, 0.10, 0.16], "plane": "strain", "thickness": 1.0,
            "up": []}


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
    up = [float(x) for x in cfg["up"]] or None
    scene = Scene(mesh, materials, fixed, roi, cfg["plane"], float(cfg["thickness"]), up)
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


def box_faces(points: np.ndarray, rel_tol: float = 1e-6) -> dict:
    """Node sets on the faces of the bounding box of ``points``: ``min{a}`` / ``max{a}`` per axis a
    (within ``rel_tol`` of the box's largest extent)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    tol = rel_tol * float(np.max(hi - lo))
    faces = {}
    for a in range(points.shape[1]):
        faces[f"min{a}"] = np.flatnonzero(np.abs(points[:, a] - lo[a]) <= tol)
        faces[f"max{a}"] = np.flatnonzero(np.abs(points[:, a] - hi[a]) <= tol)
    return faces


def conventional_boundary(roi: RoiModel, name: str, free_set: str = "skin") -> dict:
    """``{'fixed': [...], 'normal': [...]}`` keyword arguments of ``RoiSolver`` for a conventional BC.

    The one definition of the paper's baselines (NOTES item 9), for the nodes and the experiments, in the
    ROI's own frame (:mod:`.frame`: ``up`` and the interface faces, never the global axes).
    only_bone: nothing beyond the ROI's own fixed nodes; bottom: the nodes of the interface faces that
    face down (group ``-z`` of the frame) fixed; all_fix: bottom plus zero normal displacement (along the
    frame axis) on the nodes of the side interface faces (bottom nodes left out of those); all: every ROI
    boundary node fixed except those in node set ``free_set``.
    """
    if name not in CONVENTIONAL:
        raise ValueError(f"unknown conventional boundary {name!r}; known: {list(CONVENTIONAL)}")
    if name == "only_bone":
        return {"fixed": [], "normal": []}
    if name == "all":
        if free_set not in roi.mesh.node_sets:
            raise ValueError(f"boundary 'all' needs node set {free_set!r} (have {sorted(roi.mesh.node_sets)})")
        held = np.setdiff1d(roi.mesh.boundary_nodes(), roi.mesh.node_sets[free_set])
        return {"fixed": [held], "normal": []}
    from .padding import AXES, face_groups            # the padding's face groups (import: padding needs scenes' Scene)
    surf, nodes = interface_surface(roi)
    groups = face_groups(surf.normals, surf.frame)
    d = roi.dim
    bottom = nodes[np.unique(surf.faces[groups == f"-{AXES[d - 1]}"])]
    if bottom.size == 0:
        raise ValueError(f"boundary {name!r}: the ROI has no interface face facing down (against 'up' "
                         f"{np.round(roi.up, 6).tolist()})")
    if name == "bottom":
        return {"fixed": [bottom], "normal": []}
    normal = []
    for a in range(d - 1):
        for sign in "-+":
            side = np.setdiff1d(nodes[np.unique(surf.faces[groups == f"{sign}{AXES[a]}"])], bottom)
            if side.size:
                normal.append((side, surf.frame[:, a]))
    return {"fixed": [bottom], "normal": normal}
