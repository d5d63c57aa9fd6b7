"""A deployment as real use wires it: the estimator and the server on the ROI mesh alone (config/*_roi.yaml),
the phantom scanner, the only node with the full model, producing the observations (in process)."""
from __future__ import annotations

import numpy as np
import pytest
import yaml
from scipy.spatial import cKDTree
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from cbc_ros.core.cbc.estimators import EquationErrorEstimator
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.scene.config import conventional_boundary, scene_from_config
from cbc_ros.ros.client import DeformationClient
from cbc_ros.ros.msgs.observation_cloud import observation_from_cloud
from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
from cbc_ros.ros.nodes.scanner_node import PhantomScanner
from cbc_ros.ros.nodes.server_node import DeformationServer
from cbc_ros.ros.runtime.params import config_file, read_params_file, scene_config
from cbc_ros.ros.runtime.plumbing import RELIABLE
from ros_harness import Harness


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def overrides(name: str) -> dict:
    """A shipped parameter file as flat overrides; an empty list is "not set", as rcl reads it from a file."""
    values = yaml.safe_load(config_file(name).read_text())["/**"]["ros__parameters"]
    values.update({f"scene.{k}": v for k, v in values.pop("scene").items()})
    return {k: (None if v == [] else v) for k, v in values.items()}


def test_nodes_on_the_roi_mesh_alone_serve_the_full_configurations_model(h, tmp_path):
    alone = dict(overrides("phantom2d_roi.yaml"), estimator="equation_error", model="diag", frame_id="roi")
    scanner = h.add(PhantomScanner, overrides("phantom2d.yaml"), frame_id="roi")
    estimator = h.add(ComplianceEstimator, alone, state_file=str(tmp_path / "state.json"))
    server = h.add(DeformationServer, alone, float_type="float64")          # exactness is the point
    node = h.plain_node("tester")
    observed = []
    node.create_subscription(PointCloud2, "observations", observed.append, RELIABLE)
    scan, client = node.create_client(Trigger, "phantom_scanner/scan"), DeformationClient(node)
    for k in range(3):
        assert h.call(scan, Trigger.Request()).success
        assert h.spin_until(lambda: len(observed) > k and estimator.estimator.n_observations > k
                            and server.model is not None and server.model.stamp == (
                                observed[-1].header.stamp.sec, observed[-1].header.stamp.nanosec), 30)
    assert estimator.n_rejected == 0, "the scanner's clouds match the ROI file's nodes"
    full = scene_from_config(scene_config(read_params_file(config_file("phantom2d.yaml")))).roi
    core = EquationErrorEstimator(full, "diag")
    tree = cKDTree(full.mesh.points)
    for msg in observed:
        obs = observation_from_cloud(msg, full, tree, "roi", 1e-6)
        core.update(obs.u, obs.manipulated)
    expected = core.estimate()
    assert estimator.latest[0].to_dict()["blocks"] == expected.to_dict()["blocks"]
    point = full.mesh.points[full.classes["surface"]].mean(axis=0)
    future = client.query_force([[0.0, -0.05]], points=[point])
    assert h.spin_until(future.done)
    answer = future.result()
    f = server.locator.spread(point[None], [[0.0, -0.05]], full.mesh.n_nodes)
    np.testing.assert_allclose(answer.u[:, :2], RoiSolver(full, expected).solve(forces=f), rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize("roi_file, full_file, boundary", [
    ("phantom3d_roi.yaml", "phantom3d.yaml", "bottom"), ("phantom3d_roi.yaml", "phantom3d.yaml", "all_fix"),
    ("pelvis_roi.yaml", "pelvis.yaml", "only_bone"), ("pelvis_roi.yaml", "pelvis.yaml", "all"),
])
def test_conventional_servers_on_the_roi_mesh_alone(h, roi_file, full_file, boundary):
    server = h.add(DeformationServer, overrides(roi_file), boundary=boundary, frame_id="roi", float_type="float64")
    client = DeformationClient(h.plain_node("tester"))
    full = scene_from_config(scene_config(read_params_file(config_file(full_file)))).roi
    node = int(full.classes["surface"][len(full.classes["surface"]) // 2])
    future = client.query_force([[0.01, 0.0, -0.05]], nodes=[node])
    assert h.spin_until(future.done)
    f = np.zeros((full.mesh.n_nodes, 3))
    f[node] = [0.01, 0.0, -0.05]
    expected = RoiSolver(full, **conventional_boundary(full, boundary, "skin")).solve(forces=f)
    np.testing.assert_allclose(future.result().u, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())
    assert server.model.source == boundary
