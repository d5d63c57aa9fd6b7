"""Combined load for ``python -m cbc_ros.bench ros``: observations at 200/s while force queries run at 1 kHz.

Both streams go out on one schedule from the bench's own node; the server answers queries while the
estimator, beside it on the same cores, takes the observations in and fits.  Per topic: sent, received
(the node's callback ran: ``delivered`` in its ``~/status``), answered / rejected (queries: answers with
points / empty answers; observations: taken in / rejected), ``lost_counted`` (what the node itself counted as
lost in its subscription queue: ``lost`` in its status; 0 for a server on its default executor ``events``, which
cannot count them, so its losses show as unaccounted) and ``unaccounted`` (sent but neither received nor
counted lost: DDS dropped it where the node cannot see, e.g. in the bench's own writer).
"""
from __future__ import annotations

import json
import time


def _status(executor, node, name, spin_until) -> dict:
    from std_srvs.srv import Trigger
    client = node.create_client(Trigger, f"{name}/status")
    if not spin_until(executor, client.service_is_ready, 10.0):
        return {}
    for _ in range(3):
        future = client.call_async(Trigger.Request())
        if spin_until(executor, future.done, 5.0):
            return json.loads(future.result().message)
        client.remove_pending_request(future)
    return {}


def _delta(after: dict, before: dict, key: str, topic: str) -> int:
    return int(after.get(key, {}).get(topic, 0)) - int(before.get(key, {}).get(topic, 0))


def combined(executor, node, prober, scene, p, fields, spin_until, duration, obs_rate=200.0,
             query_rate=1000.0, tag=4) -> dict:
    """Run both streams for ``duration`` s; the per-topic counts (module docstring)."""
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header

    from cbc_ros.ros.msgs.observation_cloud import observation_to_cloud
    from cbc_ros.ros.runtime.plumbing import RELIABLE
    pub = node.create_publisher(PointCloud2, "observations", RELIABLE)
    if not spin_until(executor, lambda: pub.get_subscription_count() > 0, 30.0):
        raise RuntimeError("compliance_estimator does not subscribe observations")
    points = scene.roi.mesh.points
    clouds = []
    for k, (u, probe) in enumerate(fields):
        header = Header(frame_id=p["frame_id"])
        header.stamp.sec = tag
        clouds.append(observation_to_cloud(header, points, u, [probe]))
    est0 = _status(executor, node, "compliance_estimator", spin_until)
    srv0 = _status(executor, node, "deformation_server", spin_until)
    prober.reset()
    n_q, n_o = int(duration * query_rate), int(duration * obs_rate)
    events = sorted([(k / query_rate, 0) for k in range(n_q)] + [(k / obs_rate, 1) for k in range(n_o)])
    t0, sent_obs = time.perf_counter(), 0
    for due, kind in events:
        while (now := time.perf_counter()) < t0 + due:
            executor.spin_once(timeout_sec=t0 + due - now)
        if kind == 0:
            prober.send()
        else:
            cloud = clouds[sent_obs % len(clouds)]
            cloud.header.stamp.nanosec = sent_obs
            pub.publish(cloud)
            sent_obs += 1
    elapsed = time.perf_counter() - t0
    spin_until(executor, lambda: len(prober.latency) >= prober.seq, 10.0)
    est1 = _status(executor, node, "compliance_estimator", spin_until)
    srv1 = _status(executor, node, "deformation_server", spin_until)
    q_recv, q_lost = _delta(srv1, srv0, "delivered", "force_query"), _delta(srv1, srv0, "lost", "force_query")
    o_recv, o_lost = _delta(est1, est0, "delivered", "observations"), _delta(est1, est0, "lost", "observations")
    o_rej = int(est1.get("rejected", 0)) - int(est0.get("rejected", 0))
    answered = len(prober.latency)
    return {"duration_s": duration, "elapsed_s": elapsed,
            "force_query": {"rate_hz": query_rate, "sent": prober.seq, "received": q_recv,
                            "answered": answered - prober.empty, "rejected": prober.empty,
                            "no_answer": prober.seq - answered, "lost_counted": q_lost,
                            "unaccounted": prober.seq - q_recv - q_lost},
            "observations": {"rate_hz": obs_rate, "sent": sent_obs, "received": o_recv,
                             "answered": o_recv - o_rej, "rejected": o_rej, "lost_counted": o_lost,
                             "unaccounted": sent_obs - o_recv - o_lost,
                             "fits_dropped": int(est1.get("dropped", 0)) - int(est0.get("dropped", 0))},
            "met": bool(prober.seq == answered and q_lost == 0 and o_lost == 0 and sent_obs == o_recv)}


def rows(res: dict) -> list:
    """Rows for the bench's markdown table."""
    c = res.get("combined")
    if not c:
        return []
    out = []
    for topic in ("observations", "force_query"):
        t = c[topic]
        out.append((f"combined {c['duration_s']:g} s, {topic} at {t['rate_hz']:.0f}/s: sent / received / answered / "
                    "rejected / lost (counted) / unaccounted",
                    f"{t['sent']} / {t['received']} / {t['answered']} / {t['rejected']} / {t['lost_counted']} / "
                    f"{t['unaccounted']}", "met" if c["met"] else "NOT met"))
    return out
