"""Scenes from configuration and the conventional ROI boundary conditions.

Palpation directions, observation noise and the needle load are in :mod:`.interactions`.

A scene configuration is a flat dictionary (the ROS nodes fill it from their ``scene.*`` parameters):

``mesh_file``       meshio file (empty: a structured box from ``box_lengths`` / ``box_divisions``); nodes no cell
                    uses are dropped with a warning naming them (the later ones renumbered, node sets following)
``mesh_scale``      file units -> metres (1e-3 for mm)
``label_field``     cell data with the material labels (empty: ``gmsh:physical``, else ``material``, else all 1)
``material_labels``, ``youngs_modulus`` (Pa), ``poisson_ratio``: one material per cell label
``node_sets``       node sets defined here ("NAME: KIND ARGS...", :mod:`cbc_ros.core.fem.node_sets`), added
                    to the file's
``fixed_sets``      names of node sets held at zero displacement (in the full model; or in the ROI)
``roi_only``        false: the mesh is a full model and the ROI is selected in it by ``roi_field`` (an
                    integer cell-data field, nonzero = ROI cell) or else ``roi_box`` (``[lo.., hi..]``, m:
                    cells with every node in the box); the interface is where ROI cells meet the others.
                    true: the mesh is the ROI model alone (real use: no full model) and
``interface_sets``  names the node sets where the rest of the body attaches (the interface)
``plane``, ``thickness``: 2D only (plane strain/stress, thickness in m)
``up``              the scene's vertical, a vector (empty: the last coordinate axis); the ROI's frame
                    (:mod:`.frame`) and the baselines' bottom face follow it

:func:`roi_from_config` gives the ROI model of either kind (the compliance estimator and the deformation
server need no more); :func:`scene_from_config` the full model (the phantom scanner's).
"""
from __future__ import annotations

import logging

import numpy as np

from ..fem.mesh import MeshError, box_mesh, drop_unused_nodes
from ..fem.mesh_io import mesh_from_meshio, read_file
from ..fem.node_sets import with_node_sets
from ..fem.submodel import cells_in_box
from .frame import AXES, face_groups
from .model import RoiModel, Scene
from .surface import interface_surface

log = logging.getLogger(__name__)

#: Conventional ROI boundary conditions (NOTES item 9) understood by :func:`conventional_boundary`.
CONVENTIONAL = ("only_bone", "bottom", "all_fix", "all")

DEFAULTS = {"mesh_file": "", "mesh_scale": 1.0, "box_lengths": [0.14, 0.14, 0.16],
            "box_divisions": [14, 14, 16], "label_field": "", "material_labels": [1], "youngs_modulus": [1e4],
            "poisson_ratio": [0.49], "node_sets": [], "fixed_sets": ["min2"], "roi_only": False,
            "interface_sets": [], "roi_field": "", "roi_box": [0.04, 0.04, 0.08, 0.10, 0.10, 0.16],
            "plane": "strain", "thickness": 1.0, "up": []}


def _config(config: dict) -> dict:
    unknown = sorted(set(config) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"unknown scene key(s) {unknown}; known: {sorted(DEFAULTS)}")
    cfg = dict(DEFAULTS, **config)
    # an empty list parameter reaches a node as "not set" (None): rcl has no empty arrays
    return {k: ([] if v is None and isinstance(DEFAULTS[k], list) else v) for k, v in cfg.items()}


def scene_from_config(config: dict) -> Scene:
    """Build the full-model :class:`Scene` a configuration describes; raises ValueError naming the bad key."""
    cfg = _config(config)
    if cfg["roi_only"]:
        raise ValueError("scene.roi_only is true: the mesh is an ROI model alone, and this needs the full model "
                         "(the phantom scanner simulates the whole body); give it the full mesh's configuration")
    if cfg["interface_sets"]:
        raise ValueError(f"scene.interface_sets {cfg['interface_sets']} needs scene.roi_only: in a full model the "
                         "interface is where the ROI cells meet the others")
    mesh, source = _mesh(cfg)
    materials = _materials(cfg)
    fixed = _named_nodes(mesh, cfg["fixed_sets"], "fixed_sets")
    roi = _roi_cells(mesh, source, cfg)
    scene = Scene(mesh, materials, fixed, roi, cfg["plane"], float(cfg["thickness"]), _up(cfg))
    log.info("scene: %d nodes, %d cells; ROI %d nodes (%d interface)", mesh.n_nodes, len(mesh.cells),
             scene.roi.mesh.n_nodes, scene.roi.interface.size)
    return scene


def roi_from_config(config: dict, need_interface: bool = False) -> RoiModel:
    """The ROI model of a configuration: the mesh itself (``roi_only``) or the ROI of the full model.

    need_interface: ValueError when the ROI has no interface node (a compliance has nowhere to act).
    """
    cfg = _config(config)
    if not cfg["roi_only"]:
        roi = scene_from_config(config).roi
    else:
        if cfg["roi_field"]:
            raise ValueError(f"scene.roi_field {cfg['roi_field']!r} selects an ROI in a full model; with "
                             "scene.roi_only the mesh is the ROI (leave roi_field empty)")
        if not cfg["interface_sets"]:
            raise ValueError("scene.roi_only needs scene.interface_sets: the node sets where the rest of the body "
                             "attaches to the ROI (the interface)")
        mesh, _ = _mesh(cfg)
        fixed = _named_nodes(mesh, cfg["fixed_sets"], "fixed_sets")
        interface = _named_nodes(mesh, cfg["interface_sets"], "interface_sets")
        inner = np.setdiff1d(interface, mesh.boundary_nodes())
        if inner.size:
            raise ValueError(f"scene.interface_sets {cfg['interface_sets']} hold {inner.size} node(s) off the mesh "
                             f"boundary (first: node {inner[0]} at {mesh.points[inner[0]].tolist()} m): the "
                             "interface is where the ROI's surface meets the rest of the body")
        roi = RoiModel(mesh, _materials(cfg), fixed, interface, cfg["plane"], float(cfg["thickness"]), _up(cfg))
        log.info("ROI model: %d nodes, %d cells, %d fixed, %d interface", mesh.n_nodes, len(mesh.cells),
                 roi.fixed.size, roi.interface.size)
    if need_interface and roi.interface.size == 0:
        where = (f"interface_sets {cfg['interface_sets']} hold only fixed nodes" if cfg["roi_only"] else
                 "no cell of the full model lies outside the ROI; for an ROI mesh alone set scene.roi_only and "
                 "scene.interface_sets")
        raise ValueError(f"the ROI has no interface node ({where}): a compliance has nowhere to act")
    return roi


def _mesh(cfg):
    """(mesh with the configured node sets, the meshio.Mesh read or None for a box)."""
    if not cfg["mesh_file"]:
        lengths, div = list(cfg["box_lengths"]), list(cfg["box_divisions"])
        if len(lengths) not in (2, 3) or len(div) != len(lengths):
            raise ValueError(f"box_lengths {lengths} and box_divisions {div} must both have 2 or 3 entries")
        if min(lengths) <= 0 or min(div) < 1:
            raise ValueError(f"box_lengths {lengths} must be > 0 and box_divisions {div} >= 1")
        return with_node_sets(box_mesh(lengths, div), cfg["node_sets"], None), None
    path = cfg["mesh_file"]
    source = read_file(path)
    mesh = mesh_from_meshio(source, path, float(cfg["mesh_scale"]), cfg["label_field"] or None, warn_unused=False)
    return _without_unused(with_node_sets(mesh, cfg["node_sets"], source), path), source


def _without_unused(mesh, path):
    """``mesh`` without the nodes no cell uses (no stiffness: a solve would fail as if the model were not held),
    dropped after the node sets are made (the file's selectors count the file's nodes), with a warning."""
    mesh, unused = drop_unused_nodes(mesh)
    if unused.size:
        more = f" and {unused.size - 10} more" if unused.size > 10 else ""
        log.warning("%s: dropped %d unused node(s) (no cell uses them): %s%s; each later node's index goes down "
                    "by the number dropped before it (node sets follow)", path, unused.size, unused[:10].tolist(),
                    more)
    return mesh


def _materials(cfg):
    labels, E, nu = (list(cfg[k]) for k in ("material_labels", "youngs_modulus", "poisson_ratio"))
    if not labels or not len(labels) == len(E) == len(nu):
        raise ValueError(f"material_labels {labels}, youngs_modulus {E} and poisson_ratio {nu} must be "
                         "non-empty and of equal length")
    return {int(k): (float(e), float(n)) for k, e, n in zip(labels, E, nu)}


def _up(cfg):
    return [float(x) for x in cfg["up"]] or None


def _named_nodes(mesh, names, key: str) -> np.ndarray:
    """Union of the node sets ``names``; ValueError naming ``key`` and each set that is missing or empty."""
    missing = [n for n in names if n not in mesh.node_sets]
    if missing:
        raise ValueError(f"{key} {missing} are not node sets of the mesh (have {sorted(mesh.node_sets)})")
    empty = [n for n in names if mesh.node_sets[n].size == 0]
    if empty:
        raise ValueError(f"{key} {empty} are empty node sets of the mesh")
    sets = [mesh.node_sets[n] for n in names]
    return np.unique(np.concatenate(sets)) if sets else np.empty(0, np.int64)


def _roi_cells(mesh, source, cfg):
    if cfg["roi_field"]:
        if source is None:
            raise ValueError("roi_field needs a mesh_file with that cell data")
        flags = mesh_from_meshio(source, cfg["mesh_file"], float(cfg["mesh_scale"]), cfg["roi_field"]).labels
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
