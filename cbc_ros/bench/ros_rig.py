"""The rig of the ROS benchmarks (:mod:`.ros`, :mod:`.ros_queries`, :mod:`.ros_budget`): loopback environment, the
scene's palpation fields, child processes, the bare echo node, the query prober and the round-trip and
sustained-rate measurements."""
from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
ECHO = r"""
import faulthandler, signal, sys, rclpy
faulthandler.register(signal.SIGUSR1)        # the bench asks for a traceback before killing a hung echo
from rclpy.node import Node
from rclpy.executors import ExternalShutdownException
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
import numpy as np
from cbc_ros.ros.msgs.queries import deformation_to_cloud
from cbc_ros.ros.runtime.plumbing import RELIABLE
rclpy.init()
node = Node("bench_echo")
n, layout = int(sys.argv[1]), sys.argv[2] if len(sys.argv) > 2 else "deformation"
if layout == "contact":                      # the contact answer's layout, n points
    from cbc_ros.core.cbc.cases import LoadCases
    from cbc_ros.ros.msgs.cases import contact_to_cloud
    zero = np.zeros(n, np.int64)
    answer = contact_to_cloud(Header(frame_id="echo"), LoadCases("force", zero, np.zeros((n, 3)), zero, 1),
                              np.zeros((n, 3)))
else:
    answer = deformation_to_cloud(Header(frame_id="echo"), np.zeros((n, 3)), np.zeros((n, 3)))
pub = node.create_publisher(PointCloud2, "echo_answer", RELIABLE)
def on_query(msg):
    answer.header.stamp = msg.header.stamp
    pub.publish(answer)
node.create_subscription(PointCloud2, "echo_query", on_query, RELIABLE)
from cbc_ros.ros.runtime.plumbing import make_executor
executor = make_executor(sys.argv[3] if len(sys.argv) > 3 else "single")
executor.add_node(node)
try:
    while rclpy.ok():                        # spin_once: rclpy 7.1.6's EventsExecutor.spin() ran no callback here
        executor.spin_once(timeout_sec=0.1)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
finally:
    node.destroy_node()
    rclpy.try_shutdown()
"""


def ros_env() -> dict:
    """os.environ with loopback discovery and a domain id of this run (set when missing)."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 100 + 1))
    return dict(os.environ)


class Procs:
    """Child processes, each stopped with SIGINT (then SIGKILL after a grace period) by ``stop``."""

    def __init__(self, log_dir: Path):
        self.log_dir, self.procs = log_dir, {}

    def start(self, name, argv):
        with open(self.log_dir / f"{name}.log", "w") as log:     # the child keeps its own descriptor
            self.procs[name] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=ros_env())
        return self.procs[name]

    def stop(self, grace: float = 15.0) -> dict:
        """SIGINT every child; their exit codes (a child still running after ``grace`` s is killed: -9)."""
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        codes, deadline = {}, time.monotonic() + grace
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                if name == "echo":
                    p.send_signal(signal.SIGUSR1)      # its traceback goes to echo.log
                    time.sleep(0.5)
                p.kill()
                codes[name] = p.wait()
        return codes


def load_scene(params_file: Path):
    """The scene, the parameters and the scanner's palpation fields (ROI displacements, probe node)."""
    from cbc_ros.core.scene.config import scene_from_config
    from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
    from cbc_ros.ros.runtime.params import read_params_file, scene_config
    from cbc_ros.core.scene.interactions import scan_directions
    from cbc_ros.ros.nodes.scanner_node import probe_nodes
    p = read_params_file(params_file)
    scene = scene_from_config(scene_config(p))
    solver = LinearSolver(scene.K_full, node_dofs(scene.fixed, scene.dim), points=scene.full.points)
    fields = []
    for probe in probe_nodes(scene, p["palpation_points"]):
        for direction in scan_directions(p.get("palpation_directions", "grid"), scene.dim, p["palpation_grid"],
                                         scene.roi.up):                           # as the scanner scans
            value = p["palpation_magnitude"] * direction
            u = solver.solve(extra_dofs=node_dofs([probe], scene.dim), extra_values=value)[0]
            fields.append((u.reshape(-1, scene.dim)[scene.sub.node_map], int(scene.sub.full_to_sub[probe])))
    return scene, p, fields


def vmrss_kib(pid: int) -> int:
    """Resident set size of ``pid`` in KiB (/proc/<pid>/status VmRSS)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for pid {pid}")


def stats_ms(seconds) -> dict:
    """Median, p99 and max of latencies given in seconds, in ms."""
    a = np.asarray(seconds, float) * 1e3
    if a.size == 0:
        return {"n": 0, "median_ms": None, "p99_ms": None, "max_ms": None}
    return {"n": int(a.size), "median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max())}


class Prober:
    """Publishes query clouds with stamp (tag, seq) and times the answers matched by stamp."""

    def __init__(self, node, query_topic, answer_topic, frame_id, probe_node, tag, query=None):
        from sensor_msgs.msg import PointCloud2
        from std_msgs.msg import Header

        from cbc_ros.ros.msgs.queries import query_to_cloud
        from cbc_ros.ros.runtime.plumbing import RELIABLE
        self.pub = node.create_publisher(PointCloud2, query_topic, RELIABLE)
        self.sub = node.create_subscription(PointCloud2, answer_topic, self._on_answer, RELIABLE)
        self.tag = tag
        # The same query every time (0.5 N at the probe node): built once, only the stamp changes.
        self.query = query if query is not None else \
            query_to_cloud(Header(frame_id=frame_id), "force", [[0.0, 0.0, 0.5]], nodes=[probe_node])
        self.query.header.stamp.sec = tag
        self.reset()

    def reset(self):
        """Forget every query sent and answer seen."""
        self.sent, self.latency, self.seq, self.last = {}, {}, 0, -1
        self.out_of_order = self.empty = self.duplicates = 0

    def ready(self) -> bool:
        return self.pub.get_subscription_count() > 0 and self.sub.get_publisher_count() > 0

    def send(self) -> int:
        """Publish the query with stamp (tag, next seq); returns the seq."""
        seq, self.seq = self.seq, self.seq + 1
        self.query.header.stamp.nanosec = seq
        self.sent[seq] = time.perf_counter()
        self.pub.publish(self.query)
        return seq

    def _on_answer(self, msg):
        t = time.perf_counter()
        seq = msg.header.stamp.nanosec
        if msg.header.stamp.sec != self.tag or seq not in self.sent:
            return
        if seq in self.latency:
            self.duplicates += 1
            return
        self.latency[seq] = t - self.sent[seq]
        self.empty += msg.width == 0
        self.out_of_order += seq < self.last
        self.last = max(self.last, seq)


def spin_until(executor, cond, timeout):
    """Spin until ``cond()`` or the deadline; returns ``cond()``."""
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.005)
    return bool(cond())


def sequential(executor, prober, count, timeout=1.0) -> list:
    """``count`` queries, each sent after the previous answer; their latencies (s)."""
    out = []
    for _ in range(count):
        seq = prober.send()
        if spin_until(executor, lambda: seq in prober.latency, timeout):
            out.append(prober.latency[seq])
    return out


def round_trip(executor, server, echo, queries, block=10) -> dict:
    """Sequential round trips of the server and the echo, interleaved in blocks of ``block`` (about 10 ms:
    short against the load swings of a shared machine, so that they fall on both sides alike)."""
    lat = {"server": [], "echo": []}
    for start in range(0, queries, block):
        for name, p in (("server", server), ("echo", echo)):
            lat[name] += sequential(executor, p, min(block, queries - start))
    s, e = stats_ms(lat["server"]), stats_ms(lat["echo"])
    ratio = s["median_ms"] / e["median_ms"]
    return {"server": s, "echo": e, "ratio_median": ratio, "target_ratio": 1.5, "met": bool(ratio <= 1.5),
            "rejected": server.empty}


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of ``pid`` (s) from /proc/<pid>/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def sustained(executor, prober, pid, duration, rate=1000.0) -> dict:
    """``duration * rate`` queries, query k due at k / rate s (a late one goes out at once, so the schedule
    catches up); counts, latency, CPU, server VmRSS start/end."""
    prober.reset()
    count, period = int(round(duration * rate)), 1.0 / rate
    rss0, cpu0, own0, t0 = vmrss_kib(pid), cpu_seconds(pid), time.process_time(), time.perf_counter()
    for k in range(count):
        due = t0 + k * period
        while (now := time.perf_counter()) < due:
            executor.spin_once(timeout_sec=due - now)
        prober.send()
    elapsed = time.perf_counter() - t0 + period
    cpu = {"server_cpu_fraction": (cpu_seconds(pid) - cpu0) / elapsed,
           "bench_cpu_fraction": (time.process_time() - own0) / elapsed}
    spin_until(executor, lambda: len(prober.latency) >= prober.seq, 5.0)
    rss1 = vmrss_kib(pid)
    sent, got = prober.seq, len(prober.latency)
    return {"duration_s": duration, "elapsed_s": elapsed, "rate_hz": rate, "sent": sent, "received": got,
            "lost": sent - got,
            "out_of_order": prober.out_of_order, "rejected": prober.empty, "duplicates": prober.duplicates,
            "achieved_rate_hz": sent / elapsed, "latency": stats_ms(list(prober.latency.values())),
            "vmrss_kib_start": rss0, "vmrss_kib_end": rss1, **cpu,
            "met": bool(sent == got and prober.out_of_order == 0 and prober.empty == 0)}
