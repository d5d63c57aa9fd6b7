"""Parsing observation clouds of markers: the first message of a point set (located in the mesh) against the
same points again (the estimator's layout cache), over marker counts; the full-field cloud for reference.

    python -m cbc_ros.bench observations [--scene phantom3d_roi.yaml] [--markers 1000 10000 100000] [--repeat 20]

No ROS graph: ``observation_from_cloud`` on messages built by ``observation_to_cloud`` (the scanner's packer),
as the estimator's callback runs it.  Prints per size the median time of a first parse (a fresh cache each
time), of a repeated parse, their ratio, and the fitted exponents of time against the point count.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from std_msgs.msg import Header

from cbc_ros.core.observations.layout import make_layout, random_markers
from cbc_ros.core.scene.config import roi_from_config
from cbc_ros.ros.msgs.observation_cloud import LayoutCache, observation_from_cloud, observation_to_cloud
from cbc_ros.ros.runtime.params import config_file, read_params_file, scene_config


def _median(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv=None) -> int:
    """Run the benchmark; returns 0."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="phantom3d_roi.yaml", help="parameter file of the ROI model (config/)")
    ap.add_argument("--markers", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args(argv)
    values = read_params_file(config_file(args.scene))
    roi = roi_from_config(scene_config(values), need_interface=True)
    frame, tol = values.get("frame_id", "roi"), float(values.get("position_tolerance", 1e-6))
    header = Header(frame_id=frame)
    rng = np.random.default_rng(0)
    n, d = roi.mesh.points.shape
    probe = int(np.setdiff1d(roi.classes["surface"], roi.fixed)[0])
    print(f"ROI {args.scene}: {n} nodes, {len(roi.mesh.cells)} cells; median of {args.repeat} parses")
    print(f"| {'points':>8} | {'first (located), ms':>20} | {'repeated (cached), ms':>22} | {'ratio':>6} |")
    print(f"|{'-' * 10}|{'-' * 22}|{'-' * 24}|{'-' * 8}|")
    full = observation_to_cloud(header, roi.mesh.points, rng.normal(scale=1e-4, size=(n, d)), [probe])
    cache = LayoutCache(roi, tol)
    observation_from_cloud(full, roi, None, frame, tol, cache)
    first = _median(lambda: observation_from_cloud(full, roi, None, frame, tol, LayoutCache(roi, tol, cache.locator)),
                    args.repeat)
    again = _median(lambda: observation_from_cloud(full, roi, None, frame, tol, cache), args.repeat)
    print(f"| {n:>8} | {1e3 * first:>20.2f} | {1e3 * again:>22.2f} | {first / again:>6.1f} |  (full field)")
    sizes, firsts, agains = [], [], []
    for count in args.markers:
        layout = make_layout(roi.mesh, np.r_[probe, np.full(count, -1)],
                             np.r_[roi.mesh.points[[probe]], random_markers(roi.mesh, count, rng)], cache.locator)
        msg = observation_to_cloud(header, None, rng.normal(scale=1e-4, size=(layout.k, d)), [probe], layout)
        cache = LayoutCache(roi, tol, cache.locator)
        observation_from_cloud(msg, roi, None, frame, tol, cache)
        first = _median(lambda: observation_from_cloud(msg, roi, None, frame, tol,
                                                       LayoutCache(roi, tol, cache.locator)), args.repeat)
        again = _median(lambda: observation_from_cloud(msg, roi, None, frame, tol, cache), args.repeat)
        sizes.append(layout.k)
        firsts.append(first)
        agains.append(again)
        print(f"| {layout.k:>8} | {1e3 * first:>20.2f} | {1e3 * again:>22.2f} | {first / again:>6.1f} |")
    if len(sizes) >= 3:
        x = np.log(sizes)
        print(f"exponents of time against points: first {np.polyfit(x, np.log(firsts), 1)[0]:.2f}, "
              f"repeated {np.polyfit(x, np.log(agains), 1)[0]:.2f}")
    return 0
