"""``make demo``: palpate, estimate, insert a needle, and compare every model with the ground truth.

Starts the nodes as processes on loopback DDS, wired as a real deployment is: ``phantom_scanner``, the
simulation's stand-in for imaging and the only node that reads the full mesh (``config/<scene>.yaml``),
and on the ROI mesh alone (``config/<scene>_roi.yaml``, ``meshes/<scene>_roi.vtu``) two
``compliance_estimator`` s (the default output-error fit of the coupled padding model; the paper's
equation-error fit of diagonal springs, ``model: diag``, in namespace
/paper) and one ``deformation_server`` per boundary condition (CBC with each estimate; each conventional
baseline in a namespace of its own).  It triggers palpation scans (repeating one an estimator missed), waits until both CBC servers
run on an estimate holding all three, sends needle-insertion force queries to every server and to the
scanner (same stamp), prints the errors and the query round-trip latency and writes a PNG of the
deformed ROI.  The needle (issue 4): :func:`cbc_ros.core.scene.interactions.needle_load` on the ROI's free nodes
(radius R holding 8 nodes along the shaft, weights 1/max(r, R/4), 1 N along the shaft), scaled so that
the true displacement of the tip point (interpolated in its cell) is 4.5 mm; the shallower insertions
use the same total force.

With ``--observe surface`` or ``--observe markers`` the scanner observes as a tracker would (the ROI's visible
surface nodes; ``--markers`` points inside the ROI, off the nodes) and the output-error estimator fits what it
sees; the paper's equation-error estimator needs every ROI node, so it and its server are left out then.

With ``--policy suggested`` the palpations are the loop of :mod:`cbc_ros.demo_loop` instead of three grid scans:
the scanner palpates where the default estimator's ranking says (``--palpations`` of them) and the demo prints,
per palpation, the site, the predicted objective and the needle query's error; the rest of the run is the same.

    python -m cbc_ros.demo [--scene pelvis|phantom3d] [--snr 20] [--observe nodes|surface|markers]
                           [--markers 100] [--policy grid|suggested] [--palpations 4] [--out build/demo]
"""
from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger

from cbc_ros.core.cbc.roi import delta
from cbc_ros.core.scene.config import roi_from_config, scene_from_config
from cbc_ros.core.scene.interactions import NEEDLE_TIP_DISPLACEMENT as TARGET, needle_load
from cbc_ros.demo_loop import palpation_loop
from cbc_ros.demo_plot import plot
from cbc_ros.ros.client import GROUND_TRUTH, DeformationClient, scan_until_observed, topics, wait
from cbc_ros.ros.runtime.params import config_file, read_params_file, scene_config
from cbc_ros.ros.runtime.plumbing import LATCHED, RELIABLE

# config: the full model (the scanner's); roi_config: the ROI model alone (the estimators' and servers').
SCENES = {
    "pelvis": {"config": "pelvis.yaml", "roi_config": "pelvis_roi.yaml", "baselines": ("only_bone", "all"),
               "mesh": "pelvis.vtu", "entry": (0.0655, 0.085, 0.0), "tip": (0.0655, 0.085, 0.060)},
    "phantom3d": {"config": "phantom3d.yaml", "roi_config": "phantom3d_roi.yaml", "baselines": ("bottom", "all_fix"),
                  "mesh": None, "entry": (0.07, 0.07, 0.16), "tip": (0.07, 0.07, 0.10)},
}


def executable(name: str) -> list:
    """The installed executable (as ``ros2 run`` finds it), else the module from the source tree."""
    try:
        from ament_index_python.packages import get_package_prefix
        exe = Path(get_package_prefix("cbc_ros")) / "lib" / "cbc_ros" / name
        if exe.exists():
            return [str(exe)]
    except (ImportError, LookupError, ValueError):
        pass
    return [sys.executable, "-m", f"cbc_ros.ros.nodes.{name}"]


class Proc:
    """A node process; stderr goes to ``logs/<label>.err``."""

    def __init__(self, label, name, params, logs, *args):
        self.label, self.err = label, logs / f"{label}.err"
        cmd = executable(name) + ["--ros-args", "--params-file", str(params), *args]
        self.popen = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(self.err, "w"))

    def stop(self) -> int:
        """SIGINT, then the exit code (killed after 10 s)."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
        try:
            return self.popen.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            return self.popen.wait()


def poll(condition, timeout: float, what: str, period: float = 0.05):
    """Wait (the executor spins in its own thread) until ``condition()``; RuntimeError naming ``what``."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}")
        time.sleep(period)


def _settle(condition, timeout: float) -> None:
    """Poll ``condition`` for at most ``timeout`` s; a timeout is no error (the caller checks again)."""
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.1)


def start(scene: dict, full: Path, params: Path, tmp: Path, logs: Path, args, targets=()) -> list:
    """The node processes: the scanner on the full model ``full``, the others on the ROI model ``params``;
    returns them (scanner first).  The paper's estimator and its server only when every node is observed.
    ``--policy suggested``: the scanner follows the default estimator's ranking over the ROI nodes ``targets``."""
    observe = ["-p", f"observe:={args.observe}"]
    loop = ([], [])
    if args.policy == "suggested":
        loop = (["-p", "probe_policy:=suggested"],
                ["-p", "suggest:=true", "-p", f"suggest_targets:={[int(n) for n in targets]}".replace(" ", "")])
    procs = [Proc("phantom_scanner", "phantom_scanner", full, logs, "-p", f"snr:={args.snr}", *observe,
                  "-p", f"markers:={args.markers}", *loop[0]),
             Proc("estimator_oe", "compliance_estimator", params, logs, "-p", f"state_file:={tmp / 'oe.json'}",
                  *observe, *loop[1]),
             Proc("server_cbc", "deformation_server", params, logs)]
    if args.observe == "nodes":
        procs += [Proc("estimator_paper", "compliance_estimator", params, logs, "-r", "__ns:=/paper", "-r",
                       "observations:=/observations", "-p", "estimator:=equation_error", "-p", "model:=diag",
                       "-p", f"state_file:={tmp / 'paper.json'}"),
                  Proc("server_paper", "deformation_server", params, logs, "-r", "__ns:=/paper", "-p", "model:=diag")]
    for b in scene["baselines"]:
        procs.append(Proc(f"server_{b}", "deformation_server", params, logs, "-r", f"__ns:=/{b}",
                          "-p", f"boundary:={b}"))
    return procs


def load_roi(full: Path, params: Path):
    """The ROI model of ``params`` (the one the CBC nodes build) and its frame; RuntimeError unless it is
    the ROI of the full model ``full`` the scanner observes (same nodes, same frame)."""
    values, full_values = read_params_file(params), read_params_file(full)
    roi = roi_from_config(scene_config(values), need_interface=True)
    seen = scene_from_config(scene_config(full_values)).roi.mesh.points
    if values["frame_id"] != full_values["frame_id"] or not np.array_equal(seen, roi.mesh.points):
        raise RuntimeError(f"{params.name} is not the ROI of {full.name} (nodes or frame differ): the scanner's "
                           "observations would not match")
    return roi, values["frame_id"]


class Demo:
    """The demo's own node, spun in a background thread; methods block the main thread only."""

    def __init__(self, frame_id: str, setups: dict, estimators=("", "/paper")):
        rclpy.init()
        self.node = Node("cbc_demo")
        self.truth = DeformationClient(self.node, frame_id, **topics(GROUND_TRUTH))
        self.clients = {label: DeformationClient(self.node, frame_id, f"{ns}/force_query",
                                                 f"{ns}/displacement_query", f"{ns}/deformation")
                        for label, ns in setups.items()}
        self.status = {label: self.node.create_client(Trigger, f"{ns}/deformation_server/status")
                       for label, ns in setups.items()}
        self.scan_client = self.node.create_client(Trigger, "phantom_scanner/scan")
        self.estimator_ns = list(estimators)
        self.estimators = [self.node.create_client(Trigger, f"{ns}/compliance_estimator/status".lstrip("/"))
                           for ns in estimators]
        self.stamps, self.rankings, self.scan_log = [], [], []
        self.node.create_subscription(PointCloud2, "observations",
                                      lambda m: self.stamps.append([m.header.stamp.sec, m.header.stamp.nanosec]),
                                      RELIABLE)
        self.node.create_subscription(String, "compliance_estimator/suggestions",
                                      lambda m: self.rankings.append(json.loads(m.data)), LATCHED)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        threading.Thread(target=self.executor.spin, daemon=True).start()

    def call(self, client, timeout=10.0):
        """Blocking Trigger call."""
        return wait(client.call_async(Trigger.Request()), timeout)

    def wait_ready(self, timeout=40.0):
        """Every server, the scanner and their services discovered."""
        poll(lambda: all(c.server_ready() for c in self.clients.values()) and self.truth.server_ready()
             and all(s.service_is_ready() for s in [*self.status.values(), *self.estimators])
             and self.scan_client.service_is_ready()
             and self.node.count_subscribers("/observations") >= 1 + len(self.estimators)   # the demo and each
             and min(self.node.count_subscribers(f"{ns}/compliance") for ns in self.estimator_ns) >= 1,
             timeout, "the nodes to start")

    def received(self) -> list:
        """How many observations each estimator has taken in."""
        return [json.loads(self.call(c).message)["received"] for c in self.estimators]

    def scan(self, wanted: int = 3, max_scans: int = 6, show: bool = True) -> int:
        """Scan until every estimator has taken ``wanted`` observations, the last one included (a scan an
        estimator missed is repeated: :func:`cbc_ros.ros.client.scan_until_observed`).  Returns the number of scans;
        each response goes to ``scan_log`` (and is printed with ``show``).
        """
        def one_scan():
            result = self.call(self.scan_client)
            if not result.success:
                raise RuntimeError(f"scan failed: {result.message}")
            self.scan_log.append(result.message)
            if show:
                print("  " + result.message)
        return scan_until_observed(one_scan, self.received, _settle, wanted, max_scans)

    def served_stamp(self, label):
        """Stamp of the compliance the server ``label`` runs on (None: none or conventional)."""
        return json.loads(self.call(self.status[label]).message)["stamp"]

    def query_all(self, forces: np.ndarray, timeout=5.0) -> dict:
        """One force query to every server and to the scanner, same stamp; label -> u (n, 3)."""
        return self.query(self.clients, forces, timeout)

    def query(self, labels, forces: np.ndarray, timeout=5.0) -> dict:
        """One force query to the servers ``labels`` and to the scanner, same stamp; label -> u (n, 3)."""
        nodes = np.flatnonzero(np.abs(forces).sum(axis=1))
        stamp = self.truth.new_stamp()
        futures = {"truth": self.truth.query_force(forces[nodes], nodes=nodes, timeout=timeout, stamp=stamp)}
        for label in labels:
            futures[label] = self.clients[label].query_force(forces[nodes], nodes=nodes, timeout=timeout, stamp=stamp)
        return {label: _dense(wait(f, timeout + 1)) for label, f in futures.items()}

    def latency(self, label, forces, n=200) -> np.ndarray:
        """Round-trip times (s) of ``n`` sequential force queries to one server."""
        nodes = np.flatnonzero(np.abs(forces).sum(axis=1))
        times = []
        for _ in range(n):
            done = threading.Event()
            t0 = time.perf_counter()
            fut = self.clients[label].query_force(forces[nodes], nodes=nodes, timeout=2.0)
            fut.add_done_callback(lambda _, t=times: (t.append(time.perf_counter()), done.set()))
            done.wait(3.0)
            fut.result()
            times[-1] -= t0
        return np.array(times)

    def close(self):
        """Stop spinning and shut rclpy down."""
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown()


def _dense(answer):
    u = np.zeros((int(answer.nodes.max()) + 1, 3))
    u[answer.nodes] = answer.u
    return u


def run(args) -> int:
    """The whole demo; returns the exit code."""
    t_start = time.monotonic()
    scene_def = SCENES[args.scene]
    full, params = config_file(scene_def["config"]), config_file(scene_def["roi_config"])
    roi, frame_id = load_roi(full, params)
    out = Path(args.out)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    paper = args.observe == "nodes"
    setups = {"CBC output-error padding": "", **({"CBC paper diag": "/paper"} if paper else {})}
    setups.update({f"conventional {b}": f"/{b}" for b in scene_def["baselines"]})
    if not paper:
        print(f"observing {args.observe}: the paper's equation-error estimator needs every ROI node's displacement, "
              "so it and its server are left out")
    with tempfile.TemporaryDirectory(prefix="cbc_demo_") as tmp:
        procs = start(scene_def, full, params, Path(tmp), out / "logs", args, needle(roi, scene_def).nodes)
        demo = Demo(frame_id, setups, ("", "/paper") if paper else ("",))
        try:
            return report(demo, scene_def, roi, procs, out, args, t_start)
        finally:
            demo.close()
            for p in procs:
                p.stop()


def needle(roi, scene_def, depth: float = 1.0):
    """The needle load of the scene (:func:`~cbc_ros.core.scene.interactions.needle_load`) at ``depth``."""
    entry, tip = np.array(scene_def["entry"]), np.array(scene_def["tip"])
    free = np.setdiff1d(np.arange(roi.mesh.n_nodes), roi.fixed)
    return needle_load(roi.mesh, free, entry, entry + depth * (tip - entry))


def report(demo, scene_def, roi, procs, out, args, t_start) -> int:
    """Scan, estimate, query, print; returns the exit code."""
    demo.wait_ready()
    name = "synthetic pelvis (not patient data: meshes/README.md)" if args.scene == "pelvis" else args.scene
    print(f"{len(procs)} nodes up after {time.monotonic() - t_start:.1f} s ({name}: ROI {roi.mesh.n_nodes} "
          f"nodes, {roi.interface.size} on the interface; SNR {args.snr or 'none'}; observing {args.observe})")
    if args.policy == "suggested":
        scans = palpation_loop(demo, roi, needle(roi, scene_def), args.palpations, poll)
    else:
        scans = demo.scan()
    poll(lambda: len(demo.stamps) == scans, 10, "the observations")
    for label in [k for k in demo.clients if k.startswith("CBC")]:
        poll(lambda: demo.served_stamp(label) == demo.stamps[-1], 180, f"{label} to take in every scan", 0.2)
    print(f"estimates in use after {time.monotonic() - t_start:.1f} s")
    entry, tip = np.array(scene_def["entry"]), np.array(scene_def["tip"])
    load = needle(roi, scene_def)
    unit = load.field(roi.mesh.n_nodes)
    scale = load.scale_for(demo.query_all(unit)["truth"], TARGET)
    rows, depths = {}, (0.25, 0.5, 0.75, 1.0)
    for depth in depths:
        at_depth = needle(roi, scene_def, depth)
        answers = demo.query_all(at_depth.field(roi.mesh.n_nodes, scale))
        truth = answers.pop("truth")
        for label, u in answers.items():
            rows.setdefault(label, []).append((delta(u, truth, TARGET), np.linalg.norm(u - truth, axis=1).mean(),
                                               np.linalg.norm(load.at_tip(u) - load.at_tip(truth))))
    print(f"\nneedle from {1e3 * entry} to {1e3 * tip} mm ({load.nodes.size} nodes within R = {1e3 * load.R:.1f} mm), "
          f"{scale:.3g} N total friction at full depth, "
          f"d0 = true tip displacement {1e3 * TARGET} mm; errors at full depth (mean over {len(depths)} depths)")
    print(f"| {'model':24} | {'all nodes, % of d0':>20} | {'all nodes, mm':>16} | {'tip, mm':>16} |")
    print(f"|{'-' * 26}|{'-' * 22}|{'-' * 18}|{'-' * 18}|")
    for label, r in rows.items():
        r = np.array(r)
        cells = [f"{100 * r[-1, 0]:.2f} ({100 * r[:, 0].mean():.2f})"] + \
                [f"{1e3 * r[-1, k]:.3f} ({1e3 * r[:, k].mean():.3f})" for k in (1, 2)]
        print(f"| {label:24} | {cells[0]:>20} | {cells[1]:>16} | {cells[2]:>16} |")
    times = demo.latency("CBC paper diag" if "CBC paper diag" in demo.clients else "CBC output-error padding",
                         scale * unit)
    print(f"\nquery round trip to a CBC server (needle force query -> {roi.mesh.n_nodes}-point deformation), "
          f"{times.size} sequential queries: "
          f"median {1e3 * np.median(times):.2f} ms, p99 {1e3 * np.percentile(times, 99):.2f} ms")
    final = demo.query_all(scale * unit)
    best = min((k for k in rows if k.startswith("conventional")), key=lambda k: rows[k][-1][0])
    png = plot(roi, entry, tip, final, best, out / "deformation.png")
    codes = {p.label: p.stop() for p in procs}
    bad = {k: c for k, c in codes.items() if c != 0 or "Traceback" in (out / "logs" / f"{k}.err").read_text()}
    print(f"wrote {png}; nodes stopped with SIGINT: {'all exit 0' if not bad else bad}; "
          f"total {time.monotonic() - t_start:.1f} s")
    return 1 if bad else 0


def main(argv=None) -> int:
    """Command line entry point (``make demo``)."""
    pelvis_here = Path(__file__).resolve().parents[1].joinpath("meshes", "pelvis.vtu").exists()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=sorted(SCENES), default="pelvis" if pelvis_here else "phantom3d")
    ap.add_argument("--snr", type=float, default=0.0, help="observation noise SNR (0: none)")
    ap.add_argument("--observe", choices=("nodes", "surface", "markers"), default="nodes",
                    help="what the scanner observes: every ROI node, the visible surface nodes, or marker points")
    ap.add_argument("--markers", type=int, default=100, help="--observe markers: number of marker points")
    ap.add_argument("--policy", choices=("grid", "suggested"), default="grid",
                    help="where the scanner palpates: its grid (3 scans), or the estimator's ranking (the loop)")
    ap.add_argument("--palpations", type=int, default=4, help="--policy suggested: palpations of the loop")
    ap.add_argument("--out", default="build/demo", help="directory for the PNG and the node logs")
    args = ap.parse_args(argv)
    if args.palpations < 1:
        ap.error(f"--palpations must be at least 1, got {args.palpations}")
    try:
        return run(args)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
