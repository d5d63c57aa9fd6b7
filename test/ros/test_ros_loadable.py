"""The server's ``loadable`` parameter: queries on the loadable nodes are answered from the response
columns, others by the solve, with the same answers; ``~/status`` counts both paths."""
from __future__ import annotations

import json

import numpy as np
import pytest
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.scene.config import conventional_boundary
from cbc_ros.ros.client import DeformationClient
from cbc_ros.ros.nodes.server_node import DeformationServer
from cbc_ros.ros.runtime.params import ParameterError
from ros_harness import SMALL, Harness

F32 = {"rtol": 1.2e-7, "atol": 1e-15}            # answers carry float32 values


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def status(h, node):
    return json.loads(h.call(node.create_client(Trigger, "deformation_server/status"), Trigger.Request(),
                             attempts=3).message)


def ask(h, future):
    assert h.spin_until(future.done)
    return future.result().u


@pytest.mark.parametrize("loadable", ["skin", ""])
def test_loadable_queries_use_the_columns_and_others_the_solve(h, loadable):
    server = h.add(DeformationServer, SMALL, boundary="bottom", loadable=loadable)
    node = h.plain_node("tester")
    client = DeformationClient(node)
    assert h.spin_until(client.server_ready)
    roi = server.roi
    core = RoiSolver(roi, **conventional_boundary(roi, "bottom"), precompute_bytes=0)
    skin, inner = roi.classes["surface"][3], roi.classes["interior"][0]
    assert (server.model.responses is None) == (loadable == "")
    for at in (skin, inner):
        f = np.zeros((roi.mesh.n_nodes, 3))
        f[at] = [0.01, -0.02, -0.05]
        np.testing.assert_allclose(ask(h, client.query_force([f[at]], nodes=[at])), core.solve(forces=f), **F32)
    g = np.array([[0.0, 0.0, -1e-3]])
    np.testing.assert_allclose(ask(h, client.query_displacement(g, nodes=[skin])),
                               core.solve(nodes=[skin], values=g), **F32)
    expected = {"columns": 2, "solve": 1} if loadable else {"columns": 0, "solve": 3}
    assert status(h, node)["paths"] == expected


def test_a_node_set_is_loadable_and_an_unknown_name_is_refused(h):
    with pytest.raises(ParameterError, match="parameter 'loadable' must be .* got 'needle'"):
        DeformationServer(context=h.context, parameter_overrides=[Parameter("loadable", value="needle")])
    server = h.add(DeformationServer, SMALL, boundary="bottom", loadable="max2")          # the top face
    top = server.roi.mesh.node_sets["max2"]
    assert top.size and np.array_equal(server.model.responses.nodes, np.unique(top))
    h.remove(server)
    server = h.add(DeformationServer, SMALL, boundary="bottom", loadable="all", loadable_mib=0.001)
    assert server.model.responses is None                         # over the budget: the solve answers
