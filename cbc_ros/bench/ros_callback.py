"""The server's contact-query callback in process, without DDS traffic: ``python -m cbc_ros.bench ros --scenario
callback --out DIR [--config phantom3d_fine] [--calls N] [--profile]``.

Builds ``deformation_server`` in this process (the scene's parameter file, ``boundary: bottom``, skin columns,
``executor: events``) and calls its ``contact_query`` subscription callback (the LossMeter wrapper included)
with a prebuilt query, as rclpy hands it over (a PointCloud2 after a CDR round trip: 0.5 N at the skin node
under the palpation point).  Times per call, CPU (process time) and wall:

- ``callback``: the whole callback, its ``publish`` of the answer included (rclpy's conversion of the answer to
  C and its serialization, or the bytes as they are, and the RMW's write, to no subscriber); the callback gets
  what its subscription takes: the CDR bytes (a raw subscription, the server's ``contact_query``) or the message;
- ``ours``: the same with ``publish`` a no-op: what the package's Python costs (parse, checks, answer, pack);
- ``publish``: rclpy's publish of the answer alone;
- ``take``: rclpy's share on the receiving side that a callback never sees, approximated by
  ``deserialize_message`` of the query's CDR bytes (the conversion a typed take makes).

With ``--profile``: the cProfile table of ``ours`` (top functions by own time) in ``ros_callback.md``.
Writes ``ros_callback.json`` and ``ros_callback.md`` to --out.
"""
from __future__ import annotations

import cProfile
import io
import json
import os
import pstats
import time


def _timed(fn, calls: int, warm: int = 200) -> dict:
    for _ in range(warm):
        fn()
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(calls):
        fn()
    return {"calls": calls, "wall_ms": 1e3 * (time.perf_counter() - w0) / calls,
            "cpu_ms": 1e3 * (time.process_time() - c0) / calls}


def run(args) -> dict:
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import PointCloud2

    from cbc_ros.ros.nodes.server_node import DeformationServer
    from cbc_ros.ros.runtime.params import read_params_file

    from .ros_queries import contact_query, probe_node
    from .ros_rig import ROOT, ros_env
    ros_env()
    share = ROOT / "install" / "cbc_ros" / "share" / "cbc_ros" / "config"
    params = args.params_file or share / f"{args.config}.yaml"
    p = read_params_file(params)
    p.update({"boundary": "bottom", "marker": False, "executor": "events"})
    ctx = Context()
    rclpy.init(context=ctx)
    res = {"params_file": params.name, "loadavg_start": os.getloadavg()}
    try:
        srv = DeformationServer(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in p.items()])
        probe, frame, n = probe_node(params)
        raw = serialize_message(contact_query(frame, probe))
        msg = deserialize_message(raw, PointCloud2)
        sub = next(s for s in srv.subscriptions if s.topic_name.endswith("contact_query"))
        callback, given = sub.callback, raw if sub.raw else msg       # what rclpy hands the callback
        res["raw_subscription"] = bool(sub.raw)
        pub, sent = srv._contact_pub, []
        publish = pub.publish
        res.update({"roi_nodes": n, "probe_node": probe, "received_before": srv.n_received})
        res["callback"] = _timed(lambda: callback(given), args.calls)
        pub.publish = sent.append
        callback(given)
        answer = sent[-1]
        pub.publish = lambda m: None
        res["ours"] = _timed(lambda: callback(given), args.calls)
        res["publish"] = _timed(lambda: publish(answer), args.calls)
        res["take"] = _timed(lambda: deserialize_message(raw, PointCloud2), args.calls)
        res["rejected"] = srv.n_rejected
        res["answer_points"] = (deserialize_message(answer, PointCloud2) if isinstance(answer, bytes) else answer).width
        res["answer_as_bytes"] = isinstance(answer, bytes)
        if args.profile:
            prof = cProfile.Profile()
            prof.enable()
            for _ in range(args.calls):
                callback(given)
            prof.disable()
            out = io.StringIO()
            pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(20)
            res["profile"] = "\n".join(line.replace(str(ROOT) + "/", "") for line in out.getvalue().splitlines()
                                       if line.strip() and not line.startswith("   Ordered"))
        pub.publish = publish
        srv.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
        res["loadavg_end"] = os.getloadavg()
    return res


def table(res: dict) -> str:
    rows = [("the whole callback (publish included)", res["callback"]), ("ours: publish a no-op", res["ours"]),
            ("rclpy publish of the answer alone", res["publish"]),
            ("rclpy deserialization of the query (a typed take's conversion)", res["take"])]
    lines = [f"ROI of {res['roi_nodes']} nodes ({res['params_file']}), contact-only 0.5 N at node {res['probe_node']}; "
             f"the callback takes {'CDR bytes' if res.get('raw_subscription') else 'the message'} and publishes "
             f"{'bytes' if res.get('answer_as_bytes') else 'a message'}; load average {res['loadavg_start'][0]:.2f} "
             f"at the start, {res['loadavg_end'][0]:.2f} at the end", "",
             "| per call | CPU (ms) | wall (ms) |", "|---|---|---|"]
    lines += [f"| {name} | {r['cpu_ms']:.4f} | {r['wall_ms']:.4f} |" for name, r in rows]
    if res.get("profile"):
        lines += ["", "```", res["profile"], "```"]
    return "\n".join(lines)


def main(args, argv) -> int:
    from .ros_budget import command
    args.out.mkdir(parents=True, exist_ok=True)
    res = run(args)
    res["command"] = command(argv)
    (args.out / "ros_callback.json").write_text(json.dumps(res, indent=2) + "\n")
    text = table(res)
    (args.out / "ros_callback.md").write_text(f"# The server's contact-query callback in process\n\n"
                                              f"`{res['command']}`\n\n{text}\n")
    print(text)
    return 0
