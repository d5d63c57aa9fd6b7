"""The demo's palpation loop (``python -m cbc_ros.demo --policy suggested``): the scanner palpates where the
estimator's ranking says one more palpation reduces the predicted uncertainty most.

The default estimator runs with ``suggest: true`` and ``suggest_targets`` the needle's nodes (the nodes the planner
will ask about), the scanner with ``probe_policy: suggested``.  Each palpation: one scan (the first one, before
any ranking exists, is the grid's), then the demo waits for the estimate that holds it, its ranking on
``compliance_estimator/suggestions`` and the CBC server running on it, and prints one row: the site the scanner
palpated and why (the suggestion it followed, or the grid), the predicted objective of the new estimate (RMS
predicted sigma of unit-force answers at the needle's nodes, relative to their largest displacement), the
ranking's next site with its expected reduction, and the error of the needle force query at full depth
against the ground truth.
"""
from __future__ import annotations

import json
import re
import time

import numpy as np

from cbc_ros.core.cbc.roi import delta
from cbc_ros.core.scene.interactions import NEEDLE_TIP_DISPLACEMENT as TARGET

SERVER = "CBC output-error padding"        # the demo's label of the default estimate's server


def site(text: str, roi) -> tuple:
    """``(ROI node, unit direction, policy in words)`` of a scan's response message (scanner_node)."""
    node = int(re.search(r"ROI node (\d+)", text).group(1))
    moved = np.asarray(json.loads(re.search(r"moved by (\[[^\]]*\])", text).group(1)), float)
    policy = text.split("subscriber(s); ", 1)[-1]
    policy = "suggested" if policy.startswith("suggested") else policy
    return node, moved / max(np.linalg.norm(moved), 1e-300), policy


def palpation_loop(demo, roi, load, palpations: int, poll, timeout: float = 600.0) -> int:
    """Run the loop of the module docstring for ``palpations`` palpations; returns the number of scans."""
    unit = load.field(roi.mesh.n_nodes)
    scale = load.scale_for(demo.query({}, unit)["truth"], TARGET)
    force = scale * unit
    print(f"\npalpation loop: the scanner follows the estimator's ranking (targets: the needle's {load.nodes.size} "
          f"nodes); needle error at full depth against the ground truth")
    print(f"| {'#':>2} | {'site: ROI node, mm':28} | {'direction':20} | {'chosen by':34} | {'objective':>9} | "
          f"{'next: node, reduction':>21} | {'needle, % of d0':>15} | {'tip, mm':>7} |")
    print(f"|{'-' * 4}|{'-' * 30}|{'-' * 22}|{'-' * 36}|{'-' * 11}|{'-' * 23}|{'-' * 17}|{'-' * 9}|")
    scans = 0
    t0 = time.monotonic()
    for k in range(1, palpations + 1):
        scans += demo.scan(wanted=k, max_scans=3, show=False)
        poll(lambda: len(demo.stamps) >= scans, 10, "the observation")
        stamp = demo.stamps[-1]
        poll(lambda: bool(demo.rankings) and demo.rankings[-1].get("stamp") == stamp, timeout,
             f"the ranking of palpation {k}", 0.2)
        poll(lambda: demo.served_stamp(SERVER) == stamp, timeout, f"the server to take in palpation {k}", 0.2)
        ranking = demo.rankings[-1]
        answers = demo.query({SERVER}, force)
        u, truth = answers[SERVER], answers["truth"]
        node, direction, policy = site(demo.scan_log[-1], roi)
        best = ranking["ranking"][0]
        mm = ", ".join(f"{1e3 * x:.1f}" for x in roi.mesh.points[node])
        print(f"| {k:>2} | {f'{node} ({mm})':28} | {str(np.round(direction, 2).tolist()):20} | {policy[:34]:34} | "
              f"{ranking['objective']:9.3g} | {best['node']:>6}, {100 * best['reduction']:5.1f} % "
              f"{'(+f)' if best['force_helps'] else '    '} | {100 * delta(u, truth, TARGET):15.2f} | "
              f"{1e3 * np.linalg.norm(load.at_tip(u) - load.at_tip(truth)):7.3f} |")
    print(f"  {palpations} palpations in {time.monotonic() - t0:.0f} s; objective: RMS predicted 1-sigma of unit-force answers at the targets, relative to their largest "
          "displacement; (+f): measuring the probe force there would help more")
    return scans
