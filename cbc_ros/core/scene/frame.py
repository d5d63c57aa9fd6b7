"""The ROI's own frame: axes that come from the scene, not from the global coordinate axes.

The padding model groups interface faces by direction, holds shear-held far faces in directions
tangential to them and sizes its thickness by the ROI's extent; the conventional baselines pick the
ROI's bottom and side faces.  All of that is done in the frame returned by :func:`roi_frame`, so that
rotating the whole scene (mesh, fixed set, ROI, probes, loads and ``up``) rotates the frame with it and
changes no result beyond round-off.

The last axis is ``up`` (the scene's vertical, a configurable unit vector; default the last coordinate
axis).  In 3D the two horizontal axes are the rotation about ``up`` that best aligns the interface faces'
horizontal normals with them: it maximises ``sum_f a_f ((n_f . e1)^4 + (n_f . e2)^4)``, the fourfold
alignment measure (a box's side faces give exactly its own axes, whatever the rotation).  With
``s_f = a_f |n_h|^4`` and the angle ``phi_f`` of the horizontal part of ``n_f``, the measure is
``sum s_f (3 + cos 4 (phi_f - psi)) / 4``, maximised in closed form at ``4 psi = arg sum s_f exp(4 i phi_f)``.
"""
from __future__ import annotations

import numpy as np

AXES = "xyz"                        # names of the frame's axes, in order: face groups are "-x" ... "+z"


def unit_up(up, dim: int) -> np.ndarray:
    """``up`` as a unit vector of length ``dim`` (None: the last coordinate axis); ValueError if unusable."""
    if up is None:
        return np.eye(dim)[-1]
    v = np.asarray(up, float).ravel()
    if v.shape != (dim,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0.0:
        raise ValueError(f"'up' must be a non-zero finite vector of {dim} components, got {np.asarray(up).tolist()}")
    return v / np.linalg.norm(v)


def roi_frame(normals: np.ndarray, sizes: np.ndarray, up=None, fallback=None) -> np.ndarray:
    """Orthonormal frame ``F`` (d x d, columns e1 .. ed, det +1, ``ed = up``) fitted to faces with unit
    ``normals`` (f, d) and areas ``sizes`` (f,) (module docstring).  Coordinates in it: ``x @ F``.

    Faces that do not fix the horizontal axes (all of them horizontal, as the foot of an ROI on a column,
    or a fourfold measure below ``1e-9`` of their area) leave them to ``fallback``, other faces
    ``(normals, sizes)`` (e.g. the whole ROI boundary), and without those to the coordinate axes: the axes
    are then not taken from round-off, so a rotated scene gets the rotated frame."""
    d = normals.shape[1]
    ez = unit_up(up, d)
    if d == 2:
        F = np.stack([np.array([ez[1], -ez[0]]), ez], axis=1)
        return np.where(np.abs(F - np.round(F)) < 1e-12, np.round(F), F)
    helper = np.eye(3)[int(np.argmin(np.abs(ez)))]
    a = np.cross(helper, ez)
    a /= np.linalg.norm(a)
    b = np.cross(ez, a)
    z = _fourfold(normals, sizes, ez, a, b)
    if z is None and fallback is not None:
        z = _fourfold(*fallback, ez, a, b)
    psi = 0.0 if z is None else np.angle(z) / 4.0
    e1 = np.cos(psi) * a + np.sin(psi) * b
    # the measure repeats every quarter turn: take the quarter turn nearest the first coordinate axis
    # (names only: '-x' is the group facing -e1), and the axis itself where it is that to round-off
    quarter = [e1, np.cross(ez, e1), -e1, -np.cross(ez, e1)]
    e1 = quarter[int(np.argmax([q[0] for q in quarter]))]
    F = np.stack([e1, np.cross(ez, e1), ez], axis=1)
    return np.where(np.abs(F - np.round(F)) < 1e-12, np.round(F), F)


def _fourfold(normals, sizes, ez, a, b):
    """``sum s_f exp(4 i phi_f)`` of the faces' horizontal parts (module docstring), or None when it is below
    1e-9 of their area: they do not determine the horizontal axes."""
    h = normals - np.outer(normals @ ez, ez)
    x, y = h @ a, h @ b
    sizes = np.asarray(sizes, float)
    z = np.sum(sizes * (x * x + y * y) ** 2 * np.exp(4j * np.arctan2(y, x)))
    return z if abs(z) > 1e-9 * max(sizes.sum(), 1e-300) else None


def frame_extent(points: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Side lengths of the points' bounding box in the frame's axes."""
    return np.ptp(points @ frame, axis=0)


def face_groups(normals: np.ndarray, frame: np.ndarray | None = None) -> np.ndarray:
    """Group label of each face: the sign and axis of its normal's largest component in the ROI
    ``frame`` (``'-z'``: facing away from ``up``; default frame: the coordinate axes)."""
    local = normals if frame is None else normals @ frame
    axis = np.argmax(np.abs(local), axis=1)
    sign = np.where(local[np.arange(len(local)), axis] > 0, "+", "-")
    return np.char.add(sign, np.array(list(AXES))[axis])
