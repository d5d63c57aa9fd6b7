"""2D numerical phantom of the paper (section III-A): 140 x 160 mm, linear triangles, meshed with gmsh.

Frame, in mm: x across (0..140), y up (0..160); the bottom y = 0 is fixed in the full model and the
top y = 160 is palpated.  The ROI is the conforming 60 x 80 mm rectangle x in [40, 100], y in
[80, 160] (top centre).  Cell data ``material`` (all 1) and ``roi`` (0/1); point data ``bottom``,
``top`` (uint8 0/1).  Points are written with z = 0.
"""
from __future__ import annotations

import numpy as np

from meshgen_common import (check_basic, extract_simplices, init_gmsh, interface_nodes, oriented,
                            snap, stack_blocks, triangle_quality)

EXTENT = (140.0, 160.0)
ROI_BOX = ((40.0, 80.0), (100.0, 160.0))
ROI_SIZE, OUTER_SIZE = 8.2, 7.9     # mm; give about the paper's 479 nodes, 111 of them in the ROI


def _size_field(gmsh) -> None:
    """Element size ``ROI_SIZE`` inside the ROI rectangle, ``OUTER_SIZE`` elsewhere."""
    field = gmsh.model.mesh.field
    box = field.add("Box")
    for key, value in (("VIn", ROI_SIZE), ("VOut", OUTER_SIZE), ("XMin", ROI_BOX[0][0]),
                       ("YMin", ROI_BOX[0][1]), ("XMax", ROI_BOX[1][0]), ("YMax", ROI_BOX[1][1])):
        field.setNumber(box, key, value)
    field.setAsBackgroundMesh(box)
    for key in ("Mesh.MeshSizeExtendFromBoundary", "Mesh.MeshSizeFromPoints"):
        gmsh.option.setNumber(key, 0)


def build():
    """Mesh the phantom; returns (points (n, 3) mm with z = 0, triangles, roi 0/1)."""
    gmsh = init_gmsh("phantom2d")
    try:
        occ = gmsh.model.occ
        body = occ.addRectangle(0, 0, 0, *EXTENT)
        roi = occ.addRectangle(*ROI_BOX[0], 0, *np.subtract(ROI_BOX[1], ROI_BOX[0]))
        _, pieces = occ.fragment([(2, body)], [(2, roi)])
        occ.synchronize()
        roi_tags = {t for _, t in pieces[1]}
        _size_field(gmsh)
        gmsh.model.mesh.generate(2)
        points, blocks = extract_simplices(gmsh, 2)
    finally:
        gmsh.finalize()
    cells, flag = stack_blocks(blocks)
    roi = flag(roi_tags)
    planes = [(a, v) for a in range(2) for v in (0.0, EXTENT[a], ROI_BOX[0][a], ROI_BOX[1][a])] + [(2, 0.0)]
    points = snap(points, planes)
    return points, oriented(points, cells), roi


def check(points, cells, roi) -> dict:
    """Raise RuntimeError on a defect; return figures for the report."""
    check_basic(points, cells, "phantom2d")
    if np.any(points[:, 2] != 0.0):
        raise RuntimeError("phantom points must have z = 0")
    in_roi = roi == 1
    lo, hi = np.asarray(ROI_BOX[0]), np.asarray(ROI_BOX[1])
    xy = points[:, :2]
    if ((xy[np.unique(cells[in_roi])] < lo) | (xy[np.unique(cells[in_roi])] > hi)).any():
        raise RuntimeError("an ROI triangle has a node outside the ROI rectangle")
    out = xy[np.unique(cells[~in_roi])]
    if ((out > lo) & (out < hi)).all(axis=1).any():
        raise RuntimeError("a non-ROI triangle has a node strictly inside the ROI rectangle")
    angle, ratio = triangle_quality(points, cells)
    return {"nodes": len(points), "triangles": len(cells),
            "roi nodes": len(np.unique(cells[in_roi])), "roi triangles": int(in_roi.sum()),
            "roi interface nodes": len(interface_nodes(cells, in_roi)),
            "bottom nodes": int((points[:, 1] == 0.0).sum()),
            "top nodes": int((points[:, 1] == EXTENT[1]).sum()),
            "min angle (deg)": float(angle.min()), "min radius ratio": float(ratio.min())}


def make(path) -> dict:
    """Build, check and write the phantom to ``path`` (.vtu); return the report figures."""
    import meshio

    points, cells, roi = build()
    report = check(points, cells, roi)
    point_data = {"bottom": (points[:, 1] == 0.0).astype(np.uint8),
                  "top": (points[:, 1] == EXTENT[1]).astype(np.uint8)}
    meshio.Mesh(points, [("triangle", cells)], point_data=point_data,
                cell_data={"material": [np.ones(len(cells), np.int32)], "roi": [roi]}).write(path)
    return report
