"""The ``deformation_marker``: the deformed ROI surface as a visualization_msgs/Marker for RViz.

TRIANGLE_LIST in the ROI frame, identity pose, scale 1: three ``points`` per triangle at the deformed
positions ``x + u`` of its nodes (m).  3D: the boundary faces of the ROI mesh, wound so that their
normals point out of the ROI; 2D: every cell at z = 0, counter-clockwise.  One ``colors`` entry per
point: ``t = |u| / max |u|`` (0 where nothing moves), rgb = (t, 0, 1 - t) (blue at rest, red at the
largest displacement), alpha 1.  ns ``cbc_ros/deformation``, id 0, action ADD, lifetime 0 (kept until
the next).  Plain functions, no Node.
"""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker

from .rules import pad3

NAMESPACE = "cbc_ros/deformation"


def surface_triangles(mesh) -> np.ndarray:
    """(t, 3) node rows of the triangles drawn for ``mesh``: outward boundary faces (3D) or the cells (2D)."""
    if mesh.dim == 2:
        return np.asarray(mesh.cells)
    faces, inside = mesh.boundary_facets(opposite=True)
    p = mesh.points
    a, b, c = (p[faces[:, k]] for k in range(3))
    normal = np.cross(b - a, c - a)
    flip = np.einsum("ij,ij->i", normal, p[inside] - a) > 0       # normal points at the cell's own node
    faces = faces.copy()
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces


def colour_values(u) -> np.ndarray:
    """``|u| / max |u|`` per node, in [0, 1] (all 0 when nothing moves)."""
    mag = np.linalg.norm(np.asarray(u, float), axis=1)
    top = mag.max(initial=0.0)
    return mag / top if top > 0 else np.zeros_like(mag)


def deformation_marker(header, points, triangles, u) -> Marker:
    """The Marker of the ROI at ``points + u`` (n, d) over ``triangles`` (from :func:`surface_triangles`)."""
    xyz = pad3(points) + pad3(u)
    t = colour_values(u)
    corners = np.asarray(triangles).ravel()
    marker = Marker(header=header, ns=NAMESPACE, id=0, type=Marker.TRIANGLE_LIST, action=Marker.ADD)
    marker.pose.orientation.w = 1.0
    marker.scale.x = marker.scale.y = marker.scale.z = 1.0
    marker.color.r = marker.color.a = 1.0
    marker.points = [Point(x=x, y=y, z=z) for x, y, z in xyz[corners].tolist()]
    marker.colors = [ColorRGBA(r=v, g=0.0, b=1.0 - v, a=1.0) for v in t[corners].tolist()]
    return marker


def marker_arrays(marker):
    """``(points (k, 3), rgba (k, 4))`` of a Marker (tests, clients)."""
    pts = np.array([(p.x, p.y, p.z) for p in marker.points], float).reshape(-1, 3)
    rgba = np.array([(c.r, c.g, c.b, c.a) for c in marker.colors], float).reshape(-1, 4)
    return pts, rgba
