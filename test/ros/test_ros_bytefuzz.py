"""Byte-level fuzz of every subscribed topic: raw PointCloud2 fields and serialized CDR bytes mutated at random
(not only valid layouts; a fifth of them published as the raw bytes, valid CDR or not), 10,000 messages against
the running estimator, server and scanner.

For each message: it is processed within a bounded time, the process' memory stays bounded, the nodes stay
alive (a callback that raised would end the spin), and the estimate and the model are unchanged unless the
node's own parser accepts the message (then it was taken in, as any valid one).

``CBC_BYTEFUZZ_N`` sets the number of messages (docs/robustness.md gives the larger runs); the figures of a run
(messages per topic, undecodable ones, rejections, the slowest round per message, RSS growth) are printed
(``pytest -s``) and, with ``CBC_BYTEFUZZ_REPORT=FILE``, written to FILE as JSON."""
from __future__ import annotations

import array
import json
import math
import os
import time

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from cbc_ros.core.cbc.compliance import Compliance
from cbc_ros.core.cbc.estimators import ObservationError
from cbc_ros.core.observations.layout import make_layout, random_markers
from cbc_ros.ros.msgs.cases import cases_from_cloud, cases_to_cloud
from cbc_ros.ros.msgs.compliance_cloud import compliance_from_cloud, compliance_to_cloud
from cbc_ros.ros.msgs.observation_cloud import observation_from_cloud, observation_to_cloud
from cbc_ros.ros.msgs.point_cloud import CloudError
from cbc_ros.ros.msgs.queries import query_to_cloud
from cbc_ros.ros.msgs.rules import observation_stamp
from cbc_ros.ros.nodes.estimator_node import ComplianceEstimator
from cbc_ros.ros.nodes.scanner_node import PhantomScanner
from cbc_ros.ros.nodes.server_node import DeformationServer
from cbc_ros.ros.runtime.plumbing import LATCHED, RELIABLE
from ros_harness import SMALL, Harness

N_MESSAGES = int(os.environ.get("CBC_BYTEFUZZ_N", 10_000))
PER_MESSAGE_S = 2.0                      # the budget of one message (they take milliseconds)
RSS_GROWTH = 300 * 2**20                 # bytes the process may grow by over the whole run
U32 = 2**32 - 1
RAW_FRACTION = 0.2                       # messages published as raw (mutated) CDR bytes
COMPLIANCE_BURST = 10                    # compliance messages per round, sent one at a time
EXTREMES = (0, 1, 2, 3, 7, 8, 28, 255, 256, 65535, 65536, 2**31 - 1, 2**31, U32 - 1, U32)


def rss() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def bases(points, roi):
    """One valid message per layout of every topic."""
    h = Header(frame_id="roi")
    u = np.random.default_rng(0).normal(scale=1e-4, size=points.shape)
    comp = Compliance(roi.interface, np.eye(3) * 150.0 * np.ones((roi.interface.size, 1, 1)), "diag")
    rng = np.random.default_rng(1)
    markers = make_layout(roi.mesh, np.r_[5, np.full(6, -1)], np.r_[points[[5]], random_markers(roi.mesh, 6, rng)])
    partial = observation_to_cloud(h, points, markers.W @ u, [5], markers, np.full(markers.k, 1e-5))
    return {"observations": [observation_to_cloud(h, points, u, [5]), partial],
            "compliance": [compliance_to_cloud(h, comp, points)],
            "force_query": [query_to_cloud(h, "force", [[0, 0, -0.01]], nodes=[60]),
                            query_to_cloud(h, "force", [[0, 0, -0.01], [0.001, 0, 0]], points=points[[60, 61]])],
            "displacement_query": [query_to_cloud(h, "displacement", [[0, 0, -1e-4]], nodes=[60]),
                                   query_to_cloud(h, "displacement", [[0, 0, -1e-4]], points=points[[60]])],
            # the server takes these as bytes: a one-point force (its fast path, contact_wire) and the general path's
            "contact_query": [cases_to_cloud(h, "force", [[0, 0, -0.01]], [60]),
                              cases_to_cloud(h, "force", [[0, 0, -0.01], [0.001, 0, 0]], [60, 61], case=[0, 1]),
                              cases_to_cloud(h, "displacement", [[0, 0, -1e-4]], [60])]}


def _int(rng, current):
    pick = rng.integers(4)
    if pick == 0:
        return int(rng.choice(EXTREMES))
    if pick == 1:
        return int(min(max(current + rng.integers(-9, 10), 0), U32))
    return int(rng.integers(0, 2**32, dtype=np.uint64)) if pick == 2 else int(current * rng.integers(0, 5)) % 2**32


_NAMES = ["junk", "node", "x", "y", "z", "ux", "fx", "dx", "kxx", "manipulated", "sigma", "thickness", "group",
          "weight"]


def _name(rng, names):
    pick = rng.integers(5)
    if pick == 0:
        return ""
    if pick == 1:
        return "x" * int(rng.choice([1, 255, 256, 257, 5000]))
    if pick == 2:
        return f"{_pick(rng, names)}_{rng.integers(0, 40000)}"
    return _pick(rng, names)


def _pick(rng, names):
    i = int(rng.integers(len(names) + len(_NAMES)))
    return names[i] if i < len(names) else _NAMES[i - len(names)]


def mutate_fields(rng, msg):
    fields = [PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in msg.fields]
    names = [f.name for f in fields]
    kind = rng.integers(9)
    if kind == 0 and fields:
        f = fields[rng.integers(len(fields))]
        setattr(f, str(rng.choice(["offset", "count"])), _int(rng, f.count))
    elif kind == 1 and fields:
        fields[rng.integers(len(fields))].datatype = int(rng.integers(0, 256))
    elif kind == 2 and fields:
        fields[rng.integers(len(fields))].name = _name(rng, names)
    elif kind == 3 and fields:
        fields.pop(rng.integers(len(fields)))
    elif kind == 4 and fields:
        fields.append(fields[rng.integers(len(fields))])
    elif kind == 5:                                              # many fields: beyond the caps, or not
        many = int(rng.choice([1, 10, 100, 1100]))
        offsets, types = rng.integers(0, 2**16, many), rng.integers(0, 10, many)
        fields += [PointField(name=f"f{i}", offset=int(o), datatype=int(t), count=1)
                   for i, (o, t) in enumerate(zip(offsets, types))]
        fields[-1].name, fields[-1].count = _name(rng, names), _int(rng, 1)
    elif kind == 6:
        fields = []
    else:
        for key in rng.choice(["width", "height", "point_step", "row_step"], size=rng.integers(1, 3)):
            setattr(msg, str(key), _int(rng, getattr(msg, str(key))))
    msg.fields = fields


def mutate_data(rng, msg):
    data = np.frombuffer(bytes(msg.data), np.uint8).copy()
    kind = rng.integers(5)
    if kind == 0:
        data = data[:rng.integers(0, data.size + 1)]
    elif kind == 1:
        data = np.concatenate([data, rng.integers(0, 256, rng.integers(1, 64), dtype=np.uint8)])
    elif kind == 2 and data.size:
        data[rng.integers(0, data.size, rng.integers(1, 9))] = rng.choice([0, 0x7F, 0x80, 0xF0, 0xFF])
    elif kind == 3 and data.size >= 8:                       # NaN, Inf, huge, tiny float64 patterns
        at = rng.integers(0, data.size - 7)
        value = rng.choice([np.nan, np.inf, -np.inf, 1e300, 1e154, 1e-320, 3.5e38, -0.0])
        data[at:at + 8] = np.frombuffer(np.float64(value).tobytes(), np.uint8)
    else:
        msg.is_bigendian = not msg.is_bigendian
    msg.data = array.array("B", data.tobytes())


def cdr_bytes(rng, msg) -> bytes:
    """The serialized message with a few bytes changed (or cut short)."""
    raw = bytearray(serialize_message(msg))
    for _ in range(rng.integers(1, 5)):
        i = int(rng.integers(0, len(raw)))
        raw[i] = int(rng.integers(0, 256)) if rng.random() < 0.7 else raw[i] ^ (1 << int(rng.integers(8)))
    if rng.random() < 0.1:
        raw = raw[:rng.integers(0, len(raw))]
    return bytes(raw)


def decode(raw: bytes):
    """The message DDS would hand to the callback, or None when the CDR stream does not deserialize."""
    try:
        return deserialize_message(raw, PointCloud2)
    except Exception:  # noqa: BLE001  (an invalid CDR stream never reaches a callback)
        return None


def mutate_cdr(rng, msg):
    """The message after a round trip through mutated CDR bytes; None when they no longer deserialize."""
    return decode(cdr_bytes(rng, msg))


def fuzzed(rng, base):
    msg = deserialize_message(serialize_message(base), PointCloud2)          # a deep copy
    for _ in range(rng.integers(1, 4)):
        step = rng.integers(3)
        if step == 0:
            mutate_fields(rng, msg)
        elif step == 1:
            mutate_data(rng, msg)
        else:
            msg = mutate_cdr(rng, msg) or msg
    return msg


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    h = Harness()
    r = type("Rig", (), {})()
    r.h = h
    r.est = h.add(ComplianceEstimator, SMALL, state_file=str(tmp_path_factory.mktemp("bytefuzz") / "s.json"))
    r.srv = h.add(DeformationServer, SMALL)
    r.scanner = h.add(PhantomScanner, SMALL)
    node = h.plain_node("bytefuzzer")
    r.pubs = {t: node.create_publisher(PointCloud2, t, LATCHED if t == "compliance" else RELIABLE)
              for t in ("observations", "compliance", "force_query", "displacement_query", "contact_query")}
    r.truth_pubs = {t: node.create_publisher(PointCloud2, f"ground_truth/{t}", RELIABLE)   # the scanner's own
                    for t in ("force_query", "displacement_query")}
    for p in [*r.pubs.values(), *r.truth_pubs.values()]:
        h.wait_matched(p)
    yield r
    h.close()


def _accepted(rig, topic, msg) -> bool:
    """Whether the node's own parser takes ``msg`` (the oracle for a changed estimate or model)."""
    try:
        if topic == "observations":
            observation_stamp(msg.header)                # a stamp before the epoch is refused (issue 24)
            obs = observation_from_cloud(msg, rig.est.roi, rig.srv.locator.nodes, "roi", 1e-6)
            rig.est.bounds.check_displacements(obs.u)
            rig.est.estimator.admit(obs)               # the paper's fit (SMALL): full fields only
        else:
            compliance_from_cloud(msg, rig.srv.roi, rig.srv.locator.nodes, "roi", 1e-6, "diag", allow_empty=True)
        return True
    except (CloudError, ObservationError):
        return False


def _fast_agrees(rig, raw: bytes) -> None:
    """What the server's fast path reads from contact query bytes (and would answer: a ROI node, finite values),
    the general parser reads too."""
    got = rig.srv._wire.query(raw)
    if got is None or got[1] >= rig.srv.roi.mesh.n_nodes or not all(math.isfinite(v) for v in got[2]):
        return                                    # left to the general path by the server itself
    cases = cases_from_cloud(deserialize_message(raw, PointCloud2), rig.srv.roi, rig.srv.locator, "roi", 1e-6,
                             rig.srv.snap, "force")
    assert cases.node.tolist() == [got[1]] and cases.values[0].tolist() == list(got[2]), (got, cases)
    FAST_TAKEN[0] += 1


def _settle(rig, latest, srv_received):
    """After accepted observations: spin until the server has handled the estimate they brought (taken, or
    refused if its model cannot be built), unless their fit was dropped."""
    assert rig.est.wait_idle(10)
    if rig.est.latest is latest:                  # no new estimate (the fit failed and was rolled back)
        return
    assert rig.h.spin_until(lambda: rig.srv.n_received > srv_received and rig.srv.wait_idle(0), 10), \
        (rig.est.latest[1], rig.srv.model and rig.srv.model.stamp)


def _publish(rig, topic, payload):
    rig.pubs[topic].publish(payload)
    if topic in rig.truth_pubs:
        rig.truth_pubs[topic].publish(payload)


UNDECODABLE = {}                         # topic -> raw messages sent that DDS cannot deserialize
FAST_TAKEN = [0]                         # contact query bytes the server's fast path reads (and the general path)
RAW_TOPICS = {"contact_query"}           # subscribed as bytes: undecodable ones reach the callback (and are rejected)


def _send(rig, rng, base, topic, n, k0, taken):
    """Publish ``n`` fuzzed messages on ``topic`` (one at a time on the depth-1 compliance topic) and spin until
    the node processed them all; returns whether the node's parser accepts any of them."""
    node = rig.est if topic == "observations" else rig.srv
    start, expected = node.n_received, 0
    for i in range(n):
        msg = fuzzed(rng, base[topic][rng.integers(len(base[topic]))])
        msg.header.stamp.sec, msg.header.stamp.nanosec = 1000 + k0 + i, 0
        payload = msg
        if rng.random() < RAW_FRACTION:          # the bytes themselves on the wire, valid CDR or not
            payload = cdr_bytes(rng, msg)
            msg = decode(payload)
        if msg is None:                          # DDS drops it before any callback: nothing to wait for
            _publish(rig, topic, payload)
            UNDECODABLE[topic] = UNDECODABLE.get(topic, 0) + 1
            expected += topic in RAW_TOPICS      # unless the node takes the bytes: then it rejects them
            continue
        expected += 1
        taken = taken or (not topic.endswith("query") and _accepted(rig, topic, msg))
        if topic in RAW_TOPICS:
            _fast_agrees(rig, payload if isinstance(payload, bytes) else serialize_message(payload))
        before = node.n_received
        _publish(rig, topic, payload)
        if topic == "compliance":               # a depth-1 topic: the newest sample replaces an unread one
            assert rig.h.spin_until(lambda: node.n_received > before, PER_MESSAGE_S), f"message {k0 + i}: {msg}"
    assert rig.h.spin_until(lambda: node.n_received - start >= expected, n * PER_MESSAGE_S), \
        f"{topic}, messages {k0}..{k0 + n}: {node.n_received - start} of {expected} processed"
    assert node.wait_idle(n * PER_MESSAGE_S)
    # none was overwritten in a subscription's queue: the only gaps are the undecodable ones DDS dropped
    assert node.meter.lost.get(topic, 0) <= UNDECODABLE.get(topic, 0)
    return taken


def test_bytefuzz_every_subscribed_topic(rig):
    """Rounds of BURST messages per topic (the subscriptions' queues hold 100): each round is processed within
    PER_MESSAGE_S per message, and a round none of whose messages the parsers accept changes nothing."""
    rng = np.random.default_rng(12)
    base = bases(rig.srv.roi.mesh.points, rig.srv.roi)
    sizes = {"observations": 25, "compliance": COMPLIANCE_BURST, "force_query": 25,
             "displacement_query": 25, "contact_query": 25}
    rss0, worst, sent, k, t_start = rss(), 0.0, dict.fromkeys(base, 0), 0, time.monotonic()
    while k < N_MESSAGES:
        t0, n_obs, latest, srv_received = (time.monotonic(), rig.est.estimator.n_observations, rig.est.latest,
                                           rig.srv.n_received)
        if _send(rig, rng, base, "observations", sizes["observations"], k, False):
            _settle(rig, latest, srv_received)    # taken in: its estimate reaches the server first
        else:
            assert rig.est.estimator.n_observations == n_obs, f"round from message {k} changed the estimate"
        k += sizes["observations"]
        model, taken = rig.srv.model, False
        for topic in ("compliance", "force_query", "displacement_query", "contact_query"):
            taken = _send(rig, rng, base, topic, sizes[topic], k, taken)
            k += sizes[topic]
        if not taken:
            assert rig.srv.model is model, f"round up to message {k} changed the model"
        worst = max(worst, (time.monotonic() - t0) / sum(sizes.values()))
        assert rss() - rss0 < RSS_GROWTH, f"round up to message {k}: RSS grew by {(rss() - rss0) / 2**20:.0f} MiB"
        for t in sent:
            sent[t] += sizes[t]
    queries = sum(sent[t] - UNDECODABLE.get(t, 0) for t in ("force_query", "displacement_query"))
    assert rig.h.spin_until(lambda: rig.scanner.n_received >= queries, 60)
    assert sum(sent.values()) >= N_MESSAGES and worst < PER_MESSAGE_S
    report(rig, sent, worst, rss() - rss0, time.monotonic() - t_start)


def report(rig, sent, worst, growth, wall):
    """The run's figures: printed, and written to ``$CBC_BYTEFUZZ_REPORT`` when set."""
    figures = {"messages": sum(sent.values()), "per_topic": sent, "undecodable": dict(UNDECODABLE),
               "estimator": {"received": rig.est.n_received, "rejected": rig.est.n_rejected,
                             "observations_taken_in": rig.est.estimator.n_observations,
                             "lost_counted": dict(rig.est.meter.lost)},
               "server": {"received": rig.srv.n_received, "rejected": rig.srv.n_rejected,
                          "model_version": rig.srv.model.version if rig.srv.model else 0,
                          "lost_counted": dict(rig.srv.meter.lost)},
               "contact_fast_path": FAST_TAKEN[0], "scanner_received": rig.scanner.n_received, "slowest_round_s_per_message": worst,
               "rss_growth_mib": growth / 2**20, "wall_s": wall}
    print("byte fuzz:", json.dumps(figures))
    if os.environ.get("CBC_BYTEFUZZ_REPORT"):
        with open(os.environ["CBC_BYTEFUZZ_REPORT"], "w") as fh:
            json.dump(figures, fh, indent=2)
