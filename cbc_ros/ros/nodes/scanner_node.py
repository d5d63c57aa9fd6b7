"""The phantom_scanner node: the full model standing in for imaging and motion tracking.

Service ``~/scan`` (Trigger; ``/phantom_scanner/scan`` by default): apply the next palpation of the
configured list to the full model and publish the ROI's displacements on ``observations`` (noise per
NOTES item 8 when ``snr`` > 0, its amplitude from the observed values; the probe node, flagged
``manipulated``, and the fixed nodes stay exact); with ``observe_force`` also the probe's reaction force
(a force sensor on the probe; :mod:`cbc_ros.ros.runtime.scan`).  ``observe`` emulates the tracker: ``nodes`` every ROI
node (the full field), ``surface`` the ROI's boundary nodes that are not interface (what a camera sees),
``markers`` that many points inside the ROI, off the nodes (drawn once with ``marker_seed``; their
displacement interpolated in their element).  The probe nodes are always observed, at their nodes.
Ground truth: the server's query interface under ``ground_truth/``: subscribes
``ground_truth/force_query`` and ``ground_truth/displacement_query`` (ROI nodes or points, read by the
server's code with the same ``snap_distance`` rule, so a query the server rejects gets no ground truth
either) and publishes the full model's ROI displacements on ``ground_truth/deformation`` with the query's
stamp (an empty cloud: no answer).  Its own topics, so that the planner's queries to the server do not
cost a full-model solve each: send a query to both to compare.
The body can change mid-stream (issue 23): the writable ``exterior_stiffness`` scales the Young's modulus
of every cell outside the ROI (:func:`~cbc_ros.core.scene.changes.scaled_exterior`; 1: the configured
body); the next scan and every later ground-truth answer come from the changed body.
Where it palpates (``probe_policy``): the grid (scan k: probe ``k mod P``, direction ``k mod D``), or
``suggested``: the top entry of the estimator's newest ranking (topic ``compliance_estimator/suggestions``) while
it is at least as new as the last scan, else the grid's next site (:mod:`cbc_ros.ros.runtime.probe_policy`).
"""
from __future__ import annotations

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header, String
from std_srvs.srv import Trigger

from cbc_ros.core.fem.locate import Locator
from cbc_ros.core.linalg.solve import LinearSolver, SolveError, node_dofs
from cbc_ros.core.observations.layout import tracker_layout
from cbc_ros.core.scene.changes import scaled_exterior
from cbc_ros.core.scene.config import scene_from_config
from cbc_ros.core.scene.interactions import DIRECTION_KINDS, scan_directions
from ..msgs.observation_cloud import observation_to_cloud
from ..msgs.point_cloud import CloudError
from ..msgs.queries import deformation_to_cloud, displacements_from_cloud, forces_from_cloud
from ..runtime import diagnostics
from ..runtime.bounds import PARAMS as BOUNDS, Bounds
from ..runtime.overload import LossMeter
from ..runtime.params import (FLOAT_TYPE, OBSERVE, SCENE, SNAP, ParameterError, Spec, choice, declare, float_type,
                              follow, scene_config)
from ..runtime.plumbing import LATCHED, RELIABLE
from ..runtime.probe_policy import POLICIES, PROBE_POLICY, SUGGESTIONS, SuggestionFollower
from ..runtime.scan import observed, palpate, probe_nodes, sensed_force

PARAMS = [
    Spec("palpation_points", [0.07, 0.07, 0.16], "probe positions x, y, z... (m); each is snapped to the "
         "nearest ROI node that is not held"),
    Spec("palpation_grid", [2, 2], "palpation directions: [M] in 2D, [m, n] in 3D (NOTES item 6); each distinct "
         "direction is scanned once (the 3D grid repeats the pole -z n times)"),
    Spec("palpation_directions", "grid", "which palpation directions: 'grid' (palpation_grid's), 'ring' (eight "
         "sideways, evenly round the ROI's up axis, then the push along -up; with observe_force on a body whose ROI "
         "rests on a soft stalk, the sideways reactions are the bending ones the force sensor resolves) or 'both' "
         "(the grid's, then the ring's it lacks)"),
    Spec("palpation_magnitude", 4.8e-4, "probe displacement d0 (m)", 0.0, 1.0, read_only=False),
    Spec("snr", 0.0, "signal-to-noise ratio of uniform observation noise; 0: no noise", 0.0, 1e9, read_only=False),
    Spec("seed", 0, "noise seed", 0, 2**31 - 1),
    Spec("observe", "nodes", "what is observed: 'nodes' (every ROI node), 'surface' (the ROI's boundary nodes "
         "that are not interface), 'markers' (random points inside the ROI, off the nodes); probe nodes always"),
    Spec("markers", 30, "observe 'markers': number of marker points", 1, 1_000_000),
    Spec("marker_seed", 0, "observe 'markers': seed of the marker positions", 0, 2**31 - 1),
    Spec("observe_force", False, "emulate a force sensor on the probe: each scan also carries the full model's "
         "probe reaction (fx fy fz, N), with Gaussian noise sigma_f = max|f| / snr per component when snr > 0 "
         "(published as sigma_f)", read_only=False),
    Spec("exterior_stiffness", 1.0, "factor on the Young's modulus of every cell outside the ROI: set it to "
         "change the body mid-stream (the next scans and ground truth come from the changed body)", 1e-6, 1e6,
         read_only=False),
    PROBE_POLICY, SNAP, FLOAT_TYPE, diagnostics.DIAGNOSTICS,
]


def direction_source(p, n: int) -> str:
    """Where the ``n`` scanned directions come from, for the start-up line."""
    if p["palpation_directions"] == "ring":
        return "a ring round the up axis and the push"
    if p["palpation_directions"] == "both":
        return f"grid {list(p['palpation_grid'])}, then the ring round the up axis"
    n_grid = int(np.prod(p["palpation_grid"]))
    return f"grid {list(p['palpation_grid'])}: {n_grid}, {n_grid - n} repeated"


def scanner_layout(roi, observe: str, probes, markers: int = 30, seed: int = 0):
    """The observation layout of ``observe`` (``OBSERVE``) on ``roi``, markers drawn with ``marker_seed``
    (:func:`~cbc_ros.core.observations.layout.tracker_layout`); ParameterError for a ROI without a visible surface."""
    try:
        return tracker_layout(roi, observe, probes, markers, np.random.default_rng(seed))
    except ValueError as exc:
        raise ParameterError(f"parameter 'observe' {observe!r}: {exc}") from None


class PhantomScanner(Node):
    """Full model: palpations on request, ground truth for queries."""

    NAME = "phantom_scanner"

    def __init__(self, **kwargs):
        super().__init__(self.NAME, **kwargs)
        p = declare(self, SCENE + PARAMS + BOUNDS)
        self.body = scene = scene_from_config(scene_config(p))          # the configured body
        self._frame, self._tol, self._dtype = p["frame_id"], p["position_tolerance"], float_type(p)
        d = scene.dim
        self.set_exterior_stiffness(p["exterior_stiffness"])
        self.locator = Locator(scene.roi.mesh)
        self.bounds = Bounds.from_params(scene.roi, p)
        self.probes = probe_nodes(scene, p["palpation_points"])
        self.layout = scanner_layout(scene.roi, choice(p, "observe", OBSERVE),
                                     scene.sub.full_to_sub[self.probes], p["markers"], p["marker_seed"])
        self._row = np.full(scene.roi.mesh.n_nodes, -1, np.int64)       # layout row of each observed node
        on = np.flatnonzero(self.layout.node >= 0)
        self._row[self.layout.node[on]] = on
        fixed_rows = self._row[scene.roi.fixed]
        self._fixed_rows = fixed_rows[fixed_rows >= 0]                    # fixed nodes: known exactly
        self.directions = scan_directions(choice(p, "palpation_directions", DIRECTION_KINDS), d,
                                          p["palpation_grid"], scene.roi.up)
        self.d0, self.snr, self.snap = p["palpation_magnitude"], p["snr"], p["snap_distance"]
        self.observe_force = p["observe_force"]
        follow(self, {"palpation_magnitude": "d0", "snr": "snr", "snap_distance": "snap",
                      "observe_force": "observe_force"})
        self.add_post_set_parameters_callback(self._on_parameters)
        self._rng = np.random.default_rng(p["seed"])
        self.n_scans = self.n_received = self.n_grid = 0      # n_grid: scans of the grid (probe_policy)
        self.last_stamp = None                   # (sec, nanosec) of the newest scan
        self.follower = None
        if choice(p, "probe_policy", POLICIES) == "suggested":
            self.follower = SuggestionFollower(d, self._frame, self.get_logger())
            self.create_subscription(String, SUGGESTIONS, self.follower.receive, LATCHED)
        self._obs = self.create_publisher(PointCloud2, "observations", RELIABLE)
        self.meter = LossMeter(self.get_logger())
        self._truth = self.create_publisher(PointCloud2, "ground_truth/deformation", RELIABLE)
        self.create_service(Trigger, "~/scan", self._on_scan)
        for kind, callback in (("force_query", self._on_force), ("displacement_query", self._on_displacement)):
            self.create_subscription(PointCloud2, f"ground_truth/{kind}", self.meter.wrap(kind, callback), RELIABLE)
        diagnostics.attach(self, p["diagnostics_period"], diagnostics.scanner_status)
        self.get_logger().info(f"full model of {scene.full.n_nodes} nodes; {len(self.probes)} probe node(s), "
                               f"{len(self.directions)} distinct directions "
                               f"({direction_source(p, len(self.directions))}); observing "
                               f"{p['observe']} "
                               f"({self.layout.k} points, {int(np.sum(self.layout.node < 0))} off-node)")

    def set_exterior_stiffness(self, factor: float) -> None:
        """Serve the body whose exterior's Young's moduli are ``factor`` x the configured ones."""
        self.scene = scaled_exterior(self.body, float(factor))
        self.solver = LinearSolver(self.scene.K_full, node_dofs(self.scene.fixed, self.scene.dim),
                                   points=self.scene.full.points)
        self.exterior_stiffness = float(factor)

    def _on_parameters(self, params):
        for p in params:
            if p.name == "exterior_stiffness" and p.value != self.exterior_stiffness:
                self.set_exterior_stiffness(p.value)
                self.get_logger().info(f"the body changed: exterior stiffness x {p.value:g}")

    def palpation(self, k: int):
        """Full-mesh probe node and displacement (m) of palpation ``k`` (cycling through the list)."""
        return self.probes[k % len(self.probes)], self.d0 * self.directions[k % len(self.directions)]

    def _on_scan(self, request, response):
        listeners = self._obs.get_subscription_count()
        if listeners == 0:
            response.success, response.message = False, "nobody subscribes to observations yet: scan not taken"
            return response
        node, value, policy = self._next_site()
        u_roi, probe, reaction = palpate(self.solver, self.scene, node, value)
        u_obs = observed(u_roi, self.layout, np.r_[self._row[probe], self._fixed_rows], self.snr, self._rng)
        force, sigma_f = sensed_force(reaction, self.snr, self._rng) if self.observe_force else (None, None)
        header = Header(stamp=self.get_clock().now().to_msg(), frame_id=self._frame)
        self._obs.publish(observation_to_cloud(header, self.scene.roi.mesh.points, u_obs, [probe], self.layout,
                                               force=force, sigma_f=sigma_f))
        self.n_scans += 1
        self.last_stamp = (header.stamp.sec, header.stamp.nanosec)
        response.success = True
        response.message = (f"scan {self.n_scans}: ROI node {probe} (full node {node}) moved by "
                            f"{np.round(value, 9).tolist()} m; stamp {header.stamp.sec}.{header.stamp.nanosec:09d}; "
                            f"{listeners} subscriber(s); {policy}")
        self.get_logger().info(response.message, throttle_duration_sec=1.0)
        return response

    def _next_site(self):
        """Full-mesh node, displacement (m) and the policy in words of the next scan
        (:mod:`cbc_ros.ros.runtime.probe_policy`)."""
        why = ""
        if self.follower is not None:
            s, why = self.follower.choose(self.last_stamp)
            if s is not None:
                node = int(probe_nodes(self.scene, s.point)[0])
                off = float(np.linalg.norm(self.scene.full.points[node] - s.point))
                if off <= self.snap:
                    return node, self.d0 * s.direction, f"suggested: {s.describe()}"
                why = (f"the suggested point {s.point.tolist()} m is {off:.3g} m from the nearest free ROI node, "
                       f"more than snap_distance {self.snap:g} m: another ROI?")
            self.get_logger().info(f"scan {self.n_scans + 1} palpates the grid: {why}")
        node, value = self.palpation(self.n_grid)
        self.n_grid += 1
        return node, value, "grid" + (f" ({why})" if why else "")

    def _on_force(self, msg):
        def solve():
            f_roi = forces_from_cloud(msg, self.scene.roi, self.locator, self._frame, self._tol)
            self.bounds.check_forces(f_roi, "nodal force")
            f = np.zeros((self.scene.full.n_nodes, self.scene.dim))
            f[self.scene.sub.node_map] = f_roi
            return self.solver.solve(f.ravel())[0]
        self._answer(msg, solve)

    def _on_displacement(self, msg):
        def solve():
            nodes, values = displacements_from_cloud(msg, self.scene.roi, self.locator, self._frame, self._tol,
                                                    self.snap)
            self.bounds.check_displacements(values)
            full = self.scene.sub.node_map[nodes]
            return self.solver.solve(extra_dofs=node_dofs(full, self.scene.dim), extra_values=values.ravel())[0]
        self._answer(msg, solve)

    def _answer(self, msg, solve):
        self.n_received += 1
        header = Header(stamp=msg.header.stamp, frame_id=self._frame)
        pts = self.scene.roi.mesh.points
        try:
            u = solve().reshape(-1, self.scene.dim)[self.scene.sub.node_map]
            answer = deformation_to_cloud(header, pts, u, self._dtype)     # packing can fail too (float32)
        except Exception as exc:  # noqa: BLE001  (whatever a query raises: one warning, an empty answer)
            reason = exc if isinstance(exc, (CloudError, ValueError, SolveError)) else f"{type(exc).__name__}: {exc}"
            self.get_logger().warning(f"no ground truth for query: {reason}")
            answer = deformation_to_cloud(header, pts[:0], pts[:0], self._dtype)
        self._truth.publish(answer)

