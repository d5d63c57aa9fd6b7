"""Through ROS: ``python -m cbc_ros.bench ros --out DIR [--duration S] [--queries Q] [--obs-seconds S]``.

One run, out of process, on loopback (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a ``ROS_DOMAIN_ID``
of the run's own are set when missing): the installed ``deformation_server`` and ``compliance_estimator``
with the scene's parameter file, and a bare rclpy echo node (a small python subprocess, :mod:`.ros_rig`).

- estimator: in process, the core estimator's ``update`` and ``estimate`` time per observation; through
  ROS, observation clouds (the scanner's ``observation_to_cloud`` of full-model palpations) at 100 Hz: how
  many arrive (estimator status), and the lag from an observation to the compliance stamped with it
  (the estimator fits a burst once, so a fit slower than 10 ms is no backlog: target met when every
  observation arrives and the last one is in an estimate within two intervals between estimates).
- round trip: ``force_query`` -> ``deformation`` (matched by stamp) against the echo node, which answers
  every query with a cloud of the server's answer layout and size (ROI nodes x fields); Q sequential
  queries each, interleaved in blocks so machine load affects both alike.  Target: median <= 1.5 x echo.
- sustained: queries at 1 kHz for ``--duration`` s; sent / answered / out of order, latency, the server's
  VmRSS at the start and at the end.
- combined (:mod:`.ros_load`): observations at 200/s while queries run at 1 kHz for ``--combined-seconds``
  s; per topic sent / received / answered / rejected / lost (as the nodes count it) / unaccounted.
Writes ``ros.json`` to --out and prints a markdown table.  Every process is stopped with SIGINT.
``--scenario queries``: contact-only queries at 1 kHz per server executor instead (:mod:`.ros_queries`).
``--scenario budget``: the largest rates each node sustains with nothing lost, searched (:mod:`.ros_budget`).
``--scenario callback``: the server's contact-query callback in process, without DDS (:mod:`.ros_callback`).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from .ros_rig import (ECHO, ROOT, Procs, Prober, load_scene, ros_env, round_trip, sequential, spin_until, stats_ms,
                      sustained)


def estimator_in_process(scene, p, fields, count=200, fits=5) -> dict:
    """Core estimator (the node's kind and model): update time per observation, time of one fit."""
    from cbc_ros.ros.runtime import state
    est = state.make_estimator(p.get("estimator", "output_error"), scene.roi, p.get("model", "diag"),
                               p.get("alpha", 0.0))
    upd, fit = [], []
    for k in range(count):
        u, probe = fields[k % len(fields)]
        t = time.perf_counter()
        est.update(u, [probe])
        upd.append(time.perf_counter() - t)
    for _ in range(fits):
        t = time.perf_counter()
        comp = est.estimate()
        fit.append(time.perf_counter() - t)
    return comp, {"estimator": p.get("estimator", "output_error"), "model": p.get("model", "diag"),
            "update": stats_ms(upd), "estimate": stats_ms(fit)}


def server_compute(scene, p, comp, probe, count=300) -> dict:
    """In process, the server's work per force query: parse, ROI solve, pack the answer (medians, ms)."""
    from std_msgs.msg import Header

    from cbc_ros.core.cbc.roi import RoiSolver
    from cbc_ros.core.fem.locate import Locator
    from cbc_ros.ros.msgs.queries import DeformationPacker, forces_from_cloud, query_to_cloud
    solver, locator = RoiSolver(scene.roi, comp), Locator(scene.roi.mesh)
    packer = DeformationPacker(scene.roi.mesh.points)
    header = Header(frame_id=p["frame_id"])
    msg = query_to_cloud(header, "force", [[0.0, 0.0, 0.5]], nodes=[probe])
    times = {"parse": [], "solve": [], "pack": []}
    for _ in range(count):
        t0 = time.perf_counter()
        f = forces_from_cloud(msg, scene.roi, locator, p["frame_id"], p["position_tolerance"])
        t1 = time.perf_counter()
        u = solver.solve(forces=f)
        t2 = time.perf_counter()
        packer.pack(header, u)
        t3 = time.perf_counter()
        for k, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2)):
            times[k].append(dt)
    return {f"{k}_ms": float(np.median(v)) * 1e3 for k, v in times.items()}


def estimator_through_ros(executor, node, scene, p, fields, seconds, rate=100.0, tag=3) -> dict:
    """Observations at ``rate`` Hz; arrivals, compliance lag (s) and whether the last one is fitted."""
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header
    from std_srvs.srv import Trigger

    from cbc_ros.ros.runtime.plumbing import LATCHED, RELIABLE
    from cbc_ros.ros.msgs.observation_cloud import observation_to_cloud
    sent, lags, arrivals = {}, [], []
    pub = node.create_publisher(PointCloud2, "observations", RELIABLE)

    def on_compliance(msg):
        seq = msg.header.stamp.nanosec
        if msg.header.stamp.sec == tag and seq in sent:
            arrivals.append(time.perf_counter())
            lags.append((seq, arrivals[-1] - sent[seq]))
    node.create_subscription(PointCloud2, "compliance", on_compliance, LATCHED)
    status = node.create_client(Trigger, "compliance_estimator/status")
    if not spin_until(executor, lambda: pub.get_subscription_count() > 0 and status.service_is_ready(), 60):
        raise RuntimeError("compliance_estimator did not come up (see its log)")
    n, period, points = int(seconds * rate), 1.0 / rate, scene.roi.mesh.points
    t0 = time.perf_counter()
    for k in range(n):
        spin_until(executor, lambda: time.perf_counter() >= t0 + k * period, 1.0)
        u, probe = fields[k % len(fields)]
        header = Header(frame_id=p["frame_id"])
        header.stamp.sec, header.stamp.nanosec = tag, k
        sent[k] = time.perf_counter()
        pub.publish(observation_to_cloud(header, points, u, [probe]))
    achieved = n / (time.perf_counter() - t0)
    caught_up = spin_until(executor, lambda: bool(lags) and lags[-1][0] == n - 1, 30.0)
    future = status.call_async(Trigger.Request())
    spin_until(executor, future.done, 10.0)
    info = json.loads(future.result().message) if future.done() else {}
    lag = np.array([t for _, t in lags])
    third = max(1, lag.size // 3)
    first, last = (float(np.median(lag[:third])), float(np.median(lag[-third:]))) if lag.size else (None, None)
    fit_interval = float(np.max(np.diff(arrivals))) if len(arrivals) > 1 else None
    # No backlog: the last observation is fitted within two fit intervals (the fit running, then its own).
    drained = caught_up and (fit_interval is None or lag[-1] <= 2 * fit_interval + 0.05)
    ok = bool(drained and info.get("received") == n and info.get("rejected") == 0)
    return {"rate_hz": rate, "achieved_rate_hz": achieved, "sent": n, "received": info.get("received"),
            "rejected": info.get("rejected"), "n_observations": info.get("n_observations"),
            "compliance_messages": len(lags), "observations_per_fit": n / max(1, len(lags)),
            "lag": stats_ms(lag), "lag_first_third_ms": first and first * 1e3,
            "lag_last_third_ms": last and last * 1e3, "last_observation_fitted": caught_up,
            "last_lag_ms": float(lag[-1]) * 1e3 if lag.size else None,
            "max_fit_interval_ms": fit_interval and fit_interval * 1e3, "met": ok}


def wait_model(executor, node, stamp, timeout=60.0) -> dict:
    """Poll the server's status until it serves the compliance with ``stamp`` (its rebuilds are done)."""
    from std_srvs.srv import Trigger
    client, info = node.create_client(Trigger, "deformation_server/status"), {}
    deadline = time.monotonic() + timeout
    while info.get("stamp") != stamp and time.monotonic() < deadline:
        if not spin_until(executor, client.service_is_ready, 10.0):
            break
        future = client.call_async(Trigger.Request())
        if spin_until(executor, future.done, 10.0):
            info = json.loads(future.result().message)
        spin_until(executor, lambda: False, 0.1)
    if info.get("stamp") != stamp:
        raise RuntimeError(f"the server does not serve the estimate {stamp} (status {info})")
    return info


def table(res: dict) -> str:
    """Markdown table of the figures."""
    a, b, c, ci = res["round_trip"], res["sustained"], res["estimator_ros"], res["estimator_core"]
    f = lambda v: "-" if v is None else f"{v:.3g}"  # noqa: E731
    rows = [
        ("round trip, server (median / p99)", f"{f(a['server']['median_ms'])} / {f(a['server']['p99_ms'])} ms", ""),
        ("round trip, echo (median / p99)", f"{f(a['echo']['median_ms'])} / {f(a['echo']['p99_ms'])} ms", ""),
        ("server's own work in process: parse / solve / pack", " / ".join(
            f"{res['server_compute'][k + '_ms']:.3g}" for k in ("parse", "solve", "pack")) + " ms", ""),
        ("server / echo median", f"{a['ratio_median']:.2f} x", "met" if a["met"] else "NOT met"),
        (f"{b['rate_hz']:.0f} Hz for {b['duration_s']:g} s: sent / answered / out of order",
         f"{b['sent']} / {b['received']} / {b['out_of_order']}", "met" if b["met"] else "NOT met"),
        ("sustained latency (median / p99)", f"{f(b['latency']['median_ms'])} / {f(b['latency']['p99_ms'])} ms", ""),
        ("sustained CPU per query: server / bench (ms; x rate = fraction of a core)",
         f"{b['server_cpu_fraction'] * 1e3 / b['rate_hz']:.2f} / {b['bench_cpu_fraction'] * 1e3 / b['rate_hz']:.2f} ms",
         f"load average {res['loadavg_start'][0]:.1f} at the start"),
        ("server VmRSS start / end", f"{b['vmrss_kib_start'] / 1024:.1f} / {b['vmrss_kib_end'] / 1024:.1f} MiB",
         "no growth" if b["vmrss_kib_end"] <= 1.05 * b["vmrss_kib_start"] else "grew"),
        (f"estimator ({ci['estimator']}, {ci['model']}): update per observation (median)",
         f"{f(ci['update']['median_ms'])} ms", ""),
        ("estimator: one fit (estimate, median)", f"{f(ci['estimate']['median_ms'])} ms", ""),
        (f"{c['rate_hz']:.0f} obs/s: sent / received / rejected", f"{c['sent']} / {c['received']} / {c['rejected']}",
         "met" if c["met"] else "NOT met"),
        ("compliance lag (median / p99; first / last third median)",
         f"{f(c['lag']['median_ms'])} / {f(c['lag']['p99_ms'])} ms; {f(c['lag_first_third_ms'])} / "
         f"{f(c['lag_last_third_ms'])} ms", f"{c['observations_per_fit']:.1f} obs per fit"),
        ("last observation's lag / longest interval between estimates",
         f"{f(c['last_lag_ms'])} / {f(c['max_fit_interval_ms'])} ms", "lag <= 2 intervals: no backlog"),
    ]
    from .ros_load import rows as load_rows
    rows += load_rows(res)
    lines = ["| figure | value | target |", "|---|---|---|"] + [f"| {r} | {v} | {t} |" for r, v, t in rows]
    return "\n".join(lines)


def run(args) -> dict:
    """Start the nodes, measure (c), (a), (b), stop everything; the figures."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    ros_env()
    share = ROOT / "install" / "cbc_ros" / "share" / "cbc_ros" / "config"
    lib = ROOT / "install" / "cbc_ros" / "lib" / "cbc_ros"
    params = args.params_file or share / f"{args.config}.yaml"
    args.out.mkdir(parents=True, exist_ok=True)
    procs = Procs(args.out)
    ros_args = ["--ros-args", "--params-file", str(params)]
    rclpy.init()
    shipped = params.parent == share                   # results name a shipped file by its package path only
    node, res = Node("cbc_bench_ros"), {"params_file": f"config/{params.name}" if shipped else params.name,
                                        "domain_id": os.environ["ROS_DOMAIN_ID"]}
    res["loadavg_start"] = os.getloadavg()
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        server = procs.start("deformation_server", [str(lib / "deformation_server")] + ros_args)
        procs.start("compliance_estimator", [str(lib / "compliance_estimator")] + ros_args + ["-p", "persist:=false"])
        scene, p, fields = load_scene(params)
        procs.start("echo", [sys.executable, "-c", ECHO, str(scene.roi.mesh.n_nodes)])
        res["roi_nodes"] = scene.roi.mesh.n_nodes
        comp, res["estimator_core"] = estimator_in_process(scene, p, fields, fits=args.fits)
        res["server_compute"] = server_compute(scene, p, comp, fields[0][1])
        res["estimator_ros"] = estimator_through_ros(executor, node, scene, p, fields, args.obs_seconds)
        res["server_model"] = wait_model(executor, node, [3, res["estimator_ros"]["sent"] - 1])
        probe = fields[0][1]
        srv = Prober(node, "force_query", "deformation", p["frame_id"], probe, 1)
        echo = Prober(node, "echo_query", "echo_answer", p["frame_id"], probe, 2)
        if not spin_until(executor, lambda: srv.ready() and echo.ready(), 60):
            raise RuntimeError("server or echo not discovered (see the logs in --out)")
        for pr in (srv, echo):
            sequential(executor, pr, args.warmup)
            pr.reset()
        res["round_trip"] = round_trip(executor, srv, echo, args.queries)
        res["sustained"] = sustained(executor, srv, server.pid, args.duration)
        if args.combined_seconds > 0:
            from .ros_load import combined
            res["combined"] = combined(executor, node, srv, scene, p, fields, spin_until, args.combined_seconds)
    finally:
        node.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown()
        res["exit_codes"] = procs.stop()
        res["loadavg_end"] = os.getloadavg()
    return res


def main(argv=None) -> int:
    """Command-line entry: run the benchmark, print the table, write ros.json to --out."""
    parser = argparse.ArgumentParser(prog="python -m cbc_ros.bench ros", description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, type=Path, help="directory for ros.json and the node logs")
    parser.add_argument("--config", help="parameter file in share/cbc_ros/config (no .yaml; default pelvis, "
                        "scenario budget phantom3d)")
    parser.add_argument("--params-file", type=Path, help="a parameter file of one scene instead of --config")
    parser.add_argument("--queries", type=int, default=1000, help="sequential round trips each (server, echo)")
    parser.add_argument("--warmup", type=int, default=100, help="round trips first, not counted")
    parser.add_argument("--duration", type=float, help="seconds of 1 kHz queries (default 60; scenario queries 15)")
    parser.add_argument("--obs-seconds", type=float, default=10.0, help="seconds of 100 Hz observations")
    parser.add_argument("--fits", type=int, default=5, help="in-process estimator fits timed")
    parser.add_argument("--combined-seconds", type=float, default=30.0,
                        help="seconds of 200/s observations with 1 kHz queries together (0: skip)")
    parser.add_argument("--scenario", choices=("all", "queries", "budget", "callback"), default="all",
                        help="all: the figures above; queries: contact-only queries per executor (.ros_queries); "
                        "budget: the rates a node sustains with nothing lost (.ros_budget); callback: the server's "
                        "contact-query callback in process (.ros_callback)")
    parser.add_argument("--executors", nargs="+", default=["single", "events"], choices=("single", "events"),
                        help="scenario queries: the server's executors measured, one after the other")
    parser.add_argument("--batch-queries", type=int, default=50,
                        help="scenario queries: sequential round trips of a batch of 100 cases, each kind")
    parser.add_argument("--no-echo-soak", dest="echo_soak", action="store_false",
                        help="scenario queries: skip the echo's own 1 kHz soak (its CPU per answer)")
    parser.add_argument("--bench-executor", default="events", choices=("single", "events"),
                        help="scenario queries: the executor of the bench's own node")
    parser.add_argument("--calls", type=int, default=5000, help="scenario callback: calls timed per figure")
    parser.add_argument("--profile", action="store_true", help="scenario callback: a cProfile table too")
    from . import ros_budget
    ros_budget.add_arguments(parser)
    args = parser.parse_args(argv)
    args.config = args.config or {"budget": "phantom3d", "callback": "phantom3d_fine"}.get(args.scenario, "pelvis")
    if args.scenario == "budget":
        return ros_budget.main(args, argv)
    if args.scenario == "callback":
        from . import ros_callback
        return ros_callback.main(args, argv)
    if args.scenario == "queries":
        from . import ros_queries
        args.duration = 15.0 if args.duration is None else args.duration
        res = ros_queries.run(args)
        res["command"] = ros_budget.command(argv)      # --out as DIR: no absolute path in a committed result
        (args.out / "ros_queries.json").write_text(json.dumps(res, indent=2) + "\n")
        print(ros_queries.table(res))
        return 0
    args.duration = 60.0 if args.duration is None else args.duration
    res = run(args)
    (args.out / "ros.json").write_text(json.dumps(res, indent=2) + "\n")
    print(table(res))
    return 0
