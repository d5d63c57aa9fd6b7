"""Layout of the SYNTHETIC male pelvis (numpy only): organ ellipsoids, bone solids, ROI box, needle.

Not patient data: built from the figures published in the paper (extent 131 x 185 x 137 mm) and
textbook anatomy.  Frame, in mm: x left -> right (0..131), y posterior -> anterior (0..185),
z inferior -> superior (0..137); z = 0 is the perineal skin.  A transperineal needle enters the
skin at ``NEEDLE[0]`` and runs straight up along +z to its tip ``NEEDLE[1]`` inside the prostate.
"""
from __future__ import annotations

import numpy as np

EXTENT = (131.0, 185.0, 137.0)
MID = EXTENT[0] / 2.0                                        # mid-sagittal plane x = 65.5
PROSTATE = ((MID, 85.0, 55.0), (19.5, 15.0, 15.0))          # centre, semi-axes: 39 x 30 x 30 mm
BLADDER = ((MID, 86.0, 107.0), (29.0, 24.0, 22.0))          # 58 x 48 x 44 mm
ROI_BOX = ((41.5, 65.0, 0.0), (89.5, 106.0, 76.0))          # min corner, max corner
NEEDLE = ((MID, 85.0, 0.0), (MID, 85.0, 60.0))              # skin entry, tip (mm)
SYMPHYSIS = (MID, 127.0, 58.0)                              # pubic symphysis centre
RING_RADIUS, RING_TUBE = 30.0, 6.5                          # obturator ring: torus radii
POLE = (0.0, 1.0, 0.0)                                      # sphere seam poles on +-y
CLEARANCE = 4.0                                             # minimum organ-bone-box gap (mm)


def bone_primitives():
    """The pelvic bone as a union of smooth solids.

    Rows: ('torus', centre, axis, R, r) and ('ellipsoid', centre, semi-axes, tilt about +x in
    degrees, pole) where ``pole`` is the (local) direction of the sphere's seam poles, kept away
    from intersections (poles along the ring normals crash OpenCASCADE's union).

    Each hemipelvis is an obturator ring (pubic body and superior ramus on top, inferior pubic
    ramus medially below, ischium laterally) with an ischial tuberosity and an acetabular mass; the
    rings meet in the pubic symphysis.  Sacrum and coccyx: one ellipsoid, upper end tilted forward.
    """
    parts = [("ellipsoid", SYMPHYSIS, (13.0, 9.0, 20.0), 0.0, POLE)]
    for side in (-1.0, 1.0):
        u = np.array([0.70 * side, -0.714, 0.0]) / np.hypot(0.70, 0.714)   # in-plane, lateral
        normal = tuple(np.cross(u, (0.0, 0.0, 1.0)))
        centre = tuple(np.add(SYMPHYSIS, (5.0 * side, 0.0, 0.0)) + RING_RADIUS * u)
        parts += [("torus", centre, normal, RING_RADIUS, RING_TUBE),
                  ("ellipsoid", (MID + 41.0 * side, 93.0, 31.0), (11.0, 12.0, 12.0), 0.0, POLE),
                  ("ellipsoid", (MID + 42.0 * side, 92.0, 79.0), (12.0, 13.0, 14.0), 0.0, POLE)]
    parts.append(("ellipsoid", (MID, 26.0, 92.0), (28.0, 9.0, 32.0), -20.0, POLE))
    return parts


def tilt_matrix(tilt_deg: float) -> np.ndarray:
    """Rotation by ``tilt_deg`` about +x (right-handed)."""
    t = np.radians(tilt_deg)
    return np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])


def primitive_distances(points) -> np.ndarray:
    """(n_primitives, n_points) signed distances in mm, negative inside (ellipsoids: first order)."""
    p = np.atleast_2d(np.asarray(points, float))
    dist = []
    for kind, centre, *args in bone_primitives():
        q = p - np.asarray(centre)
        if kind == "torus":
            axis = np.asarray(args[0])
            h = q @ axis
            radial = np.linalg.norm(q - np.outer(h, axis), axis=1)
            dist.append(np.hypot(radial - args[1], h) - args[2])
        else:
            s = q @ tilt_matrix(args[1]) / args[0]
            k0, k1 = np.linalg.norm(s, axis=1), np.linalg.norm(s / args[0], axis=1)
            dist.append(k0 * (k0 - 1.0) / k1)
    return np.array(dist)


def bone_distance(points) -> np.ndarray:
    """Signed distance (mm, negative inside) from points to the bone."""
    return primitive_distances(points).min(axis=0)


def ellipsoid_level(points, organ) -> np.ndarray:
    """Normalised radius |(p - c) / s|: < 1 inside the organ ellipsoid, 1 on its surface."""
    return np.linalg.norm((np.atleast_2d(points) - organ[0]) / np.asarray(organ[1]), axis=1)


def _face_samples(step: float = 1.0):
    """Points on each of the six ROI box faces, as a list of (n, 3) arrays."""
    lo, hi = np.asarray(ROI_BOX[0]), np.asarray(ROI_BOX[1])
    faces = []
    for axis in range(3):
        a, b = [k for k in range(3) if k != axis]
        grid = np.stack(np.meshgrid(np.arange(lo[a], hi[a] + step / 2, step),
                                    np.arange(lo[b], hi[b] + step / 2, step)), -1).reshape(-1, 2)
        for value in (lo[axis], hi[axis]):
            pts = np.empty((len(grid), 3))
            pts[:, axis], pts[:, a], pts[:, b] = value, grid[:, 0], grid[:, 1]
            faces.append(pts)
    return faces


def check_layout(samples: int = 20000) -> None:
    """Raise RuntimeError for a layout gmsh would mesh badly or that is not anatomically sane.

    Organs keep ``CLEARANCE`` from bone, each other and the outer box; the prostate sits inside the
    ROI box with that margin; the bladder lies outside it; every ROI box face either clears each
    bone solid by ``CLEARANCE`` or cuts it at least that deep (no near-tangent contact); the bone
    keeps ``CLEARANCE`` from the outer box.
    """
    rng = np.random.default_rng(0)
    unit = rng.normal(size=(samples, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    lo, hi = np.asarray(ROI_BOX[0]), np.asarray(ROI_BOX[1])
    for name, organ in (("prostate", PROSTATE), ("bladder", BLADDER)):
        surface = organ[0] + unit * organ[1]
        gap = bone_distance(surface).min()
        if gap < CLEARANCE:
            raise RuntimeError(f"{name} is {gap:.1f} mm from bone (need >= {CLEARANCE} mm)")
        if (surface.min(0) < CLEARANCE).any() or (surface.max(0) > np.subtract(EXTENT, CLEARANCE)).any():
            raise RuntimeError(f"{name} comes within {CLEARANCE} mm of the outer box")
    prostate = PROSTATE[0] + unit * PROSTATE[1]
    if (prostate.min(0) - lo < CLEARANCE).any() or (hi - prostate.max(0) < CLEARANCE).any():
        raise RuntimeError(f"prostate must sit inside the ROI box with >= {CLEARANCE} mm margin")
    bladder = BLADDER[0] + unit * BLADDER[1]
    if np.maximum(lo - bladder, bladder - hi).max(axis=1).min() < CLEARANCE:
        raise RuntimeError("bladder comes within the ROI box clearance")
    if ellipsoid_level(bladder, PROSTATE).min() < 1.2:
        raise RuntimeError("bladder and prostate are too close")
    for k, face in enumerate(_face_samples()):
        depth = primitive_distances(face).min(axis=1)
        bad = np.flatnonzero(np.abs(depth) < CLEARANCE)
        if bad.size:
            raise RuntimeError(f"ROI box face {k} nearly touches bone solid {bad[0]} "
                               f"(distance {depth[bad[0]]:.1f} mm): cut it deeper or keep clear")
    grid = np.stack(np.meshgrid(*[np.arange(0.0, e + 1.0, 2.0) for e in EXTENT], indexing="ij"), -1)
    inside = grid.reshape(-1, 3)[bone_distance(grid.reshape(-1, 3)) < 0]
    if (inside.min(0) < CLEARANCE).any() or (inside.max(0) > np.subtract(EXTENT, CLEARANCE)).any():
        raise RuntimeError(f"bone comes within {CLEARANCE} mm of the outer box")
