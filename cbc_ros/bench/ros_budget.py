"""The budget of one node: ``python -m cbc_ros.bench ros --scenario budget --out DIR [--config phantom3d]
[--soak 20] [--steps 6] [--resolution 1.2] [--searches NAME ...]``.

For each search, the largest rate (messages/s) at which a soak of ``--soak`` s loses nothing, found by a search
on a log scale: from a start rate, doubled after a soak that lost nothing or halved after one that lost
something until both are known, then geometric bisection (``sqrt(lo * hi)``) until ``hi / lo <= --resolution``
or ``--steps`` soaks are done.  The installed nodes (``deformation_server``, events executor, ``boundary: cbc``
serving an estimate of the scene's palpations; ``compliance_estimator``, single executor, ``persist`` on as
shipped (``--persist off``: nothing written), its state in a temporary directory) with the scene's parameter
file; the bench's own node sends on one schedule and counts in the EventsExecutor.

Searches (:data:`SEARCHES`):

- ``server_force``: ``force_query`` 0.5 N at the probe node, full ``deformation`` answer (every ROI node), the
  server alone;
- ``server_contact``: ``contact_query`` at the skin node under the palpation point, the ``contact`` answer;
- ``estimator_full``: full-field observation clouds (the scanner's palpation fields), the estimator alone;
- ``estimator_markers``: the same palpations seen by ``--markers`` marker points (the scanner's ``observe:
  markers`` layout; the estimator started with ``observe:=markers``);
- ``combined_50`` / ``combined_200``: force queries at the searched rate while the estimator takes observations
  at a fixed 50 / 200 per s (both nodes on the same cores; the server rebuilds its model from each estimate
  at most ``max_rebuild_rate`` times a second).

Nothing lost, per stream, over one soak: every query answered with points (sent == non-empty answers received
by the bench; none rejected), every observation taken in (sent == ``delivered`` - ``rejected`` in the
estimator's ``~/status``, ``lost`` 0).  The server's own queue losses are counted from outside (sent -
``delivered``): with its default ``executor: events`` its ``lost`` stays 0 (docs/interfaces.md).  A soak whose
sending fell behind the schedule by more than 5 % is a failure of the bench, marked ``bench_behind``.
Per soak: CPU of each node (user + system from /proc over the soak, in cores) and of the bench, latency of the
answers, the lag from the last observation to the estimate that includes it, load averages.  Writes
``ros_budget.json`` and ``ros_budget.md`` to --out.
"""
from __future__ import annotations

import heapq
import math
import os
import sys
import tempfile
import time
from pathlib import Path

from .ros_rig import ROOT, Procs, Prober, cpu_seconds, load_scene, ros_env, spin_until, stats_ms

#: name: (nodes it needs, query stream or None, observation layout or None, fixed observation rate, start rate)
SEARCHES = {
    "server_force": ("server", "force", None, None, 400.0),
    "server_contact": ("server", "contact", None, None, 800.0),
    "estimator_full": ("estimator", None, "full", None, 100.0),
    "estimator_markers": ("estimator_markers", None, "markers", None, 200.0),
    "combined_50": ("both", "force", "full", 50.0, 300.0),
    "combined_200": ("both", "force", "full", 200.0, 200.0),
}
BEHIND = 1.05          # a soak that took more than this times its duration to send: the bench fell behind
MIN_RATE, MAX_RATE = 5.0, 8000.0


class Status:
    """``~/status`` of a node, one client per node."""

    def __init__(self, node, executor):
        self.node, self.executor, self.clients = node, executor, {}

    def __call__(self, name: str) -> dict:
        import json

        from std_srvs.srv import Trigger
        client = self.clients.get(name) or self.clients.setdefault(name, self.node.create_client(Trigger,
                                                                                                  f"{name}/status"))
        if not spin_until(self.executor, client.service_is_ready, 20.0):
            raise RuntimeError(f"{name}/status is not available")
        for _ in range(3):
            future = client.call_async(Trigger.Request())
            if spin_until(self.executor, future.done, 5.0):
                return json.loads(future.result().message)
            client.remove_pending_request(future)
        raise RuntimeError(f"{name}/status does not answer")


def _get(status: dict, key: str, topic: str) -> int:
    return int(status.get(key, {}).get(topic, 0))


class ObsStream:
    """Observation clouds on ``observations``, stamped (tag, seq); the compliance stamped with the newest one
    the estimator took in tells when an observation is in an estimate."""

    def __init__(self, node, clouds: dict):
        from sensor_msgs.msg import PointCloud2

        from cbc_ros.ros.runtime.plumbing import LATCHED, RELIABLE
        self.layouts, self.pub = clouds, node.create_publisher(PointCloud2, "observations", RELIABLE)
        self.sub = node.create_subscription(PointCloud2, "compliance", self._on_compliance, LATCHED)
        self.newest, self.tag, self.seq, self.arrived = (0, 0), 0, 0, None
        self.use(next(iter(clouds)))

    def use(self, layout: str):
        """Send the clouds of ``layout`` ('full' or 'markers') from now on."""
        self.layout, self.clouds = layout, self.layouts[layout]

    def _on_compliance(self, msg):
        self.newest = max(self.newest, (msg.header.stamp.sec, msg.header.stamp.nanosec))
        self.arrived = time.perf_counter()

    def start(self, tag: int):
        self.tag, self.seq, self.arrived = tag, 0, None

    def send(self):
        cloud = self.clouds[self.seq % len(self.clouds)]
        cloud.header.stamp.sec, cloud.header.stamp.nanosec = self.tag, self.seq
        self.seq += 1
        self.pub.publish(cloud)

    def fitted(self, seq: int) -> bool:
        return self.newest >= (self.tag, seq)

    def ready(self) -> bool:
        return self.pub.get_subscription_count() > 0


class Rig:
    """The bench's node, its executor, the node processes and the messages."""

    def __init__(self, args):
        import rclpy
        from rclpy.node import Node

        from cbc_ros.ros.runtime.plumbing import make_executor

        from .ros_queries import contact_query, probe_node
        ros_env()
        self.args = args
        install = getattr(args, "install", None) or ROOT / "install"
        share = install / "cbc_ros" / "share" / "cbc_ros" / "config"
        self.lib = install / "cbc_ros" / "lib" / "cbc_ros"
        self.params = args.params_file or share / f"{args.config}.yaml"
        self.shipped = self.params.parent == share
        self.scene, self.p, self.fields = load_scene(self.params)
        self.probe = self.fields[0][1]
        self.skin_node, self.frame, _ = probe_node(self.params)
        self.state_dir = tempfile.TemporaryDirectory(prefix="cbc_budget_")
        self.procs, self.starts = {}, 0
        rclpy.init()
        self.node = Node("cbc_bench_ros_budget")
        self.executor = make_executor("events")
        self.executor.add_node(self.node)
        self.status = Status(self.node, self.executor)
        self.force = Prober(self.node, "force_query", "deformation", self.frame, self.probe, 0)
        self.contact = Prober(self.node, "contact_query", "contact", self.frame, self.skin_node, 0,
                              query=contact_query(self.frame, self.skin_node))
        self.obs = ObsStream(self.node, {"full": self._clouds(None), "markers": self._clouds(args.markers)})
        self.tag = 100

    def _clouds(self, markers):
        """One observation cloud per palpation field: full, or at the scanner's marker layout."""
        from std_msgs.msg import Header

        from cbc_ros.ros.msgs.observation_cloud import observation_to_cloud
        from cbc_ros.ros.nodes.scanner_node import scanner_layout
        points, out = self.scene.roi.mesh.points, []
        lay = None if markers is None else scanner_layout(self.scene.roi, "markers", [self.probe], markers, 0)
        for u, probe in self.fields:
            header = Header(frame_id=self.p["frame_id"])
            if lay is None:
                out.append(observation_to_cloud(header, points, u, [probe]))
            else:
                out.append(observation_to_cloud(header, points, lay.W @ u, [probe], lay))
        return out

    def next_tag(self) -> int:
        self.tag += 1
        return self.tag

    # -- processes ------------------------------------------------------------------------------------------

    def start(self, name: str, observe: str = "nodes"):
        """Start ``deformation_server`` or ``compliance_estimator`` (a fresh state file each time)."""
        self.starts += 1
        argv = [str(self.lib / name), "--ros-args", "--params-file", str(self.params)]
        if name == "compliance_estimator":
            state = Path(self.state_dir.name) / f"state_{self.starts}.json"
            argv += ["-p", f"state_file:={state}", "-p", f"observe:={observe}", "-p",
                     f"persist:={'true' if self.args.persist == 'on' else 'false'}"]
        else:
            argv += ["-p", "marker:=false"]
        procs = Procs(self.args.out)
        self.procs[name] = (procs, procs.start(f"{name}_{self.starts}", argv))
        return self.procs[name][1]

    def stop(self, name: str) -> dict:
        procs, _ = self.procs.pop(name)
        return procs.stop()

    def pid(self, name: str):
        return self.procs[name][1].pid if name in self.procs else None

    def seed(self, stream: ObsStream, count: int = 12, server: bool = True, timeout: float = 300.0) -> dict:
        """Observations at 20/s until the estimator has fitted them (padding basis and first fit: seconds in 3D);
        with ``server``, until the server serves that estimate."""
        if not spin_until(self.executor, stream.ready, 60):
            raise RuntimeError(f"compliance_estimator does not subscribe observations (logs in {self.args.out})")
        stream.start(self.next_tag())
        t0 = time.perf_counter()
        for k in range(count):
            spin_until(self.executor, lambda: time.perf_counter() >= t0 + 0.05 * k, 1.0)
            stream.send()
        if not spin_until(self.executor, lambda: stream.fitted(count - 1), timeout):
            raise RuntimeError(f"no estimate of the seed observations within {timeout:g} s (logs in {self.args.out})")
        out = {"estimate_s": time.perf_counter() - t0}
        if server:
            deadline = time.monotonic() + timeout
            while self.status("deformation_server").get("stamp") != [stream.tag, count - 1]:
                if time.monotonic() > deadline:
                    raise RuntimeError("the server does not serve the seed estimate")
                spin_until(self.executor, lambda: False, 0.2)
            out["served_s"] = time.perf_counter() - t0
        return out

    def prime(self, prober):
        """Discovery and a first answer (the server's first replies wait for matching)."""
        from .ros_rig import sequential
        if not spin_until(self.executor, prober.ready, 120):
            raise RuntimeError(f"{prober.pub.topic_name}: server not discovered (logs in {self.args.out})")
        prober.tag = prober.query.header.stamp.sec = self.next_tag()
        prober.reset()
        deadline = time.monotonic() + 120
        while not sequential(self.executor, prober, 1, timeout=2.0):
            if time.monotonic() > deadline:
                raise RuntimeError(f"no answer on {prober.sub.topic_name} (logs in {self.args.out})")
        sequential(self.executor, prober, 20)

    def close(self) -> dict:
        codes = {}
        for name in list(self.procs):
            codes.update(self.stop(name))
        self.node.destroy_node()
        self.executor.shutdown()
        import rclpy
        rclpy.try_shutdown()
        self.state_dir.cleanup()
        return codes


# -- one soak -------------------------------------------------------------------------------------------------

def soak(rig: Rig, query, q_rate, obs, o_rate, duration: float) -> dict:
    """Send ``query`` (a Prober, or None) at ``q_rate`` and ``obs`` (an ObsStream, or None) at ``o_rate`` on one
    schedule for ``duration`` s; wait for the answers and the estimate; the counts, CPU, latency, lag."""
    ex = rig.executor
    streams = []                                       # (rate, send, name)
    if query is not None:
        query.tag = query.query.header.stamp.sec = rig.next_tag()
        query.reset()
        streams.append((q_rate, query.send, "query"))
    if obs is not None:
        obs.start(rig.next_tag())
        streams.append((o_rate, obs.send, "observations"))
    names = {"server": "deformation_server", "estimator": "compliance_estimator"}
    running = {k: v for k, v in names.items() if v in rig.procs}
    before = {k: rig.status(v) for k, v in running.items()}
    counts = [int(round(duration * r)) for r, _, _ in streams]
    heap = [(0.0, i, 0) for i, c in enumerate(counts) if c]
    heapq.heapify(heap)
    load0 = os.getloadavg()
    cpu0 = {k: cpu_seconds(rig.pid(v)) for k, v in running.items()}
    own0, t0 = time.process_time(), time.perf_counter()
    while heap:
        due, i, k = heapq.heappop(heap)
        while (now := time.perf_counter()) < t0 + due:
            ex.spin_once(timeout_sec=t0 + due - now)
        streams[i][1]()
        if k + 1 < counts[i]:
            heapq.heappush(heap, ((k + 1) / streams[i][0], i, k + 1))
    elapsed = time.perf_counter() - t0
    window = max(elapsed, duration)
    cpu = {k: (cpu_seconds(rig.pid(v)) - cpu0[k]) / window for k, v in running.items()}
    cpu["bench"] = (time.process_time() - own0) / window
    t_end = time.perf_counter()
    res = {"duration_s": duration, "elapsed_s": elapsed, "loadavg_start": load0, "cpu_cores": cpu,
           "bench_behind": bool(elapsed > BEHIND * duration + 0.05)}
    ok = not res["bench_behind"]
    if query is not None:                              # every answer in, or none for 1 s
        last, quiet = -1, time.monotonic()
        while len(query.latency) < query.seq and time.monotonic() - quiet < 1.0:
            spin_until(ex, lambda: False, 0.05)
            if len(query.latency) != last:
                last, quiet = len(query.latency), time.monotonic()
    if obs is not None:                                # the last observation in an estimate (or 30 s)
        spin_until(ex, lambda: obs.fitted(obs.seq - 1), 30.0)
        res["last_observation_lag_s"] = (obs.arrived - t_end) if obs.fitted(obs.seq - 1) else None
    spin_until(ex, lambda: False, 0.3)                 # the nodes' queues empty before their status
    after = {k: rig.status(v) for k, v in running.items()}
    if query is not None:
        topic = query.pub.topic_name.lstrip("/")
        s0, s1 = before["server"], after["server"]
        delivered = _get(s1, "delivered", topic) - _get(s0, "delivered", topic)
        answered = len(query.latency)
        q = {"topic": topic, "rate_hz": q_rate, "sent": query.seq, "server_delivered": delivered,
             "server_queue_lost": query.seq - delivered,
             "server_lost_counted": _get(s1, "lost", topic) - _get(s0, "lost", topic),
             "answered": answered - query.empty, "rejected": query.empty, "no_answer": query.seq - answered,
             "out_of_order": query.out_of_order, "achieved_rate_hz": query.seq / elapsed,
             "latency": stats_ms(list(query.latency.values())),
             "server_cpu_ms_per_query": 1e3 * cpu.get("server", 0.0) * window / max(1, delivered)}
        q["lost"] = q["sent"] - q["answered"]
        q["ok"] = bool(q["lost"] == 0 and q["rejected"] == 0 and q["server_lost_counted"] == 0)
        res["query"], ok = q, ok and q["ok"]
    if obs is not None:
        s0, s1 = before["estimator"], after["estimator"]
        delivered = _get(s1, "delivered", "observations") - _get(s0, "delivered", "observations")
        rejected = int(s1.get("rejected", 0)) - int(s0.get("rejected", 0))
        o = {"rate_hz": o_rate, "sent": obs.seq, "delivered": delivered, "rejected": rejected,
             "taken_in": delivered - rejected,
             "lost_counted": _get(s1, "lost", "observations") - _get(s0, "lost", "observations"),
             "dropped_by_fit": int(s1.get("dropped", 0)) - int(s0.get("dropped", 0)),
             "achieved_rate_hz": obs.seq / elapsed, "last_observation_fitted": obs.fitted(obs.seq - 1),
             "estimator_cpu_ms_per_observation": 1e3 * cpu.get("estimator", 0.0) * window / max(1, delivered)}
        o["lost"] = o["sent"] - o["taken_in"]
        o["ok"] = bool(o["lost"] == 0 and o["lost_counted"] == 0 and o["rejected"] == 0)
        res["observations"], ok = o, ok and o["ok"]
    res["ok"] = bool(ok)
    spin_until(ex, lambda: False, rig.args.settle)     # let the machine settle before the next soak
    return res


# -- the search -----------------------------------------------------------------------------------------------

def search(step, start: float, steps: int, resolution: float, lo_bound=MIN_RATE, hi_bound=MAX_RATE,
           hopeless=None) -> dict:
    """Largest rate ``r`` with ``step(r)['ok']``: doubled from ``start`` after each pass, halved after each failure,
    until a pass and a failure bracket it, then geometric bisection; at most ``steps`` calls.  Every later rate
    lies between the largest pass and the smallest failure, so a soak that lost something at a rate below what
    the node sustains (the shared machine's load moved) lowers the answer, never raises it.  ``hopeless(res)``
    true for two failures in a row, before any pass, ends the search (``gave_up``): e.g. a fixed stream beside
    the searched one that loses whatever the searched rate."""
    history, rate, lo, hi = [], float(start), None, None
    gave_up = False
    for _ in range(steps):
        res = step(rate)
        res["rate_hz"] = rate
        history.append(res)
        if (hopeless is not None and lo is None and len(history) >= 2
                and all(not h["ok"] and hopeless(h) for h in history[-2:])):
            gave_up = True
            break
        if res["ok"]:
            lo = rate if lo is None else max(lo, rate)
        else:
            hi = rate if hi is None else min(hi, rate)
        if lo is not None and hi is not None:
            if hi / lo <= resolution:
                break
            rate = math.sqrt(lo * hi)
        elif hi is None:
            if rate >= hi_bound:
                break
            rate = min(2 * rate, hi_bound)
        else:
            if rate <= lo_bound:
                break
            rate = max(rate / 2, lo_bound)
        rate = float(f"{rate:.3g}")
    best = next((h for h in history if h["ok"] and h["rate_hz"] == lo), None)
    return {"sustained_hz": lo, "first_failure_hz": hi, "at_sustained": best, "steps": history, "gave_up": gave_up}


def run_search(rig: Rig, name: str) -> dict:
    _, q_kind, o_kind, o_rate, start = SEARCHES[name]
    query = {"force": rig.force, "contact": rig.contact, None: None}[q_kind]
    obs = rig.obs if o_kind else None
    if obs is not None:
        obs.use(o_kind)
    a = rig.args
    if query is not None:
        step = lambda r: soak(rig, query, r, obs, o_rate, a.soak)  # noqa: E731
    else:
        step = lambda r: soak(rig, None, None, obs, r, a.soak)     # noqa: E731
    t0 = time.monotonic()
    # combined: when the queries lose nothing and the fixed observation stream loses anyway, fewer queries
    # will not save it (two such soaks in a row end the search)
    hopeless = (lambda h: h["query"]["ok"] and not h["observations"]["ok"]) if query is not None and obs else None
    res = search(step, a.start.get(name, start), a.steps, a.resolution, hopeless=hopeless)
    res.update({"search": name, "fixed_observation_rate_hz": o_rate, "wall_s": time.monotonic() - t0})
    print(f"{name}: {res['sustained_hz']} /s sustained, first failure {res['first_failure_hz']} /s "
          f"({len(res['steps'])} soaks, {res['wall_s']:.0f} s)", flush=True)
    return res


def phases(names) -> list:
    """The searches grouped by the processes they need, in the order they run."""
    order = ["server", "estimator", "estimator_markers", "both"]
    return [(ph, [n for n in names if SEARCHES[n][0] == ph]) for ph in order if any(SEARCHES[n][0] == ph
                                                                                   for n in names)]


def run(args) -> dict:
    """Every phase: start its nodes (seed an estimate), run its searches, stop its nodes."""
    args.out.mkdir(parents=True, exist_ok=True)
    rig = Rig(args)
    res = {"params_file": f"config/{rig.params.name}" if rig.shipped else rig.params.name,
           "roi_nodes": rig.scene.roi.mesh.n_nodes, "probe_node": rig.probe, "contact_node": rig.skin_node,
           "markers": args.markers, "persist": args.persist, "soak_s": args.soak, "steps": args.steps,
           "resolution": args.resolution,
           "domain_id": os.environ["ROS_DOMAIN_ID"], "bench_executor": "events", "cpus": os.cpu_count(),
           "loadavg_start": os.getloadavg(), "searches": {}, "seeds": {}, "exit_codes": {}}
    try:
        for phase, names in phases(args.searches):
            if phase in ("server", "both"):
                rig.start("compliance_estimator")
                rig.start("deformation_server")
                rig.obs.use("full")
                res["seeds"][phase] = rig.seed(rig.obs)
                rig.prime(rig.force)
                if phase == "server":
                    rig.prime(rig.contact)
                    res["exit_codes"].update(rig.stop("compliance_estimator"))       # the server alone
            else:
                rig.start("compliance_estimator", "markers" if phase == "estimator_markers" else "nodes")
                rig.obs.use("markers" if phase == "estimator_markers" else "full")
                res["seeds"][phase] = rig.seed(rig.obs, server=False)
            for name in names:
                res["searches"][name] = run_search(rig, name)
            for proc in list(rig.procs):
                res["exit_codes"].update(rig.stop(proc))
    finally:
        res["exit_codes"].update(rig.close())
        res["loadavg_end"] = os.getloadavg()
    return res


# -- output ---------------------------------------------------------------------------------------------------

LABELS = {"server_force": "server alone: force_query, full deformation answer",
          "server_contact": "server alone: contact_query, contact answer",
          "estimator_full": "estimator alone: full-field observations",
          "estimator_markers": "estimator alone: marker observations",
          "combined_50": "combined: force_query with 50 observations/s",
          "combined_200": "combined: force_query with 200 observations/s"}


def _f(v, fmt=".3g"):
    return "-" if v is None else format(v, fmt)


def _cpu(step) -> str:
    c = step["cpu_cores"]
    return " / ".join(_f(c.get(k), ".2f") for k in ("server", "estimator", "bench"))


def table(res: dict) -> str:
    """Markdown: the sustained rates, then every soak."""
    lines = [f"ROI of {res['roi_nodes']} nodes ({res['params_file']}); estimator persist {res.get('persist', 'on')}; "
             f"soaks of {res['soak_s']:g} s, at most "
             f"{res['steps']} per search, bisection to a ratio of {res['resolution']:g}; {res['cpus']} cores; load "
             f"average {' / '.join(f'{x:.2f}' for x in res['loadavg_start'])} at the start, "
             f"{' / '.join(f'{x:.2f}' for x in res['loadavg_end'])} at the end", "",
             "| search | sustained: nothing lost (/s) | first rate that lost (/s) | at the sustained rate: CPU server "
             "/ estimator / bench (cores) | CPU per message (ms) | latency median / p99 (ms) or last observation's "
             "lag (s) | load average (1 min) |", "|---|---|---|---|---|---|---|"]
    for name, s in res["searches"].items():
        b = s["at_sustained"]
        if b is None:
            why = " (the observations lost, the queries not)" if s.get("gave_up") else ""
            lines.append(f"| {LABELS.get(name, name)} | none down to {s['steps'][-1]['rate_hz']:g}{why} | "
                         f"{_f(s['first_failure_hz'])} | - | - | - | - |")
            continue
        per, lat = [], []
        if "query" in b:
            per.append(f"{b['query']['server_cpu_ms_per_query']:.3f} (server)")
            lat.append(f"{_f(b['query']['latency']['median_ms'])} / {_f(b['query']['latency']['p99_ms'])} ms")
        if "observations" in b:
            per.append(f"{b['observations']['estimator_cpu_ms_per_observation']:.3f} (estimator)")
            lat.append(f"{_f(b.get('last_observation_lag_s'))} s")
        lines.append(f"| {LABELS.get(name, name)} | {s['sustained_hz']:g} | {_f(s['first_failure_hz'])} | {_cpu(b)} | "
                     f"{'; '.join(per)} | {'; '.join(lat)} | {b['loadavg_start'][0]:.2f} |")
    lines += ["", "Every soak (rate; sent / lost per stream; lost: not answered with points, or not taken in):", "",
              "| search | rate (/s) | queries: sent / server took in / answered / lost | observations: sent / taken in "
              "/ lost (counted by the estimator); last one's lag to its estimate | CPU server / estimator / bench | "
              "load average (1 min) | nothing lost |", "|---|---|---|---|---|---|---|"]
    for name, s in res["searches"].items():
        for h in s["steps"]:
            q, o = h.get("query"), h.get("observations")
            qc = f"{q['sent']} / {q['server_delivered']} / {q['answered']} / {q['lost']}" if q else "-"
            lag = h.get("last_observation_lag_s")
            oc = (f"{o['sent']} / {o['taken_in']} / {o['lost']} ({o['lost_counted']}); "
                  f"{'over 30 s' if lag is None else f'{lag:.1f} s'}") if o else "-"
            flag = "yes" if h["ok"] else ("no (bench behind)" if h["bench_behind"] else "no")
            lines.append(f"| {name} | {h['rate_hz']:g} | {qc} | {oc} | {_cpu(h)} | {h['loadavg_start'][0]:.2f} | "
                         f"{flag} |")
    return "\n".join(lines)


def add_arguments(parser) -> None:
    """The budget scenario's options of ``python -m cbc_ros.bench ros``."""
    parser.add_argument("--soak", type=float, default=20.0, help="scenario budget: seconds per soak (>= 20 for "
                        "figures; less only for a smoke run)")
    parser.add_argument("--steps", type=int, default=6, help="scenario budget: at most this many soaks per search")
    parser.add_argument("--resolution", type=float, default=1.2, help="scenario budget: stop when the failing "
                        "rate is at most this times the sustained one")
    parser.add_argument("--searches", nargs="+", default=list(SEARCHES), choices=list(SEARCHES),
                        help="scenario budget: which searches (default all)")
    parser.add_argument("--start", nargs="+", default=[], metavar="NAME=RATE",
                        help="scenario budget: start rates of searches (default: " +
                        ", ".join(f"{k}={v[4]:g}" for k, v in SEARCHES.items()) + ")")
    parser.add_argument("--markers", type=int, default=30, help="scenario budget: marker points of "
                        "estimator_markers (the scanner's default)")
    parser.add_argument("--settle", type=float, default=2.0, help="scenario budget: seconds idle after each soak")
    parser.add_argument("--persist", choices=("on", "off"), default="on", help="scenario budget: the estimator's "
                        "persist (on, as shipped: a journal append per observation, a save per fit; state in a "
                        "temporary directory)")


def main(args, argv) -> int:
    """``--scenario budget``: run, write ros_budget.json and ros_budget.md, print the table."""
    import json
    args.start = {k: float(v) for k, v in (s.split("=", 1) for s in args.start)}
    res = run(args)
    res["command"] = command(argv)
    (args.out / "ros_budget.json").write_text(json.dumps(res, indent=2) + "\n")
    text = table(res)
    (args.out / "ros_budget.md").write_text(f"# Budget of one node\n\n`{res['command']}`\n\n{text}\n")
    print(text)
    return 0


def command(argv) -> str:
    """The command line as run, with the value of --out (and --params-file) given as their file names only."""
    argv = list(argv if argv is not None else sys.argv[1:])
    for i, a in enumerate(argv[:-1]):
        if a == "--out":
            argv[i + 1] = "DIR"
        elif a == "--params-file":
            argv[i + 1] = Path(argv[i + 1]).name
    return "python -m cbc_ros.bench ros " + " ".join(argv)


__all__ = ["SEARCHES", "add_arguments", "command", "main", "run", "search", "soak", "table"]
