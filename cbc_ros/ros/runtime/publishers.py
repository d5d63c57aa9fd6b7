"""What the nodes publish on their own besides answers, and what a client listens to: the latched ``roi``
cloud (:func:`publish_roi`, :class:`RoiListener`) and the ``deformation_marker`` (:class:`MarkerPublisher`).
The messages themselves are built by :mod:`cbc_ros.ros.msgs.roi_cloud` and :mod:`cbc_ros.ros.msgs.marker`.
"""
from __future__ import annotations

import numpy as np
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from visualization_msgs.msg import Marker

from ..msgs.marker import deformation_marker, surface_triangles
from ..msgs.roi_cloud import roi_from_cloud, roi_to_cloud
from ..msgs.rules import MessageError
from .params import Spec
from .plumbing import LATCHED, wall_timer

#: Reliable, volatile, depth 1: a slow viewer gets the newest surface, not a backlog.
QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
MARKER = Spec("marker", True, "publish the deformed ROI surface on deformation_marker (visualization_msgs/Marker) "
              "while something subscribes to it")
MARKER_PERIOD = Spec("marker_period", 0.1, "s: shortest interval between two markers (the newest answer's is "
                     "sent); 0: one after every answer", 0.0, 60.0)


def publish_roi(node, roi, frame_id: str, dtype=np.float32):
    """Publish the ``roi`` cloud once on ``node``'s latched ``roi`` topic (stamp: now); returns the publisher,
    which the node keeps so that late subscribers still get the cloud."""
    pub = node.create_publisher(PointCloud2, "roi", LATCHED)
    pub.publish(roi_to_cloud(Header(stamp=node.get_clock().now().to_msg(), frame_id=frame_id), roi, dtype))
    return pub


class RoiListener:
    """Keeps the latest ``roi`` cloud of a server, decoded: ``RoiListener(node).roi`` is a :class:`RoiNodes`
    once the latched cloud arrived (at once after discovery, however late the client starts), else None."""

    def __init__(self, node, topic: str = "roi"):
        self.roi = None
        self.error = None                      # why the last cloud could not be decoded (None: fine)
        self._sub = node.create_subscription(PointCloud2, topic, self._on_roi, LATCHED)

    def _on_roi(self, msg):
        try:
            self.roi, self.error = roi_from_cloud(msg), None
        except MessageError as exc:
            self.error = str(exc)


class MarkerPublisher:
    """Publishes the marker of the answers on ``deformation_marker``, only while it has subscribers.

    Building one costs milliseconds (a Point per triangle corner: ~10 ms for the 3D phantom's 528
    triangles), so with ``period`` > 0 only the newest answer's marker is sent, by a timer, at most once per
    ``period`` s of wall-clock time (a viewer's rate; also under ``use_sim_time`` without ``/clock``); ``period``
    0: after every answer.
    """

    def __init__(self, node, mesh, period: float = 0.1, topic: str = "deformation_marker"):
        self._points, self._triangles = mesh.points, surface_triangles(mesh)
        self._pub = node.create_publisher(Marker, topic, QOS)
        self._pending = None                       # (header, u) of the newest answer not drawn yet
        self.n_sent = 0
        self._timer = wall_timer(node, period, self._flush) if period > 0 else None

    def publish(self, header, u) -> bool:
        """Draw ``u`` (n, d) with ``header`` (now, or at the next tick); False when nobody listens."""
        if self._pub.get_subscription_count() == 0:
            return False
        if self._timer is None:
            self._send(header, u)
        else:
            self._pending = (header, u)
        return True

    def _flush(self):
        if self._pending is not None:
            header, u = self._pending
            self._pending = None
            self._send(header, u)

    def _send(self, header, u):
        self._pub.publish(deformation_marker(header, self._points, self._triangles, u))
        self.n_sent += 1
