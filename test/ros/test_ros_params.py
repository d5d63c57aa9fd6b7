"""Every declared parameter has a value (issue 24, item 12): ``ros2 param dump`` asks the node's
get_parameters service for every listed name, and rclpy answers the whole request empty when one of them
is declared without a value (a type but no default, or a list given as ``[]`` in a parameter file)."""
from __future__ import annotations

import pytest
from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.parameter import Parameter

from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
from cbc_ros.ros.nodes.scanner_node import PhantomScanner
from cbc_ros.ros.nodes.server_node import DeformationServer
from ros_harness import SMALL, Harness, overrides


@pytest.mark.parametrize("node_class", [ComplianceEstimator, DeformationServer, PhantomScanner],
                         ids=["estimator", "server", "scanner"])
def test_get_parameters_answers_every_declared_name(node_class, tmp_path):
    h = Harness()
    try:
        params = overrides(SMALL, **({"persist": False} if node_class is ComplianceEstimator else {}))
        params.append(Parameter("scene.up", value=None))                # what rcl makes of `up: []`
        node = h.add_node(node_class(context=h.context, namespace="/p12", parameter_overrides=params))
        probe = h.plain_node("dumper")
        base = f"/p12/{node.get_name()}"
        names = h.call(probe.create_client(ListParameters, f"{base}/list_parameters"),
                       ListParameters.Request(), attempts=3).result.names
        assert "scene.node_sets" in names and "scene.interface_sets" in names
        values = h.call(probe.create_client(GetParameters, f"{base}/get_parameters"),
                        GetParameters.Request(names=names), attempts=3).values
        assert len(values) == len(names)
        unset = [n for n, v in zip(names, values) if v.type == 0]
        assert not unset
        got = dict(zip(names, values))
        assert list(got["scene.node_sets"].string_array_value) == []
        assert got["scene.up"].type == Parameter.Type.DOUBLE_ARRAY.value
        assert list(got["scene.up"].double_array_value) == []
        assert node.describe_parameter("scene.node_sets").read_only
    finally:
        h.close()
