"""The ``roi`` cloud: the ROI model's nodes at rest with their node class, published once and latched.

Layout: x y z (rest position, m; the server's ``float_type``), node uint32, node_class uint8 (see
:data:`CLASSES`), one point per ROI node in node order.  A client learns from it the rest positions
(exact with ``float_type`` float64), which nodes may be prescribed (not ``fixed``), and where the
estimated compliance acts (``interface``).  Plain functions, no Node (the node's publisher and a
client's listener are in :mod:`cbc_ros.ros.runtime.publishers`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .point_cloud import cloud_to_arrays, create_cloud
from .rules import FLOAT, INT, XYZ, MessageError, pad3

#: node_class codes: interior (inside the ROI), interface (shared with the rest of the body: where the
#: compliance acts), surface (free surface, skin: no load from the body), fixed (held at zero, bone).
CLASSES = {"interior": 0, "interface": 1, "surface": 2, "fixed": 3}


@dataclass(frozen=True)
class RoiNodes:
    """The ROI as a client sees it: rest positions (n, 3) m, node indices (n,), class codes (n,)."""

    points: np.ndarray
    nodes: np.ndarray
    node_class: np.ndarray

    def of_class(self, name: str) -> np.ndarray:
        """Sorted node indices of class ``name`` (a key of :data:`CLASSES`)."""
        return np.sort(self.nodes[self.node_class == CLASSES[name]])


def node_classes(roi) -> np.ndarray:
    """Class code of every ROI node (n,) uint8, from ``roi.classes``."""
    codes = np.zeros(roi.mesh.n_nodes, np.uint8)
    for name, nodes in roi.classes.items():
        codes[nodes] = CLASSES[name]
    return codes


def roi_to_cloud(header, roi, dtype=np.float32):
    """The ``roi`` cloud of ``roi`` (a :class:`cbc_ros.core.scene.model.RoiModel`)."""
    xyz = pad3(roi.mesh.points)
    fields = {k: xyz[:, a] for a, k in enumerate(XYZ)}
    fields["node"] = np.arange(roi.mesh.n_nodes)
    fields["node_class"] = node_classes(roi)
    return create_cloud(header, fields, dtypes={**dict.fromkeys(XYZ, dtype), "node": np.uint32})


def roi_from_cloud(msg) -> RoiNodes:
    """:class:`RoiNodes` of a ``roi`` cloud (rows sorted by node); MessageError for a cloud that is not one."""
    cols = cloud_to_arrays(msg, {**dict.fromkeys(XYZ, FLOAT), "node": INT, "node_class": INT})
    order = np.argsort(cols["node"])
    nodes, codes = cols["node"][order], cols["node_class"][order]
    if not np.array_equal(nodes, np.arange(nodes.size)):
        raise MessageError(f"roi cloud must list nodes 0..{nodes.size - 1} once each")
    unknown = np.setdiff1d(codes, list(CLASSES.values()))
    if unknown.size:
        raise MessageError(f"unknown node_class {unknown[0]}; known: {CLASSES}")
    points = np.stack([cols[k][order] for k in XYZ], axis=1)
    return RoiNodes(points, nodes, codes.astype(np.uint8))
