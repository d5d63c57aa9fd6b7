"""Slender test bodies (issue 20): an ROI block on a long thin column, and on a thin soft stalk, meshed with gmsh.

Why they exist: the exterior of these bodies has soft global modes (the column or the stalk bends and
twists), so a palpation at the ROI top moves the ROI almost rigidly, and its fields pin a body's force
response far less than on the compact phantoms (NOTES item 11).

Each body is a union of axis-aligned boxes (``BODIES``), fragmented so that the mesh conforms to every box
face, meshed with linear tetrahedra at a size per box.  Frame, in mm: z up, the body's foot at z = 0
(fixed), the ROI block on top (palpated on its top face).  Cell data ``material`` (int32, the box's label)
and ``roi`` (0/1: the ROI box); point data ``bottom`` (z = 0) and ``top`` (the top face), uint8 0/1.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from meshgen_common import (check_basic, extract_simplices, init_gmsh, interface_nodes, oriented, snap,
                            stack_blocks, tet_quality)


@dataclass(frozen=True)
class Part:
    """An axis-aligned box of the body (mm), its material label and element size (mm)."""

    lo: tuple
    hi: tuple
    material: int
    size: float
    roi: bool = False


#: name -> parts (one of them the ROI).  slender: 40 x 40 x 300 mm column, the top 60 mm the ROI, one
#: material; stalk: a 60 mm cube (material 1) on a 20 x 20 x 100 mm stalk (material 2) centred below it.
BODIES = {
    "slender": (Part((0.0, 0.0, 0.0), (40.0, 40.0, 240.0), 1, 8.0),
                Part((0.0, 0.0, 240.0), (40.0, 40.0, 300.0), 1, 8.0, roi=True)),
    "stalk": (Part((20.0, 20.0, 0.0), (40.0, 40.0, 100.0), 2, 5.0),
              Part((0.0, 0.0, 100.0), (60.0, 60.0, 160.0), 1, 10.0, roi=True)),
}


def roi_box(name: str):
    """(lo, hi) of the ROI part of body ``name``, mm."""
    part = next(p for p in BODIES[name] if p.roi)
    return np.asarray(part.lo), np.asarray(part.hi)


def _size_fields(gmsh, parts) -> None:
    """Element size ``part.size`` in each part's box (the smaller one on shared faces)."""
    field = gmsh.model.mesh.field
    boxes = []
    for part in parts:
        box = field.add("Box")
        values = {"VIn": part.size, "VOut": max(p.size for p in parts)}
        values.update({f"{c}Min": v for c, v in zip("XYZ", part.lo)})
        values.update({f"{c}Max": v for c, v in zip("XYZ", part.hi)})
        for key, value in values.items():
            field.setNumber(box, key, value)
        boxes.append(box)
    low = field.add("Min")
    field.setNumbers(low, "FieldsList", boxes)
    field.setAsBackgroundMesh(low)
    for key in ("Mesh.MeshSizeExtendFromBoundary", "Mesh.MeshSizeFromPoints", "Mesh.MeshSizeFromCurvature"):
        gmsh.option.setNumber(key, 0)


def build(name: str):
    """Mesh body ``name``; returns (points mm, tets with positive volume, material, roi)."""
    parts = BODIES[name]
    gmsh = init_gmsh(name)
    try:
        occ = gmsh.model.occ
        tags = [occ.addBox(*p.lo, *np.subtract(p.hi, p.lo)) for p in parts]
        _, pieces = occ.fragment([(3, tags[0])], [(3, t) for t in tags[1:]])
        occ.synchronize()
        owner = {t: k for k, piece in enumerate(pieces) for _, t in piece}
        _size_fields(gmsh, parts)
        gmsh.model.mesh.generate(3)
        points, blocks = extract_simplices(gmsh, 3)
    finally:
        gmsh.finalize()
    cells, pick = stack_blocks(blocks)
    material = sum(pick({t for t, k in owner.items() if k == i}, p.material) for i, p in enumerate(parts))
    roi = sum(pick({t for t, k in owner.items() if k == i}) for i, p in enumerate(parts) if p.roi)
    planes = {(a, v) for p in parts for a in range(3) for v in (p.lo[a], p.hi[a])}
    points = snap(points, sorted(planes))
    return points, oriented(points, cells), material.astype(np.int32), roi.astype(np.int32)


def node_sets(points: np.ndarray) -> dict:
    """``bottom`` (z = 0, the fixed foot) and ``top`` (the highest face), uint8 0/1."""
    z = points[:, 2]
    return {"bottom": (z == 0.0).astype(np.uint8), "top": (z == z.max()).astype(np.uint8)}


def _inside(points, part, strict=False):
    lo, hi = np.asarray(part.lo), np.asarray(part.hi)
    if strict:
        return ((points > lo + 1e-6) & (points < hi - 1e-6)).all(axis=1)
    return ((points >= lo - 1e-6) & (points <= hi + 1e-6)).all(axis=1)


def check(name, points, cells, material, roi) -> dict:
    """Raise RuntimeError on a defect; return figures for the report."""
    check_basic(points, cells, name)
    parts = BODIES[name]
    centroids = points[cells].mean(axis=1)
    for part in parts:
        own = _inside(centroids, part)
        if not (material[own] == part.material).all() or not (_inside(points, part)[cells[own]]).all():
            raise RuntimeError(f"{name}: the cells of part {part} do not conform to its box and label")
        if part.roi and not np.array_equal(own, roi == 1):
            raise RuntimeError(f"{name}: the ROI cells are not the cells of the ROI box")
    if _inside(points, next(p for p in parts if p.roi), strict=True)[cells[roi == 0]].any():
        raise RuntimeError(f"{name}: a non-ROI cell has a node strictly inside the ROI box")
    sets = node_sets(points)
    foot = points[sets["bottom"] == 1]
    if np.linalg.matrix_rank(foot[1:] - foot[0], tol=1.0) < 2:
        raise RuntimeError(f"{name}: the bottom nodes cannot hold the body")
    in_roi = roi == 1
    dihedral, ratio = tet_quality(points, cells)
    return {"nodes": len(points), "tets": len(cells), "roi nodes": len(np.unique(cells[in_roi])),
            "roi tets": int(in_roi.sum()), "roi interface nodes": len(interface_nodes(cells, in_roi)),
            **{f"material {m} tets": int((material == m).sum()) for m in sorted({p.material for p in parts})},
            "bottom nodes": int(sets["bottom"].sum()), "top nodes": int(sets["top"].sum()),
            "min dihedral (deg)": float(dihedral.min()), "min radius ratio": float(ratio.min()),
            "mean radius ratio": float(ratio.mean())}


def make(name: str, path) -> dict:
    """Build, check and write body ``name`` to ``path`` (.vtu); return the report figures."""
    import meshio

    points, cells, material, roi = build(name)
    report = check(name, points, cells, material, roi)
    meshio.Mesh(points, [("tetra", cells)], point_data=node_sets(points),
                cell_data={"material": [material], "roi": [roi]}).write(path)
    return report
