"""Mesh the SYNTHETIC male pelvis (layout in ``pelvis_anatomy``) with gmsh into linear tetrahedra.

The paper's MR-derived model is not public; this one only matches its published figures (extent
131 x 185 x 137 mm, ~3500 nodes, ~16 000 tetrahedra; ROI from the perineal skin to the prostate
with ~345 nodes / ~1197 tetrahedra).  Coordinates in mm (frame: see ``pelvis_anatomy``).

The pelvic bone is a cavity (not meshed); its surface nodes form node set ``bone`` (fixed).  Cell
data ``material``: 1 soft tissue, 2 prostate, 3 bladder; ``roi``: 1 inside ``ROI_BOX``.  Point
data ``bone`` and ``skin`` (z = 0), uint8 0/1.
"""
from __future__ import annotations

import numpy as np

from meshgen_common import (Mesh, check_basic, extract_simplices, init_gmsh, interface_nodes,
                            oriented, snap, stack_blocks, tet_quality)
from pelvis_anatomy import (BLADDER, EXTENT, NEEDLE, PROSTATE, ROI_BOX, bone_distance,
                            bone_primitives, check_layout)

MESH_SIZE = 11.0            # mm; gives about the paper's node and element counts
FINE_MESH_SIZE = 6.8         # mm; meshes/pelvis_fine.vtu: about 3x the nodes (node count ~ size^-2.4 here)
ELEMENTS_PER_2PI = 6        # curvature refinement (bone) at MESH_SIZE; scaled with 1 / mesh size
MIN_CURVE = 1.0             # mm; shorter CAD curves mean a near-tangent contact in the layout
SOFT, PROSTATE_ID, BLADDER_ID = 1, 2, 3


def _add_ellipsoid(occ, centre, semi, tilt_deg=0.0, pole=(0.0, 0.0, 1.0)) -> int:
    """Unit sphere with its seam poles turned to ``pole``, scaled to ``semi``, tilted about +x."""
    tag = occ.addSphere(*centre, 1.0)
    pole = np.asarray(pole, float) / np.linalg.norm(pole)
    axis = np.cross((0.0, 0.0, 1.0), pole)
    if np.linalg.norm(axis) > 1e-12:
        occ.rotate([(3, tag)], *centre, *axis, np.arccos(np.clip(pole[2], -1.0, 1.0)))
    occ.dilate([(3, tag)], *centre, *semi)
    if tilt_deg:
        occ.rotate([(3, tag)], *centre, 1.0, 0.0, 0.0, np.radians(tilt_deg))
    return tag


def _add_torus(occ, centre, axis, big, small) -> int:
    """Torus about ``axis`` with its meridian seam on top (+z side), away from other solids."""
    tag = occ.addTorus(0.0, 0.0, 0.0, big, small)
    e3 = np.asarray(axis, float) / np.linalg.norm(axis)
    e1 = np.array([0.0, 0.0, 1.0]) - e3[2] * e3
    e1 /= np.linalg.norm(e1)
    frame = np.column_stack([e1, np.cross(e3, e1), e3])
    occ.affineTransform([(3, tag)], np.hstack([frame, np.reshape(centre, (3, 1))]).ravel().tolist())
    return tag


def _add_bone(occ):
    tags = []
    for kind, centre, *args in bone_primitives():
        if kind == "torus":
            tags.append(_add_torus(occ, centre, *args))
        else:
            tags.append(_add_ellipsoid(occ, centre, *args))
    fused, _ = occ.fuse([(3, tags[0])], [(3, t) for t in tags[1:]])
    return fused


def _build_geometry(gmsh):
    """Box minus bone, fragmented with prostate, bladder and the ROI box; returns volume tag roles."""
    occ = gmsh.model.occ
    body = occ.addBox(0, 0, 0, *EXTENT)
    bone = _add_bone(occ)
    box = occ.addBox(*ROI_BOX[0], *np.subtract(ROI_BOX[1], ROI_BOX[0]))
    roi, _ = occ.cut([(3, box)], bone, removeTool=False)
    tissue, _ = occ.cut([(3, body)], bone)
    organs = [(3, _add_ellipsoid(occ, *PROSTATE)), (3, _add_ellipsoid(occ, *BLADDER))]
    _, pieces = occ.fragment(tissue, organs + roi)
    occ.synchronize()
    short = [(t, occ.getMass(1, t)) for _, t in gmsh.model.getEntities(1)]
    short = [(t, round(m, 3)) for t, m in short if 1e-6 < m < MIN_CURVE]
    if short:
        raise RuntimeError(f"CAD has curves shorter than {MIN_CURVE} mm (tag, length): {short}")
    tags = lambda blocks: {t for block in blocks for _, t in block}  # noqa: E731
    return tags(pieces[1:2]), tags(pieces[2:3]), tags(pieces[3:])


def build(mesh_size: float = MESH_SIZE):
    """Mesh the pelvis with largest element size ``mesh_size`` (mm; curvature refinement scaled alike);
    returns (points mm, tets with positive volume, material, roi)."""
    check_layout()
    gmsh = init_gmsh("pelvis")
    try:
        prostate, bladder, roi = _build_geometry(gmsh)
        gmsh.option.setNumber("Mesh.MeshSizeMax", mesh_size)
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", round(ELEMENTS_PER_2PI * MESH_SIZE / mesh_size))
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.model.mesh.generate(3)
        points, blocks = extract_simplices(gmsh, 3)
    finally:
        gmsh.finalize()
    cells, pick = stack_blocks(blocks)
    material = np.maximum(np.maximum(pick(prostate, PROSTATE_ID), pick(bladder, BLADDER_ID)), SOFT)
    planes = [(a, v) for a in range(3) for v in (0.0, EXTENT[a], ROI_BOX[0][a], ROI_BOX[1][a])]
    points = snap(points, planes)
    return points, oriented(points, cells), material.astype(np.int32), pick(roi, 1)


def node_sets(points: np.ndarray, cells: np.ndarray):
    """``bone``: boundary nodes off the outer box (the cavity surface); ``skin``: nodes at z = 0."""
    boundary = Mesh(points, cells).boundary_nodes()
    p = points[boundary]
    on_box = ((p == 0.0) | (p == np.asarray(EXTENT))).any(axis=1)
    bone = np.zeros(len(points), np.uint8)
    bone[boundary[~on_box]] = 1
    return bone, (points[:, 2] == 0.0).astype(np.uint8)


def _spans(points: np.ndarray, dims: int) -> bool:
    """True if the points span at least ``dims`` dimensions (1 mm tolerance)."""
    return len(points) > dims and np.linalg.matrix_rank(points[1:] - points[0], tol=1.0) >= dims


def check(points, cells, material, roi, bone, skin) -> dict:
    """Raise RuntimeError on a geometric or topological defect; return figures for the report."""
    check_basic(points, cells, "pelvis")
    sd = bone_distance(points)
    if sd.min() < -0.05:
        raise RuntimeError(f"node {sd.argmin()} lies {-sd.min():.3f} mm inside the bone")
    off = float(np.abs(sd[bone == 1]).max())
    if off > 0.05:
        raise RuntimeError(f"a bone node lies {off:.3f} mm off the bone surface")
    in_roi = roi == 1
    roi_nodes = np.unique(cells[in_roi])
    if not _spans(points[bone == 1], 3) or not _spans(points[roi_nodes[bone[roi_nodes] == 1]], 2):
        raise RuntimeError("bone nodes cannot hold the full model or the ROI (collinear/too few)")
    lo, hi = np.asarray(ROI_BOX[0]), np.asarray(ROI_BOX[1])
    if ((points[roi_nodes] < lo - 1e-6) | (points[roi_nodes] > hi + 1e-6)).any():
        raise RuntimeError("an ROI cell has a node outside the ROI box")
    outside = points[np.unique(cells[~in_roi])]
    if ((outside > lo + 1e-6) & (outside < hi - 1e-6)).all(axis=1).any():
        raise RuntimeError("a non-ROI cell has a node strictly inside the ROI box")
    if not in_roi[material == PROSTATE_ID].all():
        raise RuntimeError("a prostate cell lies outside the ROI")
    dihedral, ratio = tet_quality(points, cells)
    return {"nodes": len(points), "tets": len(cells), "roi nodes": len(roi_nodes),
            "roi tets": int(in_roi.sum()),
            **{f"material {m} tets": int((material == m).sum()) for m in (SOFT, PROSTATE_ID, BLADDER_ID)},
            "bone nodes": int(bone.sum()), "skin nodes": int(skin.sum()),
            "roi bone nodes": int(bone[roi_nodes].sum()), "roi skin nodes": int(skin[roi_nodes].sum()),
            "roi interface nodes": len(interface_nodes(cells, in_roi)),
            "min dihedral (deg)": float(dihedral.min()), "tets < 10 deg": int((dihedral < 10).sum()),
            "min radius ratio": float(ratio.min()), "mean radius ratio": float(ratio.mean()),
            "max bone node offset (mm)": off,
            "nodes within 10 mm of needle": int(_near_needle(points, 10.0).sum())}


def _near_needle(points: np.ndarray, radius: float) -> np.ndarray:
    """Mask of nodes within ``radius`` of the suggested needle segment."""
    a, b = np.asarray(NEEDLE[0]), np.asarray(NEEDLE[1])
    t = np.clip((points - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    return np.linalg.norm(points - a - np.outer(t, b - a), axis=1) <= radius


def make(path, mesh_size: float = MESH_SIZE) -> dict:
    """Build, check and write the pelvis mesh at ``mesh_size`` (mm) to ``path`` (.vtu); return the report."""
    import meshio

    points, cells, material, roi = build(mesh_size)
    bone, skin = node_sets(points, cells)
    report = check(points, cells, material, roi, bone, skin)
    meshio.Mesh(points, [("tetra", cells)], point_data={"bone": bone, "skin": skin},
                cell_data={"material": [material], "roi": [roi]}).write(path)
    return report
