"""Malformed messages at the running nodes: one warning each, dropped, state unchanged; and a
hypothesis fuzz test throwing random fields, types, sizes and values at every input topic."""
from __future__ import annotations

import array

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from cbc_ros.core.cbc.assumptions import check_assumptions
from cbc_ros.core.cbc.compliance import Compliance
from cbc_ros.core.cbc.estimators import ObservationError
from cbc_ros.ros.client import DeformationClient, QueryRejected
from cbc_ros.ros.msgs.compliance_cloud import K_NAMES, compliance_from_cloud, compliance_to_cloud
from cbc_ros.ros.msgs.observation_cloud import observation_from_cloud
from cbc_ros.ros.msgs.point_cloud import CloudError, create_cloud
from cbc_ros.ros.msgs.queries import query_to_cloud
from cbc_ros.ros.msgs.rules import observation_stamp
from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
from cbc_ros.ros.nodes.scanner_node import PhantomScanner
from cbc_ros.ros.nodes.server_node import DeformationServer
from cbc_ros.ros.runtime.plumbing import LATCHED, RELIABLE
from ros_harness import SMALL, Harness

TOPIC_FIELDS = {"observations": ["x", "y", "z", "ux", "uy", "uz", "node", "manipulated", "sigma"],
                "compliance": ["x", "y", "z", "node", *K_NAMES],
                "force_query": ["x", "y", "z", "node", "fx", "fy", "fz"],
                "displacement_query": ["x", "y", "z", "node", "dx", "dy", "dz"]}
NAMES = sorted({n for v in TOPIC_FIELDS.values() for n in v} | {"junk", ""})
SIZES = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    h = Harness()
    r = type("Rig", (), {})()
    r.h = h
    r.est = h.add(ComplianceEstimator, SMALL, state_file=str(tmp_path_factory.mktemp("fuzz") / "s.json"))
    r.srv = h.add(DeformationServer, SMALL)
    r.scanner = h.add(PhantomScanner, SMALL)
    node = h.plain_node("fuzzer")
    r.pubs = {t: node.create_publisher(PointCloud2, t, LATCHED if t == "compliance" else RELIABLE)
              for t in TOPIC_FIELDS}
    r.truth_pubs = {t: node.create_publisher(PointCloud2, f"ground_truth/{t}", RELIABLE)   # the scanner's own
                    for t in TOPIC_FIELDS if t.endswith("query")}
    r.client = DeformationClient(node)
    roi = r.srv.roi
    r.roi, r.points = roi, roi.mesh.points
    comp = Compliance(roi.interface, np.eye(3) * 200.0 * np.ones((roi.interface.size, 1, 1)))
    h.wait_matched(r.pubs["compliance"])
    r.pubs["compliance"].publish(compliance_to_cloud(Header(frame_id="roi"), comp, r.points))
    assert h.spin_until(lambda: r.srv.model is not None and r.srv.wait_idle(0))
    for pub in [*r.pubs.values(), *r.truth_pubs.values()]:
        h.wait_matched(pub)
    yield r
    h.close()


def send(rig, topic, msg):
    """Publish and spin until the receiving node(s) processed it; returns the query answer future."""
    stamp = rig.client.new_stamp()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    node = rig.est if topic == "observations" else rig.srv
    before, scanned = node.n_received, rig.scanner.n_received
    future = rig.client.expect(stamp, timeout=10.0) if topic.endswith("query") else None
    rig.pubs[topic].publish(msg)
    if topic in rig.truth_pubs:
        rig.truth_pubs[topic].publish(msg)
    done = lambda: node.n_received > before and (future is None or future.done())  # noqa: E731
    assert rig.h.spin_until(done), f"{topic}: message not processed"
    if topic.endswith("query"):
        assert rig.h.spin_until(lambda: rig.scanner.n_received > scanned)
    return future


def check_unchanged_or_taken(rig, topic, msg, state_before):
    """State unchanged unless the node's own conversion accepts the message (then it was taken in)."""
    if topic == "observations":
        try:                                    # the node's checks: stamp, layout, bound, assumption
            observation_stamp(msg.header)
            obs = observation_from_cloud(msg, rig.roi, rig.srv.locator.nodes, "roi", 1e-6)
            rig.est.bounds.check_displacements(obs.u)
            check_assumptions(rig.roi, obs.u, obs.manipulated, layout=obs.layout)
            rig.est.estimator.admit(obs)             # what the estimator takes (the paper's fit: full fields)
            valid = True
        except (CloudError, ObservationError):
            valid = False
        assert rig.est.wait_idle(10)
        assert rig.est.estimator.n_observations == state_before[0] + valid
        if not valid:
            assert rig.est.latest is state_before[1]
        else:       # the estimate it brings must reach the server before a later check reads the model
            stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
            assert rig.h.spin_until(lambda: rig.srv.model.stamp == stamp and rig.srv.wait_idle(0))
    elif topic == "compliance":
        try:
            compliance_from_cloud(msg, rig.roi, rig.srv.locator.nodes, "roi", 1e-6)
            valid = True
        except CloudError:
            valid = False
        assert rig.srv.wait_idle(10)
        assert (rig.srv.model is state_before[2]) != valid
    else:
        assert rig.srv.model is state_before[2]


def snapshot(rig):
    return rig.est.estimator.n_observations, rig.est.latest, rig.srv.model


def good_observation(rig):
    u = np.random.default_rng(0).normal(scale=1e-4, size=rig.points.shape)
    return {k: np.asarray(v) for k, v in
            zip(["x", "y", "z", "ux", "uy", "uz"], [*rig.points.T, *u.T])} | {
        "node": np.arange(len(rig.points)), "manipulated": (np.arange(len(rig.points)) == 5).astype(np.uint8)}


MALFORMED = {
    "missing field": lambda f: {k: v for k, v in f.items() if k != "uy"},
    "wrong type": lambda f: f | {"ux": f["ux"].astype(np.float32).view(np.int32)},
    "NaN": lambda f: f | {"uz": np.where(np.arange(f["uz"].size) == 3, np.nan, f["uz"])},
    "Inf": lambda f: f | {"ux": np.where(np.arange(f["ux"].size) == 3, -np.inf, f["ux"])},
    "unknown node": lambda f: f | {"node": np.where(f["node"] == 7, 10_000, f["node"])},
    "duplicate nodes": lambda f: {k: np.where(np.arange(v.size) == 1, v[0], v) for k, v in f.items()},
    "wrong count": lambda f: {k: v[:-3] for k, v in f.items()},
    "every node manipulated": lambda f: f | {"manipulated": np.ones_like(f["manipulated"])},
    "no node manipulated": lambda f: f | {"manipulated": np.zeros_like(f["manipulated"])},
    "empty": lambda f: {k: v[:0] for k, v in f.items()},
}


@pytest.mark.parametrize("case", list(MALFORMED) + ["wrong frame"])
def test_malformed_observation_is_dropped_with_one_warning(rig, case, capfd):
    fields = good_observation(rig)
    fields = MALFORMED[case](fields) if case in MALFORMED else fields
    msg = create_cloud(Header(frame_id="map" if case == "wrong frame" else "roi"), fields,
                       dtypes={"node": np.uint32})
    before = snapshot(rig)
    rejected = rig.est.n_rejected
    capfd.readouterr()
    send(rig, "observations", msg)
    assert rig.est.n_rejected == rejected + 1
    check_unchanged_or_taken(rig, "observations", msg, before)
    err = capfd.readouterr().err
    warnings = [line for line in err.splitlines() if "observation dropped" in line]
    assert len(warnings) == 1 and "[WARN]" in warnings[0]


def test_malformed_query_and_compliance_leave_the_model(rig):
    before = snapshot(rig)
    msg = create_cloud(Header(frame_id="roi"), {"node": np.array([3, 3], np.uint32), "fx": np.array([np.nan, 0.0]),
                                                "fy": np.zeros(2), "fz": np.zeros(2)})
    future = send(rig, "force_query", msg)
    assert future.exception() is not None                         # rejected, with an (empty) answer
    comp = compliance_to_cloud(Header(frame_id="roi"), Compliance(rig.roi.interface[1:], np.zeros((
        rig.roi.interface.size - 1, 3, 3))), rig.points)
    send(rig, "compliance", comp)
    check_unchanged_or_taken(rig, "compliance", comp, before)
    assert rig.srv.model is before[2]


def test_absurd_prescribed_displacement_is_rejected_not_fatal(rig, capfd):
    """1e300 m prescribed: beyond the plausibility bound (without it the float32 positions would overflow,
    see test_ros_hardening); both nodes answer empty."""
    before = snapshot(rig)
    capfd.readouterr()
    msg = query_to_cloud(Header(frame_id="roi"), "displacement", [[0.0, 0.0, 1e300]], nodes=[60])
    future = send(rig, "displacement_query", msg)                   # also waits for the scanner
    with pytest.raises(QueryRejected):
        future.result()
    err = capfd.readouterr().err
    assert "plausibility bound" in err and "no ground truth for query" in err
    assert rig.srv.model is before[2]


@st.composite
def raw_clouds(draw, n):
    """Arbitrary layouts: names, datatypes (also invalid), counts, offsets, steps, sizes, byte order."""
    fields, offset = [], 0
    for name in draw(st.lists(st.sampled_from(NAMES), max_size=9)):
        dt = draw(st.sampled_from([1, 2, 3, 4, 5, 6, 7, 8, 8, 7, 0, 9]))
        count = draw(st.sampled_from([1, 1, 1, 0, 2]))
        off = draw(st.one_of(st.just(offset), st.integers(0, 72)))
        fields.append(PointField(name=name, offset=off, datatype=dt, count=count))
        offset = off + SIZES.get(dt, 1) * max(count, 1)
    step = draw(st.one_of(st.just(offset), st.integers(0, 96)))
    width = draw(st.sampled_from([0, 1, 2, n - 1, n, n + 1]))
    height = draw(st.sampled_from([1, 1, 1, 0, 2]))
    size = draw(st.one_of(st.just(step * width * height), st.integers(0, 2048)))
    data = np.random.default_rng(draw(st.integers(0, 2**32 - 1))).bytes(size)
    msg = PointCloud2(header=Header(frame_id=draw(st.sampled_from(["roi"] * 4 + ["map", ""]))), height=height,
                      width=width, fields=fields, is_bigendian=draw(st.booleans()), point_step=step,
                      row_step=draw(st.one_of(st.just(step * width), st.integers(0, 9000))),
                      is_dense=draw(st.booleans()))
    msg.data = array.array("B", data)
    return msg


@st.composite
def plausible_clouds(draw, topic, points):
    """Valid layouts with the topic's field names (some dropped), random types, counts and values."""
    n = len(points)
    names = [f for f in TOPIC_FIELDS[topic] if draw(st.floats(0, 1)) < 0.95]
    q = draw(st.sampled_from([n, n, n - 1, 1, 3, 0]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    exact = draw(st.sampled_from([True, True, False]))
    perm = rng.permutation(n)[:q] if q <= n else rng.integers(0, n, q)
    special = np.array([np.nan, np.inf, -np.inf, 1e300, -0.0, 1e-300])
    fields, types = {}, {}
    for name in names:
        if name in "xyz" and exact:
            col = points[perm, "xyz".index(name)]
        elif name == "node":
            col = perm if exact else rng.integers(-2, n + 3, q)
        elif name == "manipulated":
            col = rng.integers(0, 3, q) if draw(st.booleans()) else (np.arange(q) == 0).astype(np.int64)
        else:
            col = rng.normal(scale=10.0 ** draw(st.integers(-6, 2)), size=q)
            if draw(st.booleans()) and q:
                col[rng.integers(0, q)] = draw(st.sampled_from(special))
        integer = name in ("node", "manipulated")
        kind = draw(st.sampled_from(["uint32"] * 12 + ["uint8", "int16", "float64"] if integer else
                                    ["float64"] * 8 + ["float32"] * 6 + ["uint32"]))
        if col.dtype.kind == "f" and kind[0] in "ui":
            col = np.nan_to_num(col).clip(0 if kind[0] == "u" else -2**15, 2**15 - 1).astype(np.int64)
        elif col.dtype.kind in "iu" and kind[0] == "u":
            col = np.abs(col)
        fields[name] = col
        types[name] = np.dtype(kind)
    if not fields:
        fields, types = {"junk": np.zeros(q)}, {}
    with np.errstate(over="ignore", invalid="ignore"):
        try:
            return create_cloud(Header(frame_id=draw(st.sampled_from(["roi"] * 9 + ["odom"]))), fields,
                                dtypes=types)
        except CloudError:
            return create_cloud(Header(frame_id="roi"), {k: np.zeros(q) for k in fields})


@pytest.mark.parametrize("topic", list(TOPIC_FIELDS))
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(data=st.data())
def test_fuzz_every_input_topic(rig, topic, data):
    n = len(rig.points)
    msg = data.draw(st.one_of(raw_clouds(n), plausible_clouds(topic, rig.points)))
    before = snapshot(rig)
    send(rig, topic, msg)
    check_unchanged_or_taken(rig, topic, msg, before)
    assert rig.srv.model is not None
