"""``use_sim_time:=true`` without a ``/clock`` publisher (issue 24, item 19): the node's ROS clock stands at 0, and
timers on it never fire.  /diagnostics and the marker run on wall-clock (steady) timers, so they go on."""
from __future__ import annotations

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from std_msgs.msg import Header
from visualization_msgs.msg import Marker

from cbc_ros.core.fem.mesh import box_mesh
from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
from cbc_ros.ros.runtime import diagnostics, publishers
from ros_harness import SMALL, Harness, overrides

SIM = Parameter("use_sim_time", value=True)


def test_diagnostics_arrive_with_use_sim_time_and_no_clock():
    h = Harness()
    try:
        est = h.add_node(ComplianceEstimator(context=h.context, namespace="/simtime",
                                             parameter_overrides=overrides(SMALL, persist=False,
                                                                           diagnostics_period=0.1) + [SIM]))
        assert est.get_clock().now().nanoseconds == 0               # no /clock: sim time stands still
        got = []
        h.plain_node("listener").create_subscription(
            DiagnosticArray, "/diagnostics", lambda m: got.extend(s.name for s in m.status), diagnostics.QOS)
        assert h.spin_until(lambda: "simtime/compliance_estimator: estimate" in got, 10), got
    finally:
        h.close()


def test_the_marker_is_sent_with_use_sim_time_and_no_clock():
    h = Harness()
    try:
        from rclpy.node import Node
        node = h.add_node(Node("drawer", namespace="/simtime", context=h.context, parameter_overrides=[SIM]))
        mesh = box_mesh([0.02] * 3, [1] * 3)
        marker = publishers.MarkerPublisher(node, mesh, period=0.05)
        got = []
        h.plain_node("viewer").create_subscription(Marker, "/simtime/deformation_marker", got.append, publishers.QOS)
        assert h.spin_until(lambda: node.count_subscribers("deformation_marker") > 0)
        assert marker.publish(Header(frame_id="roi"), np.zeros((mesh.n_nodes, 3)))
        assert h.spin_until(lambda: got, 10) and marker.n_sent == 1
    finally:
        h.close()
