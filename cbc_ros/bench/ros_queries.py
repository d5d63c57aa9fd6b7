"""Contact-only queries through ROS, per executor: ``python -m cbc_ros.bench ros --scenario queries --out DIR
[--config phantom3d] [--executors single events] [--bench-executor events] [--duration S] [--queries Q]``.

For each executor (the server's parameter ``executor``; the bare echo spins in the same kind): the installed
``deformation_server`` with the scene's parameter file and ``boundary: bottom`` (a model at start-up, no
estimator needed; the answer path is the same as with an estimate), and the echo of :mod:`.ros` answering
every query with a ``contact`` cloud of the server's answer size (one point).  Queries are 0.5 N at the
skin node nearest the palpation point on ``contact_query``, answered from the response columns of the skin.

- round trip: ``--queries`` sequential contact queries to the server and to the echo, interleaved in blocks;
  median / p99, and the server's median over the echo's (target <= 1.5);
- sustained: contact queries at 1 kHz for ``--duration`` s: sent, received, lost, latency, the server's CPU
  (user + system from /proc over the soak, as a fraction of one core; target: nothing lost on <= 0.5 core);
- the echo's soak: the same 1 kHz for ``--duration`` s to the echo, its CPU per answer: the floor of a bare rclpy
  node taking the query and publishing an answer of the same size in the same executor (``--no-echo-soak``: skip);
- batches: ``--batch-queries`` sequential round trips of 100 cases in one message, contact-only and full fields.

Writes ``ros_queries.json`` to --out and prints a markdown table.  Loopback only (:func:`.ros.ros_env`).
"""
from __future__ import annotations

import os
import sys
import time

from .ros_load import _status
from .ros_rig import ECHO, Procs, Prober, cpu_seconds, round_trip, sequential, spin_until, sustained

TARGET_CPU = 0.5


def probe_node(params_file) -> tuple:
    """The ROI's skin node nearest the palpation point and the frame, from the parameter file."""
    import numpy as np

    from cbc_ros.core.scene.config import roi_from_config
    from cbc_ros.ros.runtime.params import read_params_file, scene_config
    p = read_params_file(params_file)
    roi = roi_from_config(scene_config(p), need_interface=False)
    skin = roi.classes["surface"]
    at = np.asarray(p["palpation_points"], float).reshape(-1, roi.dim)[0]
    best = skin[np.argmin(np.linalg.norm(roi.mesh.points[skin] - at, axis=1))]
    return int(best), p["frame_id"], roi.mesh.n_nodes


def contact_query(frame_id: str, node: int):
    """The contact query: 0.5 N down at ``node`` (stamp set per query by the Prober)."""
    from std_msgs.msg import Header

    from cbc_ros.ros.msgs.cases import cases_to_cloud
    return cases_to_cloud(Header(frame_id=frame_id), "force", [[0.0, 0.0, -0.5]], [node])


def batches(executor, node, frame_id: str, probe: int, count: int, q: int = 100) -> dict:
    """Sequential round trips of a batch of ``q`` force cases at the probe node: contact-only (``contact_query``)
    and full fields (``force_query`` -> ``deformation``, q ROI fields in one answer)."""
    import numpy as np
    from std_msgs.msg import Header

    from cbc_ros.ros.msgs.cases import cases_to_cloud
    from .ros_rig import stats_ms
    f = np.random.default_rng(0).normal(scale=0.2, size=(q, 3))
    out = {"cases": q}
    for name, topic, answer, tag in (("contact", "contact_query", "contact", 13),
                                     ("full", "force_query", "deformation", 14)):
        msg = cases_to_cloud(Header(frame_id=frame_id), "force", f, np.full(q, probe), case=np.arange(q))
        pr = Prober(node, topic, answer, frame_id, probe, tag, query=msg)
        spin_until(executor, pr.ready, 30)
        sequential(executor, pr, 3, timeout=5.0)            # warm-up
        pr.reset()
        lat = sequential(executor, pr, count, timeout=5.0)
        out[name] = {**stats_ms(lat), "rejected": pr.empty}
        node.destroy_publisher(pr.pub)
        node.destroy_subscription(pr.sub)
    return out


def one_executor(executor, node, kind, args, params, probe, frame_id, log_dir) -> dict:
    """Start the server and the echo in ``kind``, measure the round trip and the soak, stop them."""
    procs = Procs(log_dir)
    lib = args.install / "cbc_ros" / "lib" / "cbc_ros"
    res = {"executor": kind}
    t0 = time.monotonic()
    try:
        server = procs.start(f"deformation_server_{kind}", [str(lib / "deformation_server"), "--ros-args",
                             "--params-file", str(params), "-p", "boundary:=bottom", "-p", f"executor:={kind}",
                             "-p", "marker:=false"])
        echo_proc = procs.start(f"echo_{kind}", [sys.executable, "-c", ECHO, "1", "contact", kind])
        query = contact_query(frame_id, probe)
        srv = Prober(node, "contact_query", "contact", frame_id, probe, 11, query=query)
        echo = Prober(node, "echo_query", "echo_answer", frame_id, probe, 12, query=contact_query(frame_id, probe))
        if not spin_until(executor, lambda: srv.ready() and echo.ready(), 300):
            raise RuntimeError(f"server or echo not discovered (logs in {log_dir})")
        for pr in (srv, echo):
            deadline = time.monotonic() + 120                  # the first answers wait for matching
            while not sequential(executor, pr, 1, timeout=2.0):
                if time.monotonic() > deadline or server.poll() is not None:
                    raise RuntimeError(f"no answer from {pr.pub.topic_name} (logs in {log_dir})")
            sequential(executor, pr, args.warmup)
            pr.reset()
        res["ready_s"] = time.monotonic() - t0
        res["round_trip"] = round_trip(executor, srv, echo, args.queries)
        before = _status(executor, node, "deformation_server", spin_until).get("delivered", {}).get("contact_query", 0)
        cpu0 = cpu_seconds(server.pid)
        res["sustained"] = sustained(executor, srv, server.pid, args.duration)
        b = res["sustained"]
        b["server_cpu_total_s"] = cpu_seconds(server.pid) - cpu0
        info = _status(executor, node, "deformation_server", spin_until)
        b["server_delivered"] = info.get("delivered", {}).get("contact_query", 0) - before
        b["server_lost_counted"] = info.get("lost", {}).get("contact_query")        # single only
        b["server_cpu_ms_per_query"] = 1e3 * b["server_cpu_total_s"] / max(1, b["server_delivered"])
        res["sustained"]["met_cpu"] = bool(res["sustained"]["server_cpu_fraction"] <= TARGET_CPU)
        if getattr(args, "echo_soak", True):
            e = res["echo_sustained"] = sustained(executor, echo, echo_proc.pid, args.duration)
            e["echo_cpu_fraction"] = e.pop("server_cpu_fraction")
            e["echo_cpu_ms_per_message"] = 1e3 * e["echo_cpu_fraction"] * e["elapsed_s"] / max(1, e["received"])
        res["batch"] = batches(executor, node, frame_id, probe, args.batch_queries)
        for p in (srv, echo):
            node.destroy_publisher(p.pub)
            node.destroy_subscription(p.sub)
    finally:
        res["exit_codes"] = procs.stop()
    return res


def run(args) -> dict:
    """Every executor in turn, one after the other (never two servers at once)."""
    import rclpy
    from rclpy.node import Node

    from cbc_ros.ros.runtime.plumbing import make_executor

    from .ros_rig import ROOT, ros_env
    ros_env()
    args.install = getattr(args, "install", None) or ROOT / "install"
    share = args.install / "cbc_ros" / "share" / "cbc_ros" / "config"
    params = args.params_file or share / f"{args.config}.yaml"
    args.out.mkdir(parents=True, exist_ok=True)
    probe, frame_id, n = probe_node(params)
    res = {"params_file": params.name, "bench_executor": args.bench_executor, "roi_nodes": n, "probe_node": probe, "domain_id": os.environ["ROS_DOMAIN_ID"],
           "loadavg_start": os.getloadavg(), "runs": []}
    rclpy.init()
    node = Node("cbc_bench_ros_queries")
    executor = make_executor(args.bench_executor)            # the bench's own node: sends and times the queries
    executor.add_node(node)
    try:
        for kind in args.executors:
            res["runs"].append(one_executor(executor, node, kind, args, params, probe, frame_id, args.out))
    finally:
        node.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown()
        res["loadavg_end"] = os.getloadavg()
    return res


def table(res: dict) -> str:
    """Markdown table: one row per executor."""
    f = lambda v: "-" if v is None else f"{v:.3g}"  # noqa: E731
    lines = [f"ROI of {res['roi_nodes']} nodes ({res['params_file']}, boundary bottom, skin columns), contact-only "
             f"0.5 N at node {res['probe_node']}; the bench's node spins in {res['bench_executor']}; load average "
             f"{res['loadavg_start'][0]:.1f} at the start", "",
             "| executor | round trip server / echo median (p99), ms | ratio | 1 kHz: sent / taken in by the server / "
             "answers received / lost | soak latency median / p99, ms | server CPU (cores; ms per query taken in) | "
             "echo at 1 kHz: answers / CPU (cores; ms per answer) | "
             "batch of 100: contact-only / full fields, median (p99), ms | targets |", "|---|---|---|---|---|---|---|---|---|"]
    for r in res["runs"]:
        a, b = r["round_trip"], r["sustained"]
        met = a["met"] and b["met"] and b["met_cpu"]
        lines.append(f"| {r['executor']} | {f(a['server']['median_ms'])} / {f(a['echo']['median_ms'])} "
                     f"({f(a['server']['p99_ms'])} / {f(a['echo']['p99_ms'])}) | {a['ratio_median']:.2f} | "
                     f"{b['sent']} / {b['server_delivered']} / {b['received']} / {b['lost']} | "
                     f"{f(b['latency']['median_ms'])} / {f(b['latency']['p99_ms'])} | {b['server_cpu_fraction']:.2f}; "
                     f"{b['server_cpu_ms_per_query']:.3f} | {_echo_cell(r.get('echo_sustained'))} | "
                     f"{_batch_cell(r.get('batch'), f)} | "
                     f"{'met' if met else 'NOT met'} |")
    return "\n".join(lines)


def _echo_cell(e) -> str:
    if not e:
        return "-"
    return f"{e['received']} of {e['sent']} / {e['echo_cpu_fraction']:.2f}; {e['echo_cpu_ms_per_message']:.3f}"


def _batch_cell(batch, f) -> str:
    if not batch:
        return "-"
    c, u = batch["contact"], batch["full"]
    return f"{f(c['median_ms'])} ({f(c['p99_ms'])}) / {f(u['median_ms'])} ({f(u['p99_ms'])})"
