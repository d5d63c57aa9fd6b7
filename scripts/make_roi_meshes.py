"""Write the ROI models of the shipped scenes as files of their own, for ROI-only configurations.

Real use has no full model: ``config/*_roi.yaml`` run the compliance estimator and the deformation server
on these files alone.  Each is cut from its full scene by the package's own ``extract_submodel`` (through
``scene_from_config`` of the full configuration), so its node and cell numbering is the full
configuration's ROI numbering and both configurations build the same ROI model, bit for bit.

Per file: cell data ``material`` (int32); point data (uint8 0/1) ``interface`` (the ROI nodes shared with
cells outside the ROI, fixed nodes left out) and every node set of the full mesh that has ROI nodes
(restricted to the ROI).  Units are those of the full mesh file: mm for the gmsh meshes, metres for the
3D phantom, which is built in code in metres (a rescaled copy would not round-trip bit for bit).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from meshgen_common import ROOT

from cbc_ros.core.scene.config import scene_from_config
from cbc_ros.ros.runtime.params import read_params_file, scene_config

#: ROI file -> (full configuration, full mesh file or None for a box built in code).
ROI_FILES = {"pelvis_roi.vtu": ("pelvis.yaml", "pelvis.vtu"),
             "pelvis_fine_roi.vtu": ("pelvis_fine.yaml", "pelvis_fine.vtu"),
             "phantom2d_roi.vtu": ("phantom2d.yaml", "phantom2d.vtu"),
             "phantom3d_roi.vtu": ("phantom3d.yaml", None),
             "slender_roi.vtu": ("slender.yaml", "slender.vtu"),
             "stalk_roi.vtu": ("stalk.yaml", "stalk.vtu")}


def roi_in_file_units(config: str, mesh_file: str | None, mesh_dir: Path):
    """The ROI model of a shipped full configuration, its mesh file (if any) read from ``mesh_dir`` unscaled."""
    cfg = scene_config(read_params_file(ROOT / "config" / config))
    if mesh_file:
        cfg.update(mesh_file=str(mesh_dir / mesh_file), mesh_scale=1.0)
    return scene_from_config(cfg).roi


def write_roi(path: Path, roi) -> dict:
    """Write ``roi`` (points in file units) with its node sets; return counts for the report."""
    import meshio

    mesh = roi.mesh
    sets = {name: nodes for name, nodes in sorted(mesh.node_sets.items()) if nodes.size}
    sets["interface"] = roi.interface
    point_data = {}
    for name, nodes in sets.items():
        flag = np.zeros(mesh.n_nodes, np.uint8)
        flag[nodes] = 1
        point_data[name] = flag
    points = mesh.points if mesh.dim == 3 else np.column_stack([mesh.points, np.zeros(mesh.n_nodes)])
    kind = "tetra" if mesh.dim == 3 else "triangle"
    meshio.Mesh(points, [(kind, mesh.cells)], point_data=point_data,
                cell_data={"material": [mesh.labels.astype(np.int32)]}).write(path)
    return {"nodes": mesh.n_nodes, "cells": len(mesh.cells), **{f"{k} nodes": int(v.size) for k, v in sets.items()}}


def make(out: Path, mesh_dir: Path, names=None) -> dict:
    """Write the ROI files ``names`` (default: every one) into ``out`` from the full meshes in ``mesh_dir``;
    name -> report."""
    return {name: write_roi(out / name, roi_in_file_units(*ROI_FILES[name], mesh_dir))
            for name in (ROI_FILES if names is None else names)}
