"""Cut an ROI model out of a full mesh: the ROI cells, the interface from the topology, the file and parameters.

The ROI is the cells a selection picks (every node in a box, every node in all of some half-spaces ``n . x >= c``,
or a material label in a list; the selections given are intersected).  Its **interface** is the set of ROI nodes
shared with a cell outside the ROI (:meth:`cbc_ros.core.fem.submodel.SubModel.interface_nodes`), exactly as a full
configuration derives it, so a jagged cut through a tetrahedral mesh gets every interface node and no skin node:
no tolerance is involved.  Nodes of the ``fixed`` sets are left out of the interface, as in the full model.

The ROI file (VTU) keeps the full file's coordinates and units and its node numbering is the full configuration's
ROI numbering (the used full nodes in order); cell data ``material`` (int32), point data (uint8 0/1)
``interface`` and every node set of the full mesh with ROI nodes, restricted to the ROI.  The parameter file
configures ``scene.roi_only`` on it; loaded back (:func:`cbc_ros.core.scene.config.roi_from_config`) it gives the
ROI model the full configuration gives, bit for bit.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from cbc_ros.core.fem.mesh_io import mesh_from_meshio, read_file
from cbc_ros.core.fem.node_sets import with_node_sets
from cbc_ros.core.fem.submodel import cells_in_box, cells_with_labels, extract_submodel

log = logging.getLogger(__name__)

INTERFACE = "interface"


def select_cells(mesh, box=None, halfspaces=(), labels=None) -> np.ndarray:
    """Mask of the cells every given selection picks: ``box`` ``[lo.., hi..]`` (every node inside),
    ``halfspaces`` ``[(n.., c), ...]`` (every node with ``n . x >= c`` for each), ``labels`` (material label in)."""
    d = mesh.dim
    mask = np.ones(len(mesh.cells), bool)
    if box is not None:
        box = np.asarray(box, float)
        if box.size != 2 * d:
            raise ValueError(f"--box needs {2 * d} numbers (lo then hi) for a {d}D mesh, got {box.size}")
        mask &= cells_in_box(mesh, box[:d], box[d:])
    for plane in halfspaces:
        plane = np.asarray(plane, float)
        if plane.size != d + 1:
            raise ValueError(f"--halfspace needs {d + 1} numbers (n.. c) for a {d}D mesh, got {plane.tolist()}")
        side = mesh.points @ plane[:d] >= plane[d] - 1e-9 * max(np.ptp(mesh.points, axis=0).max(), 1e-300)
        mask &= side[mesh.cells].all(axis=1)
    if labels is not None:
        mask &= cells_with_labels(mesh, labels)
    return mask


def cut(full_path, out, select: dict, scale: float = 1.0, label_field: str = "", fixed=(), node_sets=(),
        materials=None, params=None, frame_id: str = "roi") -> dict:
    """Write the ROI of the mesh file ``full_path`` that ``select`` (:func:`select_cells` keywords, in m after
    ``scale``) picks to ``out`` and its parameter file to ``params`` (default: ``out`` with ``.yaml``); returns a
    report.  ``fixed``: node sets held (of the file or of ``node_sets``, selector specs as ``scene.node_sets``);
    ``materials``: ``{label: (E, nu)}``, every ROI label (None: placeholders 1e4 Pa, 0.49)."""
    source = read_file(full_path)
    mesh = mesh_from_meshio(source, full_path, scale, label_field or None, warn_unused=False)
    mesh = with_node_sets(mesh, list(node_sets), source)
    missing = [n for n in fixed if n not in mesh.node_sets]
    if missing:
        raise ValueError(f"--fixed {missing} are not node sets of {full_path} (have {sorted(mesh.node_sets)})")
    if INTERFACE in mesh.node_sets:
        raise ValueError(f"{full_path} has a node set {INTERFACE!r}: the ROI file's interface would overwrite it")
    mask = select_cells(mesh, **select)
    if not mask.any():
        raise ValueError(f"the selection {select} picks no cell of {full_path}")
    sub = extract_submodel(mesh, mask)
    held = [n for n in fixed if sub.mesh.node_sets[n].size]
    held_nodes = np.unique(np.concatenate([sub.mesh.node_sets[n] for n in held] + [np.empty(0, np.int64)]))
    interface = np.setdiff1d(sub.interface_nodes(mesh), held_nodes)
    if interface.size == 0:
        raise ValueError(f"the ROI has no interface node (no cell outside it shares a node with it, or only fixed "
                         f"ones): the selection {select} takes the whole body")
    _write_mesh(out, source.points[sub.node_map], sub, interface)
    labels = sorted(np.unique(sub.mesh.labels).tolist())
    lacking = sorted(set(labels) - set(materials or labels))
    if lacking:
        raise ValueError(f"ROI label(s) {lacking} have no --material (given: {sorted(materials)})")
    params = Path(params) if params else Path(out).with_suffix(".yaml")
    _write_params(params, Path(out), scale, labels, materials, held, frame_id, full_path)
    left = sorted(set(fixed) - set(held))
    if left:
        log.warning("fixed set(s) %s have no ROI node and are left out of fixed_sets", left)
    return {"nodes": sub.mesh.n_nodes, "cells": int(mask.sum()), "interface": int(interface.size),
            "fixed": int(held_nodes.size), "labels": labels, "out": str(out), "params": str(params)}


def _write_mesh(path, points, sub, interface) -> None:
    import meshio
    n = sub.mesh.n_nodes
    sets = {name: nodes for name, nodes in sorted(sub.mesh.node_sets.items()) if nodes.size}
    sets[INTERFACE] = interface
    flags = {}
    for name, nodes in sets.items():
        flag = np.zeros(n, np.uint8)
        flag[nodes] = 1
        flags[name] = flag
    kind = "tetra" if sub.mesh.dim == 3 else "triangle"
    meshio.Mesh(points, [(kind, sub.mesh.cells)], point_data=flags,
                cell_data={"material": [sub.mesh.labels.astype(np.int32)]}).write(path)


def _floats(values) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


def _write_params(path: Path, mesh_file: Path, scale, labels, materials, fixed, frame_id, full_path) -> None:
    note = "   # placeholders: set the moduli" if materials is None else ""
    materials = materials or {k: (1e4, 0.49) for k in labels}
    E, nu = [materials[k][0] for k in labels], [materials[k][1] for k in labels]
    lines = [f"# The ROI cut out of {full_path} by `python -m cbc_ros.roi cut`: the ROI model alone",
             "# (scene.roi_only), for compliance_estimator and deformation_server; the interface is the file's",
             "# point data 'interface' (the ROI nodes shared with cells outside the ROI).",
             "/**:", "  ros__parameters:", f"    frame_id: {frame_id}", "    scene:",
             f"      mesh_file: {mesh_file.resolve()}", f"      mesh_scale: {float(scale)!r}",
             "      label_field: material", f"      material_labels: {list(map(int, labels))}",
             f"      youngs_modulus: {_floats(E)}{note}", f"      poisson_ratio: {_floats(nu)}",
             "      roi_only: true", f"      fixed_sets: {list(fixed)}".replace("'", ""),
             f"      interface_sets: [{INTERFACE}]", ""]
    path.write_text("\n".join(lines))
