"""The installed executables as processes, over DDS on loopback: answers, restart, SIGINT and SIGTERM.

Runs ``install/cbc_ros/lib/cbc_ros/<exe>`` (where ``ros2 run`` finds them) with a parameter file; the
environment (loopback discovery, the run's own domain id) comes from conftest / scripts/with_env.sh.
"""
from __future__ import annotations

import filecmp
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
from cbc_ros.core.scene.config import scene_from_config
from cbc_ros.ros.client import GROUND_TRUTH, DeformationClient, scan_until_observed, topics
from cbc_ros.ros.msgs.compliance_cloud import compliance_from_cloud
from cbc_ros.ros.runtime.plumbing import LATCHED, RELIABLE
from ros_harness import SMALL, Harness

ROOT = Path(__file__).resolve().parents[2]
SMALL_NODES = 100                        # the SMALL scene's ROI
LIB = ROOT / "install" / "cbc_ros" / "lib" / "cbc_ros"
SITE = next((ROOT / "install" / "cbc_ros" / "lib").glob("python*/site-packages/cbc_ros"), None)


def _stale() -> str:
    if not (LIB / "deformation_server").exists() or SITE is None:
        return "no colcon install space: run `make setup`"
    for src in (ROOT / "cbc_ros").rglob("*.py"):
        if not filecmp.cmp(src, SITE / src.relative_to(ROOT / "cbc_ros"), shallow=False):
            return f"install/ is older than {src.relative_to(ROOT)}: run `make setup` (make test does)"
    return ""


pytestmark = pytest.mark.skipif(bool(_stale()), reason=_stale() or "ok")


def write_params(path: Path, state_file: Path, base: dict = SMALL) -> Path:
    values = dict(base, state_file=str(state_file))
    lines = ["/**:", "  ros__parameters:"] + [f"    {k}: {json.dumps(v)}" for k, v in values.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


class Proc:
    """One executable with its stderr in a file."""

    def __init__(self, name, params, tmp, *ros_args):
        self.name, self.err_path = name, tmp / f"{name}.{len(list(tmp.glob(name + '*')))}.err"
        self.popen = subprocess.Popen([str(LIB / name), "--ros-args", "--params-file", str(params), *ros_args],
                                      stdout=subprocess.DEVNULL, stderr=open(self.err_path, "w"), env=os.environ)

    def stop(self, sig) -> tuple[int, str]:
        """Send ``sig`` (None: none), wait for the exit, return (exit code, stderr)."""
        if self.popen.poll() is None and sig:
            self.popen.send_signal(sig)
        try:
            code = self.popen.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            code = self.popen.wait()
        return code, self.err_path.read_text()


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def test_executables_answer_restart_and_exit_cleanly(h, tmp_path):
    params = write_params(tmp_path / "params.yaml", tmp_path / "state.json")
    procs = {n: Proc(n, params, tmp_path) for n in ("phantom_scanner", "compliance_estimator", "deformation_server")}
    try:
        node = h.plain_node("tester")
        observed, latched = [], []
        node.create_subscription(PointCloud2, "observations", observed.append, RELIABLE)
        node.create_subscription(PointCloud2, "compliance", latched.append, LATCHED)
        client, truth = DeformationClient(node), DeformationClient(node, **topics(GROUND_TRUTH))
        status = node.create_client(Trigger, "deformation_server/status")
        scan = node.create_client(Trigger, "phantom_scanner/scan")
        assert h.spin_until(lambda: scan.service_is_ready() and status.service_is_ready() and client.server_ready()
                            and truth.server_ready() and node.count_subscribers("observations") >= 2
                            and node.count_subscribers("compliance") >= 2, 30), _dump(procs)
        est = node.create_client(Trigger, "compliance_estimator/status")
        assert h.spin_until(est.service_is_ready, 30), _dump(procs)
        # the estimator and this test's own subscriber: either may miss a scan sent before its reader matched
        received = lambda: [json.loads(h.call(est, Trigger.Request(), attempts=3).message)["received"], len(observed)]  # noqa: E731

        def one_scan():
            assert h.call(scan, Trigger.Request()).success
        try:                                    # a scan the estimator missed is repeated (bounded)
            scans = scan_until_observed(one_scan, received, h.spin_until, wanted=2, max_scans=8)
        except RuntimeError as exc:
            pytest.fail(f"{exc}\n{_dump(procs)}")
        assert 1 <= len(observed) <= scans
        last = [observed[-1].header.stamp.sec, observed[-1].header.stamp.nanosec]
        seen = []
        served = lambda: seen.append(json.loads(h.call(status, Trigger.Request(), attempts=3).message)) or \
            seen[-1]["stamp"] == last  # noqa: E731
        assert h.spin_until(served, 30), (f"last observation {last}, server {seen[-1]}, test got {len(latched)} "
                                          f"compliance, estimator {h.call(est, Trigger.Request(), attempts=3).message}\n"
                                          f"{_dump(procs)}")

        scene = scene_from_config({k[6:]: v for k, v in SMALL.items() if k.startswith("scene.")})
        roi = scene.roi
        assert h.spin_until(lambda: latched and latched[-1].header.stamp.nanosec == last[1])
        comp = compliance_from_cloud(latched[-1], roi, cKDTree(roi.mesh.points), "roi", 1e-6)
        stamp = client.new_stamp()
        f_gt, f_cbc = (truth.query_force([[0.0, 0.0, -0.02]], nodes=[51], stamp=stamp),
                       client.query_force([[0.0, 0.0, -0.02]], nodes=[51], stamp=stamp))
        assert h.spin_until(lambda: f_gt.done() and f_cbc.done())
        f = np.zeros((roi.mesh.n_nodes, 3))
        f[51] = [0.0, 0.0, -0.02]
        np.testing.assert_allclose(f_cbc.result().u, RoiSolver(roi, comp).solve(forces=f), rtol=1.2e-7, atol=1e-15)
        full = np.zeros((scene.full.n_nodes, 3))
        full[scene.sub.node_map] = f
        u = LinearSolver(scene.K_full, node_dofs(scene.fixed, 3)).solve(full.ravel())[0].reshape(-1, 3)
        np.testing.assert_allclose(f_gt.result().u, u[scene.sub.node_map], rtol=1.2e-7, atol=1e-15)

        for name, sig in (("compliance_estimator", signal.SIGINT), ("deformation_server", signal.SIGTERM),
                          ("phantom_scanner", signal.SIGINT)):
            code, err = procs.pop(name).stop(sig)
            assert code == 0 and "Traceback" not in err, f"{name} after {sig.name}: exit {code}\n{err}"

        before = len(latched)                                     # a restart publishes the saved estimate
        procs["compliance_estimator"] = Proc("compliance_estimator", params, tmp_path)
        assert h.spin_until(lambda: len(latched) > before, 30), _dump(procs)
        again = compliance_from_cloud(latched[-1], roi, cKDTree(roi.mesh.points), "roi", 1e-6)
        np.testing.assert_array_equal(again.blocks, comp.blocks)
        assert [latched[-1].header.stamp.sec, latched[-1].header.stamp.nanosec] == last
        code, err = procs.pop("compliance_estimator").stop(signal.SIGTERM)
        assert code == 0 and "Traceback" not in err, err
    finally:
        for p in procs.values():
            p.stop(signal.SIGKILL)


def _dump(procs) -> str:
    return "\n".join(f"--- {p.name} (exit {p.popen.poll()}):\n{p.err_path.read_text()}" for p in procs.values())


@pytest.mark.parametrize("name, override, words", [
    ("deformation_server", "boundary:=bogus", ["'boundary'", "'bogus'"]),
    ("deformation_server", "model:=full", ["'model'", "'full'"]),
    ("deformation_server", "snap_distance:=20.0", ["'snap_distance'", "20.0", "out of range"]),
    ("phantom_scanner", "seed:=0.5", ["'seed'", "'0.5'", "INTEGER"]),
    ("compliance_estimator", "persist:=maybe", ["'persist'", "'maybe'", "BOOL"]),
    ("compliance_estimator", "observe:=surface", ["'observe' 'surface'", "'equation_error' with model 'diag' "
                                                  "(paper_diag)", "every ROI node", "output_error (model padding)"]),
    ("compliance_estimator", "observe:=camera", ["'observe'", "'camera'", "'markers'"]),
    ("phantom_scanner", "observe:=camera", ["'observe'", "'camera'", "'surface'"]),
    ("phantom_scanner", "markers:=0", ["'markers'", "out of range"]),
])
def test_bad_parameters_exit_2_with_the_reason(tmp_path, name, override, words):
    params = write_params(tmp_path / "params.yaml", tmp_path / "state.json")
    code, err = Proc(name, params, tmp_path, "-p", override).stop(None)    # killed if still up after 15 s
    lines = [line for line in err.splitlines() if "cannot start" in line]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert "[FATAL]" in lines[0] and all(w in lines[0] for w in words), lines[0]


@pytest.mark.parametrize("observe", ["markers", "surface"])
def test_partial_scans_feed_the_default_estimator_to_a_published_estimate(h, tmp_path, observe):
    """The scanner as a tracker (``observe``) and the estimator with its default estimator, as processes."""
    default = {k: v for k, v in SMALL.items() if k not in ("estimator", "model")}     # the default estimator
    params = write_params(tmp_path / "params.yaml", tmp_path / "state.json", default)
    procs = {n: Proc(n, params, tmp_path, "-p", f"observe:={observe}")
             for n in ("phantom_scanner", "compliance_estimator")}
    try:
        node = h.plain_node("tester")
        observed, latched = [], []
        node.create_subscription(PointCloud2, "observations", observed.append, RELIABLE)
        node.create_subscription(PointCloud2, "compliance", latched.append, LATCHED)
        scan = node.create_client(Trigger, "phantom_scanner/scan")
        est = node.create_client(Trigger, "compliance_estimator/status")
        assert h.spin_until(lambda: scan.service_is_ready() and est.service_is_ready()
                            and node.count_subscribers("observations") >= 2, 30), _dump(procs)
        status = lambda: json.loads(h.call(est, Trigger.Request(), attempts=3).message)  # noqa: E731

        def one_scan():
            assert h.call(scan, Trigger.Request()).success
        try:
            scan_until_observed(one_scan, lambda: [status()["received"], len(observed)], h.spin_until, wanted=2,
                                max_scans=8)
        except RuntimeError as exc:
            pytest.fail(f"{exc}\n{_dump(procs)}")
        stamp = lambda m: [m.header.stamp.sec, m.header.stamp.nanosec]  # noqa: E731
        last = stamp(observed[-1])
        assert h.spin_until(lambda: latched and stamp(latched[-1]) == last, 60), f"{status()}\n{_dump(procs)}"
        assert latched[-1].width > 0                                  # an estimate, not "no estimate"
        s = status()
        assert s["rejected"] == 0 and s["n_observations"] >= 2 and s["observe"] == observe, s
        assert s["layouts"]["misses"] == 1                            # the same points every scan: located once
        assert observed[-1].width < SMALL_NODES                      # partial: fewer points than ROI nodes
        for name in list(procs):
            code, err = procs.pop(name).stop(signal.SIGINT)
            assert code == 0 and "Traceback" not in err, f"{name}: exit {code}\n{err}"
    finally:
        for p in procs.values():
            p.stop(signal.SIGKILL)


def _signal_mask(pid: int, field: str, sig: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:                             # gone already
        return False
    mask = int(next(line.split()[1] for line in status.splitlines() if line.startswith(field + ":")), 16)
    return bool(mask >> (sig - 1) & 1)


def _catches_sigterm(pid: int) -> bool:
    return _signal_mask(pid, "SigCgt", signal.SIGTERM)


def _rclpy_loaded(pid: int) -> bool:
    return "_rclpy_pybind11" in Path(f"/proc/{pid}/maps").read_text()


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc (Linux)")
def test_sigterm_before_rclpy_is_up_exits_0(tmp_path):
    """SIGTERM as soon as the process handles it: that must be before rclpy is even imported, and exit 0."""
    params = write_params(tmp_path / "params.yaml", tmp_path / "state.json")
    proc = Proc("compliance_estimator", params, tmp_path)
    pid = proc.popen.pid
    try:
        deadline = time.monotonic() + 30
        while proc.popen.poll() is None and not _catches_sigterm(pid) and time.monotonic() < deadline:
            time.sleep(0.001)
        early = not _rclpy_loaded(pid)
    finally:
        code, err = proc.stop(signal.SIGTERM)
    assert early, "the process only handled SIGTERM once rclpy was loaded"
    assert code == 0 and "Traceback" not in err and "estimating" not in err, f"exit {code}\n{err}"


@pytest.mark.parametrize("name", ["compliance_estimator", "deformation_server", "phantom_scanner"])
def test_a_signal_at_any_moment_of_start_up_ends_the_process_cleanly(tmp_path, name):
    """SIGINT/SIGTERM during the imports, the model build (the 3D phantom's default scene) and the first
    seconds of spinning: exit 0, no traceback, no "Exception ignored", well within the 5 s after which
    launch escalates to SIGTERM (the figures: docs/robustness.md).  Moments count from the first one the
    package can act on (its ``main`` installs the handlers); the interpreter's own start comes before."""
    params = tmp_path / "params.yaml"
    params.write_text("/**:\n  ros__parameters:\n    persist: false\n")
    for delay, sig in ((0.05, signal.SIGINT), (0.4, signal.SIGTERM), (1.2, signal.SIGINT), (2.5, signal.SIGTERM)):
        proc = Proc(name, params, tmp_path)
        deadline = time.monotonic() + 30
        while proc.popen.poll() is None and not _catches_sigterm(proc.popen.pid) and time.monotonic() < deadline:
            time.sleep(0.001)
        time.sleep(delay)                      # a moment in the process' life, not a wait for a condition
        t0 = time.monotonic()
        code, err = proc.stop(sig)
        took = time.monotonic() - t0
        assert code == 0, f"{name}, {sig.name} after {delay} s: exit {code}\n{err}"
        assert "Traceback" not in err and "Exception ignored" not in err, err
        assert took < 3.0, f"{name}, {sig.name} after {delay} s: {took:.2f} s to stop"


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc (Linux)")
@pytest.mark.parametrize("name", ["compliance_estimator", "deformation_server", "phantom_scanner"])
def test_sigint_in_the_first_100_ms_exits_0_without_a_traceback(tmp_path, name):
    """SIGINT at once and 5 to 100 ms after the executable's first line (during site and the imports):
    exit 0, no traceback (issue 24 item 11: exit -2 with a KeyboardInterrupt traceback).  The first line
    holds SIGINT and SIGTERM (SigBlk); what comes before it is the interpreter's own start."""
    params = tmp_path / "params.yaml"
    params.write_text("/**:\n  ros__parameters:\n    persist: false\n")
    for delay in (0.0, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1):
        proc = Proc(name, params, tmp_path)
        deadline = time.monotonic() + 10
        while (proc.popen.poll() is None and not _signal_mask(proc.popen.pid, "SigBlk", signal.SIGINT)
               and not _rclpy_loaded(proc.popen.pid) and time.monotonic() < deadline):
            time.sleep(0.0002)
        held = _signal_mask(proc.popen.pid, "SigBlk", signal.SIGINT) and not _rclpy_loaded(proc.popen.pid)
        time.sleep(delay)                      # a moment in the process' life, not a wait for a condition
        code, err = proc.stop(signal.SIGINT)
        assert held, f"{name}: SIGINT was not held from the first line\n{err}"
        assert code == 0, f"{name}, SIGINT {delay} s after the first line: exit {code}\n{err}"
        assert "Traceback" not in err and "Exception ignored" not in err, err


def test_kill_9_loops_around_the_saves_never_lose_the_saved_estimate(h, tmp_path):
    """The estimator under a stream of observations, killed with SIGKILL at random moments (among its saves
    and journal appends), restarted: every restart restores the state file (never "ignoring state file"), and
    the observation count it restores never goes down."""
    from std_msgs.msg import Header
    from cbc_ros.ros.msgs.observation_cloud import observation_to_cloud
    params = write_params(tmp_path / "params.yaml", tmp_path / "state.json")
    scene = scene_from_config({k[6:]: v for k, v in SMALL.items() if k.startswith("scene.")})
    pts = scene.roi.mesh.points
    node = h.plain_node("killer")
    pub = node.create_publisher(PointCloud2, "observations", RELIABLE)
    status = node.create_client(Trigger, "compliance_estimator/status")
    rng, restored = np.random.default_rng(9), []
    for round_ in range(4):
        proc = Proc("compliance_estimator", params, tmp_path)
        try:
            assert h.spin_until(lambda: pub.get_subscription_count() > 0 and status.service_is_ready(), 30)
            info = json.loads(h.call(status, Trigger.Request(), attempts=3).message)
            restored.append(info["n_observations"])
            t_end = time.monotonic() + rng.uniform(0.3, 1.2)
            k = 0
            while time.monotonic() < t_end:                     # about 200 observations/s
                u = rng.normal(scale=1e-4, size=pts.shape)
                msg = observation_to_cloud(Header(frame_id="roi"), pts, u, [5])
                msg.header.stamp.sec, msg.header.stamp.nanosec = 100 + round_, k
                pub.publish(msg)
                k += 1
                h.spin_until(lambda: False, 0.005)
        finally:
            code, err = proc.stop(signal.SIGKILL)
        assert "ignoring state file" not in err and "Traceback" not in err, err
    assert restored == sorted(restored) and restored[-1] > 0, restored


def test_stop_under_a_query_flood_is_clean_and_prompt(h, tmp_path):
    """SIGINT / SIGTERM while queries arrive faster than the server answers them."""
    from std_msgs.msg import Header
    from cbc_ros.ros.msgs.queries import query_to_cloud
    params = write_params(tmp_path / "params.yaml", tmp_path / "state.json")
    node = h.plain_node("flooder")
    pub = node.create_publisher(PointCloud2, "force_query", RELIABLE)
    msg = query_to_cloud(Header(frame_id="roi"), "force", [[0.0, 0.0, -0.01]], nodes=[60])
    for sig in (signal.SIGINT, signal.SIGTERM):
        proc = Proc("deformation_server", params, tmp_path, "-p", "boundary:=bottom")
        try:
            assert h.spin_until(lambda: pub.get_subscription_count() > 0, 30)
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:                     # as fast as this process can publish
                pub.publish(msg)
            t0 = time.monotonic()
            proc.popen.send_signal(sig)
            for _ in range(200):                                # the flood goes on during the stop
                pub.publish(msg)
            code, err = proc.stop(None)
            took = time.monotonic() - t0
        finally:
            proc.stop(signal.SIGKILL)
        assert code == 0 and "Traceback" not in err and "Exception ignored" not in err, f"{sig.name}: {code}\n{err}"
        assert took < 3.0, f"{sig.name}: {took:.2f} s to stop under a flood"
