"""The server's rebuild rate limit (runtime.rebuild.RebuildGate, issue 24 item 9), on a fake clock."""
import time

import pytest

from cbc_ros.ros.runtime.rebuild import RebuildGate


def test_a_flood_of_compliance_builds_at_most_max_rate_and_the_newest_last():
    """601 clouds at 20/s through a 2 Hz gate: about 2 builds a second, every other one deferred, the
    superseded ones dropped, and the newest is the one built at the end."""
    gate, built, late = RebuildGate(2.0), [], 0
    for k in range(601):
        now = k / 20.0
        if gate.offer(k, now):
            built.append(k)
        item = gate.due(now)
        if item is not None:
            built.append(item)
            late += 1
    last = gate.due(601 / 20.0 + 1.0)        # the newest, held back, built once the interval has passed
    if last is not None:
        built.append(last)
        late += 1
    assert built[-1] == 600 and built == sorted(built)
    assert gate.built == len(built) <= 2 * 31 + 1
    assert gate.deferred == late + gate.dropped and gate.built + gate.dropped == 601
    assert gate.status()["rebuild_pending"] is False


def test_a_reset_passes_at_once_and_drops_the_estimate_waiting():
    gate = RebuildGate(1.0)
    assert gate.offer("a", 0.0) and not gate.offer("b", 0.1)
    assert gate.offer(None, 0.2)                 # the reset supersedes b
    assert gate.due(5.0) is None and gate.dropped == 1 and gate.deferred == 1


def test_no_limit_and_bad_rates():
    gate = RebuildGate(0.0)
    assert all(gate.offer(k, 0.0) for k in range(5)) and gate.built == 5
    with pytest.raises(ValueError, match="max_rebuild_rate -1"):
        RebuildGate(-1.0)


# --- the server (issue 24 item 9): compliance only from its estimator, rebuilds rate-limited and counted ---

import json  # noqa: E402

import numpy as np  # noqa: E402
from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from cbc_ros.core.cbc.compliance import Compliance  # noqa: E402
from cbc_ros.ros.msgs.compliance_cloud import compliance_to_cloud  # noqa: E402
from cbc_ros.ros.nodes.server_node import DeformationServer  # noqa: E402
from cbc_ros.ros.runtime.plumbing import LATCHED  # noqa: E402
from ros_harness import SMALL, Harness  # noqa: E402


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def _cloud(roi, k: int):
    comp = Compliance(roi.interface, np.eye(3) * (100.0 + k) * np.ones((roi.interface.size, 1, 1)))
    msg = compliance_to_cloud(Header(frame_id="roi"), comp, roi.mesh.points)
    msg.header.stamp.sec = 10 + k
    return msg


def _status(server):
    return json.loads(server._on_status(None, type("R", (), {})()).message)


def test_a_compliance_from_another_node_is_not_adopted(h):
    """While a node other than ``estimator_node`` publishes on ``compliance``, nothing is adopted
    (counted as ``foreign``); from the estimator alone, it is."""
    server = h.add(DeformationServer, SMALL, estimator_node="compliance_estimator")
    other = h.plain_node("intruder")
    intruder = other.create_publisher(PointCloud2, "compliance", LATCHED)
    h.wait_matched(intruder)
    intruder.publish(_cloud(server.roi, 0))
    assert h.spin_until(lambda: server.n_received == 1)
    assert server.wait_idle(0) and server.model is None and _status(server)["foreign"] == 1
    h.remove(other)
    pub = h.plain_node("compliance_estimator").create_publisher(PointCloud2, "compliance", LATCHED)
    h.wait_matched(pub)
    assert h.spin_until(lambda: all(i.node_name != "intruder"
                                    for i in server.get_publishers_info_by_topic("/compliance")))
    pub.publish(_cloud(server.roi, 1))
    assert h.spin_until(lambda: server.model is not None and server.wait_idle(0), 20)
    assert server.model.stamp == (11, 0)


def test_a_writer_the_graph_has_not_named_yet_is_waited_for_not_dropped(h, monkeypatch):
    """Discovery can tell a writer before its node (``_NODE_NAME_UNKNOWN_``): the compliance is held, and adopted
    once the graph names the estimator; a writer still unnamed after RESOLVE_S counts as foreign."""
    from cbc_ros.ros.runtime import provenance
    server = h.add(DeformationServer, SMALL, estimator_node="compliance_estimator")
    pub = h.plain_node("compliance_estimator").create_publisher(PointCloud2, "compliance", LATCHED)
    h.wait_matched(pub)
    real = server.get_publishers_info_by_topic
    unnamed = {"on": True}

    def graph(topic):
        infos = real(topic)
        if unnamed["on"]:
            for i in infos:
                i.node_name, i.node_namespace = provenance.UNKNOWN_NAME, "_NODE_NAMESPACE_UNKNOWN_"
        return infos
    monkeypatch.setattr(server, "get_publishers_info_by_topic", graph)
    pub.publish(_cloud(server.roi, 0))
    assert h.spin_until(lambda: server.n_received == 1)
    h.spin_until(lambda: False, 0.3)
    assert server.model is None and server._held is not None and _status(server)["foreign"] == 0
    unnamed["on"] = False                                                  # the graph names the writer
    assert h.spin_until(lambda: server.model is not None and server.wait_idle(0), 20)
    assert server.model.stamp == (10, 0) and _status(server)["foreign"] == 0
    unnamed["on"] = True
    monkeypatch.setattr(provenance, "RESOLVE_S", 0.2)
    monkeypatch.setattr("cbc_ros.ros.nodes.server_node.RESOLVE_S", 0.2)
    pub.publish(_cloud(server.roi, 1))
    assert h.spin_until(lambda: _status(server)["foreign"] == 1, 10)       # never named: dropped, counted
    assert server._held is None and server.wait_idle(0) and server.model.stamp == (10, 0)


def test_a_flood_of_compliance_is_rebuilt_at_most_max_rebuild_rate_and_counted(h):
    """40 compliances, each published once the last arrived (the topic keeps the newest only), at
    max_rebuild_rate 1 Hz: at most one build per started second, the rest deferred (all but the newest
    dropped), the newest built last; counted in ~/status."""
    server = h.add(DeformationServer, SMALL, max_rebuild_rate=1.0)
    pub = h.plain_node("compliance_estimator").create_publisher(PointCloud2, "compliance", LATCHED)
    h.wait_matched(pub)
    t0 = time.monotonic()
    for k in range(40):
        pub.publish(_cloud(server.roi, k))
        assert h.spin_until(lambda: server.n_received == k + 1)
    took = time.monotonic() - t0
    assert h.spin_until(lambda: server.model is not None and server.model.stamp == (49, 0)
                        and server.wait_idle(0), 20)
    s = _status(server)
    assert s["rebuilds_built"] <= took * 1.0 + 2 and s["rebuilds_deferred"] >= 40 - s["rebuilds_built"]
    assert s["rebuilds_built"] + s["rebuilds_dropped"] == 40 and not s["rebuild_pending"]
