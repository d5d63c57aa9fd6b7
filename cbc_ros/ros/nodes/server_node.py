"""The deformation_server node: the ROI model answering force and displacement queries.

Topics: ``compliance`` (sub, transient local; only with boundary 'cbc'), ``force_query`` and
``displacement_query`` (sub; with a ``case`` field a batch, :mod:`cbc_ros.ros.msgs.cases`), ``deformation``
(pub; header stamp copied from the query; float fields of ``float_type``), ``contact_query`` (sub) and
``contact`` (pub: the answers at the query's own nodes only, float64), ``roi`` (pub once, transient local:
:mod:`cbc_ros.ros.msgs.roi_cloud`), ``deformation_marker`` (pub, the newest answer at most every
``marker_period`` s, while subscribed: :mod:`cbc_ros.ros.msgs.marker`),
``/diagnostics`` (:mod:`cbc_ros.ros.runtime.diagnostics`).  A query that cannot be answered gets one warning
naming the reason and an empty deformation cloud with its stamp.
A compliance that cannot be used gets one warning and is dropped; the model in use stays.  Compliance is
adopted only while ``estimator_node`` is the topic's only publisher (:mod:`cbc_ros.ros.runtime.provenance`)
and rebuilt at most ``max_rebuild_rate`` times a second (:mod:`cbc_ros.ros.runtime.rebuild`).
Parameter ``model`` picks the layout of the compliance topic, as the estimator's: 'padding' (default;
:mod:`cbc_ros.ros.msgs.padding_cloud`: the padding basis is rebuilt from this ROI on the model-build worker,
once, at start-up) or node-wise springs 'diag' / 'block'
(:func:`cbc_ros.ros.msgs.compliance_cloud.compliance_from_cloud`).
Service ``~/status`` (Trigger, JSON): boundary, model version, ``stamp`` of the compliance in use
([sec, nanosec]; null when there is none: no estimate yet, or a conventional boundary), ``estimate_reset``,
``paths`` (queries answered from the response columns, ``columns``, and by a sparse solve, ``solve``),
``uncertainty``.

Parameter ``loadable`` ('skin', 'all', a node set of the ROI mesh, '' for none) names the nodes whose
response columns (:mod:`cbc_ros.core.cbc.responses`) are built with each model, within ``loadable_mib``:
force queries loaded there and displacement queries prescribed there are products (the capacitance
matrix for displacements); any other query is the solve, as without columns.

``contact_query`` is taken as serialized bytes: a one-point force in the layout of
:func:`~cbc_ros.ros.msgs.cases.cases_to_cloud` is answered from them and the answer published as bytes
(:mod:`cbc_ros.ros.msgs.contact_wire`: no conversion to Python objects either way); every other message is
deserialized and answered by the general path, with every check; bytes that do not deserialize are rejected
with one warning (no answer: there is no stamp to give it).

Parameter ``uncertainty`` (default false): answers of a model whose estimate carries the parameter covariance
also carry the standard deviation of each node's displacement (``sigma_x sigma_y [sigma_z]``), its
:class:`~cbc_ros.core.cbc.uncertainty.PredictiveStd` built with the model on the worker; contact queries then
take the general path; ``~/status`` ``uncertainty`` says whether answers carry sigma, and why not
(:mod:`cbc_ros.ros.runtime.model`).

Parameter ``executor`` ('events', default, or 'single') is the executor :func:`cbc_ros.ros.runtime.plumbing.run`
spins the node in; with 'events' the subscriptions take no MessageInfo (rclpy 7.1.6's EventsExecutor fails on
it), so ``lost`` is not counted.

An empty compliance cloud (the estimator was reset, see :mod:`.estimator_node`) is not an estimate:
the server keeps answering with the last good model (or keeps rejecting queries if it never had
one), logs that the estimate was reset and reports ``estimate_reset: true`` until a new one arrives.

New estimates are factorised on a worker thread (with the ROI's response matrix when it fits
``precompute_mib``, see :mod:`cbc_ros.core.cbc.roi`); the finished solver replaces the old one by a single
reference assignment, so every query is answered by one whole model, old or new.
"""
from __future__ import annotations

import json
import math
import time

from rclpy.node import Node
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from cbc_ros.core.cbc.responses import RESPONSE_BUDGET, BudgetError, Responses
from cbc_ros.core.cbc.roi import PRECOMPUTE_BYTES, RoiSolver
from cbc_ros.core.fem.locate import Locator
from cbc_ros.core.linalg.solve import SolveError
from cbc_ros.core.scene.config import CONVENTIONAL, conventional_boundary, roi_from_config
from ..msgs.cases import (ContactPacker, batch_deformation_to_cloud, cases_from_cloud, contact_kind, empty_contact,
                          has_case)
from ..msgs.compliance_cloud import compliance_from_cloud
from ..msgs.contact_wire import ContactWire
from ..msgs.padding_cloud import MessageError, PaddingEntries, padding_from_cloud, warm_up
from ..msgs.point_cloud import CloudError
from ..msgs.queries import DeformationPacker, deformation_to_cloud, displacements_from_cloud, forces_from_cloud
from ..runtime import diagnostics
from ..runtime.bounds import PARAMS as BOUNDS, Bounds
from ..runtime.overload import LossMeter
from ..runtime.params import (FLOAT_TYPE, MODELS, SCENE, SNAP, ParameterError, Spec, choice, declare, float_type,
                              follow, scene_config)
from ..runtime.plumbing import EXECUTORS, LATCHED, RELIABLE, BatchWorker, wall_timer
from ..runtime.provenance import RESOLVE_S, UNKNOWN_NAME, foreign_publishers
from ..runtime.model import UNCERTAINTY, Model, loadable, spread_of, status
from ..runtime.rebuild import RebuildGate
from ..runtime.publishers import MARKER, MARKER_PERIOD, MarkerPublisher, publish_roi

PARAMS = [
    Spec("boundary", "cbc", f"'cbc' (the estimated compliance) or a conventional one: {', '.join(CONVENTIONAL)}"),
    Spec("model", "padding", "layout of the compliance received, as the estimator's model: 'padding' (padding "
         "moduli; the basis is rebuilt from this ROI) or node-wise springs 'diag' / 'block'"),
    Spec("free_set", "skin", "boundary 'all': the node set left free (every other ROI surface node is fixed)"),
    Spec("precompute_mib", PRECOMPUTE_BYTES / 2**20, "MiB: largest ROI response matrix built with each model "
         "(force queries then cost one small product; 0: never, every force query is a sparse solve)", 0.0, 1e6),
    Spec("max_rebuild_rate", 2.0, "Hz: most models built a second from received compliance; one arriving sooner "
         "waits, and only the newest waiting one is built (0: no limit)", 0.0, 1e3),
    Spec("estimator_node", "compliance_estimator", "the node whose compliance is adopted (a name in this "
         "namespace, or /ns/name): while another node publishes on compliance, every one is dropped; '': any"),
    Spec("loadable", "skin", "nodes whose response columns are built with each model: 'skin' (the ROI's free "
         "surface), 'all', the name of a node set of the ROI mesh, or '' (none); queries loaded there are "
         "products with them, others a sparse solve (~/status counts both)"),
    Spec("loadable_mib", RESPONSE_BUDGET / 2**20, "MiB allowed for the response columns; a model whose columns "
         "would need more answers every query by a solve (one warning)", 0.0, 1e6),
    Spec("executor", "events", "executor the node spins in: 'events' (rclpy.experimental.EventsExecutor: about "
         "half the CPU per query; ~/status 'lost' is not counted) or 'single' (rclpy's SingleThreadedExecutor); "
         "measured in docs/speed_accuracy.md"),
    UNCERTAINTY, SNAP, FLOAT_TYPE, MARKER, MARKER_PERIOD, diagnostics.DIAGNOSTICS,
]


_WARM = object()                               # model-build item: build the padding basis now


class DeformationServer(Node):
    """Answers ROI deformation queries with the current compliance estimate or a conventional BC."""

    NAME = "deformation_server"

    def __init__(self, **kwargs):
        super().__init__(self.NAME, **kwargs)
        p = declare(self, SCENE + PARAMS + BOUNDS)
        self.boundary = choice(p, "boundary", ("cbc",) + CONVENTIONAL)
        self._model_name = choice(p, "model", MODELS)
        self.executor_name = choice(p, "executor", EXECUTORS)   # read by plumbing.run
        info = self.executor_name != "events"      # its callbacks cannot take a MessageInfo: losses not counted
        self.roi = roi_from_config(scene_config(p), need_interface=self.boundary == "cbc")
        self._frame, self._tol, self.snap = p["frame_id"], p["position_tolerance"], p["snap_distance"]
        self._precompute = int(p["precompute_mib"] * 2**20)
        self._loadable, self._loadable_bytes = loadable(self.roi, p["loadable"]), int(p["loadable_mib"] * 2**20)
        self.paths = {"columns": 0, "solve": 0}  # load cases per path, over every model
        follow(self, {"snap_distance": "snap"})
        self.locator = Locator(self.roi.mesh)
        self.bounds = Bounds.from_params(self.roi, p)
        self._dtype = float_type(p)
        self.uncertainty = p["uncertainty"]
        self._packers = {s: DeformationPacker(self.roi.mesh.points, self._dtype, s)
                         for s in {False, self.uncertainty}}
        self._contact_packer = ContactPacker()
        self._wire = ContactWire(self._frame, self.roi.mesh.n_nodes, self.roi.dim, serialize_message,
                                 deserialize_message)                # contact_query's fast path
        self._marker = MarkerPublisher(self, self.roi.mesh, p["marker_period"]) if p["marker"] else None
        self.model = None                        # replaced whole, never mutated
        self.n_received = self.n_rejected = self.n_foreign = 0
        self._gate, self._estimator = RebuildGate(p["max_rebuild_rate"]), p["estimator_node"]
        self.estimate_reset = False
        self._pub = self.create_publisher(PointCloud2, "deformation", RELIABLE)
        self._contact_pub = self.create_publisher(PointCloud2, "contact", RELIABLE)
        self.meter = LossMeter(self.get_logger())
        self._worker = BatchWorker(self._build, self._on_error, "model-build")
        if self.boundary == "cbc":
            if self._model_name == "padding":
                self._worker.put(_WARM)           # the padding basis (seconds in 3D), before the first estimate
            self._held, self._held_since = None, 0.0          # a compliance waiting for the graph to name its writer
            self._comp_sub = self.create_subscription(PointCloud2, "compliance", self._on_compliance, LATCHED)
            wall_timer(self, 0.05, self._check_held)
            if self._gate.interval:
                wall_timer(self, min(self._gate.interval, 0.1), self._on_rebuild_due)
        else:
            kw = conventional_boundary(self.roi, self.boundary, p["free_set"])
            solver = RoiSolver(self.roi, **kw, precompute_bytes=self._precompute)
            self.model = Model(solver, 1, self.boundary, None, self._responses(solver),
                               *spread_of(self.uncertainty, self.roi, None, solver))
        for topic, callback in (("force_query", self._on_force), ("displacement_query", self._on_displacement),
                                ("contact_query", self._on_contact)):
            self.create_subscription(PointCloud2, topic, self.meter.wrap(topic, callback, info=info), RELIABLE,
                                     raw=topic == "contact_query")     # serialized bytes: _on_contact
        self.create_service(Trigger, "~/status", self._on_status)
        self._roi_pub = publish_roi(self, self.roi, self._frame, self._dtype)          # latched, once
        diagnostics.attach(self, p["diagnostics_period"], diagnostics.server_status)
        self.get_logger().info(f"ROI of {self.roi.mesh.n_nodes} nodes, boundary {self.boundary!r}"
                               + (": ready" if self.model else ": waiting for a compliance estimate"))

    def _on_compliance(self, msg):
        self.n_received += 1
        self._held, self._held_since = msg, time.monotonic()     # a newer one replaces one still held
        self._check_held()

    def _check_held(self):
        """Adopt or drop the held compliance once every writer on the topic is named (:mod:`.provenance`): a
        writer still unnamed after ``RESOLVE_S`` counts as foreign."""
        msg = self._held
        if msg is None:
            return
        foreign, unresolved = foreign_publishers(self, self._comp_sub.topic_name, self._estimator)
        if unresolved and not foreign and time.monotonic() - self._held_since < RESOLVE_S:
            return                                     # discovery has not named a writer yet: wait for the graph
        self._held = None
        if unresolved:
            foreign = foreign + [f"{UNKNOWN_NAME} (unnamed after {RESOLVE_S:g} s)"]
        if foreign:
            self.n_foreign += 1
            self.get_logger().warning(f"compliance dropped, model unchanged: {', '.join(foreign)} publish(es) on "
                                      f"{self._comp_sub.topic_name} besides estimator_node {self._estimator!r}",
                                      throttle_duration_sec=5)
            return
        try:
            if self._model_name == "padding":     # checked here; the basis is matched on the worker
                comp = padding_from_cloud(msg, self.roi, self._frame, allow_empty=True)
            else:
                comp = compliance_from_cloud(msg, self.roi, self.locator.nodes, self._frame, self._tol,
                                             self._model_name, allow_empty=True)
        except Exception as exc:  # noqa: BLE001  (whatever is wrong with a message, the server stays up)
            self.n_rejected += 1
            self.get_logger().warning(f"compliance dropped, model unchanged: {type(exc).__name__}: {exc}")
            return
        if self._gate.offer(comp, time.monotonic()):   # None (a reset) too: in order with the estimates
            self._worker.put(comp)

    def _on_rebuild_due(self):
        self._gate.due(time.monotonic(), self._worker.put)   # the newest compliance held back by max_rebuild_rate

    def _build(self, items):
        if any(i is _WARM for i in items):
            t0 = time.monotonic()
            warm_up(self.roi)
            self.get_logger().info(f"padding basis built in {time.monotonic() - t0:.2f} s")
            items = [i for i in items if i is not _WARM]
            if not items:
                return
        comps = [c for c in items if c is not None]
        if comps:
            comp = entries = comps[-1]            # older estimates in the batch are superseded
            if isinstance(comp, PaddingEntries):
                try:
                    comp = comp.compliance(self.roi)  # basis built (cached) here, never in the query path
                except MessageError:
                    self.n_rejected += 1              # it does not fit this ROI's basis
                    raise
            t0 = time.monotonic()
            solver = RoiSolver(self.roi, comp, precompute_bytes=self._precompute)
            spread = spread_of(self.uncertainty, self.roi, comp, solver, getattr(entries, "fractions", None))
            first, version = self.model is None, self.model.version + 1 if self.model else 1
            self.estimate_reset = items[-1] is None   # before the swap: no one sees the new model with a stale flag
            self.model = Model(solver, version, "cbc", tuple(comp.meta["stamp"]), self._responses(solver), *spread)
            text = f"model version {version} in use (estimate stamp {list(comp.meta['stamp'])}, built in " \
                   f"{time.monotonic() - t0:.2f} s)"
            self.get_logger().info(text + ": ready") if first else self.get_logger().info(text, throttle_duration_sec=1)
        else:
            self.estimate_reset = True                # only resets in this batch
        if self.estimate_reset:
            model = self.model
            kept = f"still serving model version {model.version} (stamp {list(model.stamp)})" if model else \
                "no model yet"
            self.get_logger().info(f"empty compliance: the estimate was reset upstream; {kept} until a new "
                                   "estimate arrives")

    def _responses(self, solver):
        """The response columns of the loadable nodes for a new model, or None (none declared, over budget)."""
        if self._loadable is None:
            return None
        try:
            return Responses(solver, self._loadable, budget=self._loadable_bytes, counts=self.paths)
        except BudgetError as exc:
            self.get_logger().warning(f"no response columns, every query solves: {exc}", once=True)
            return None

    def _on_error(self, exc):
        self.get_logger().warning(f"compliance not used, model unchanged: {type(exc).__name__}: {exc}")

    def _on_force(self, msg):
        if has_case(msg):
            return self._on_cases(msg, "force", False)

        def solve(model):
            forces = forces_from_cloud(msg, self.roi, self.locator, self._frame, self._tol)
            self.bounds.check_forces(forces, "nodal force")
            return self._count(model, model.forces(forces)), None
        self._answer(msg, solve)

    def _on_displacement(self, msg):
        if has_case(msg):
            return self._on_cases(msg, "displacement", False)

        def solve(model):
            nodes, values = displacements_from_cloud(msg, self.roi, self.locator, self._frame, self._tol, self.snap)
            self.bounds.check_displacements(values)
            return self._count(model, model.displace(nodes, values)), nodes
        self._answer(msg, solve)

    def _count(self, model, u):
        if model.responses is None:               # the Responses count their own answers
            self.paths["solve"] += 1
        return u

    def _answer(self, msg, solve):
        self.n_received += 1
        model = self.model                        # one reference for the whole answer
        header = Header(stamp=msg.header.stamp, frame_id=self._frame)
        try:
            if model is None:
                raise CloudError("no compliance estimate received yet")
            u, held = solve(model)
            sigma = model.sigma(u, held)
            answer = self._packers[sigma is not None].pack(header, u, sigma)    # packing can fail too (float32)
        except Exception as exc:  # noqa: BLE001  (whatever a query raises: one warning, an empty answer)
            self._reject(msg, exc)
            answer, u = self._empty_deformation(header), None
        self._pub.publish(answer)
        if self._marker is not None and u is not None:
            self._marker.publish(header, u)

    def _on_contact(self, raw: bytes):
        """A ``contact_query`` as serialized bytes: a one-point force query in the client's layout is answered from
        the bytes (:mod:`..msgs.contact_wire`), any other message is deserialized and read by :meth:`_on_cases`
        with every check; bytes that do not deserialize are rejected with the reason (no stamp to answer with)."""
        answer = self._contact_fast(raw)
        if answer is not None:
            self.n_received += 1
            self._contact_pub.publish(answer)
            return
        try:
            msg = deserialize_message(raw, PointCloud2)
        except Exception as exc:  # noqa: BLE001  (whatever the bytes are, the server stays up)
            self.n_received += 1
            self.n_rejected += 1
            self.get_logger().warning(f"contact query not answered: its {len(raw)} bytes do not deserialize as a "
                                      f"PointCloud2 ({type(exc).__name__}: {exc})")
            return
        self._on_cases(msg, None, True)

    def _contact_fast(self, raw: bytes):
        """The answer's bytes of a one-point contact force query the fast path takes, else None: the layout of
        ``cases_to_cloud``, a ROI node with response columns, finite components within ``max_force`` (anything
        else is left to the general path, which answers it or says why not)."""
        model, wire = self.model, self._wire
        if model is None or model.responses is None or not wire.enabled or model.spread is not None:
            return None                            # (an answer with sigma needs the field: the general path)
        got = wire.query(raw)
        if got is None:
            return None
        stamp, node, f = got
        fx, fy, fz = f
        if (node >= wire.n or not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz))
                or (wire.dim == 2 and fz != 0.0) or not math.hypot(fx, fy, fz) <= self.bounds.force):
            return None
        u = model.responses.contact_one(node, f if wire.dim == 3 else (fx, fy))
        return None if u is None else wire.answer(stamp, node, u)

    def _on_cases(self, msg, kind, contact):
        """A batch (``case`` field) or contact-only query: every case answered in one cloud."""
        self.n_received += 1
        model = self.model
        header = Header(stamp=msg.header.stamp, frame_id=self._frame)
        try:
            if model is None:
                raise CloudError("no compliance estimate received yet")
            kind = kind or contact_kind(msg)
            cases = cases_from_cloud(msg, self.roi, self.locator, self._frame, self._tol, self.snap, kind)
            check = self.bounds.check_forces if kind == "force" else self.bounds.check_displacements
            check(cases.values, kind)
            a, sigma = model.cases(cases, contact, self.paths)
            out = self._contact_packer.pack(header, cases, a.contact, a.reactions, sigma) if contact else \
                batch_deformation_to_cloud(header, self.roi.mesh.points, a.u, self._dtype, sigma)
        except Exception as exc:  # noqa: BLE001  (as in _answer)
            self._reject(msg, exc)
            out = empty_contact(header) if contact else self._empty_deformation(header)
        (self._contact_pub if contact else self._pub).publish(out)

    def _reject(self, msg, exc):
        self.n_rejected += 1
        reason = exc if isinstance(exc, (CloudError, ValueError, SolveError)) else f"{type(exc).__name__}: {exc}"
        self.get_logger().warning(f"query at t={msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d} "
                                  f"not answered: {reason}")

    def _empty_deformation(self, header):
        empty = self.roi.mesh.points[:0]
        return deformation_to_cloud(header, empty, empty, self._dtype)

    def _on_status(self, request, response):
        model = self.model
        response.success = model is not None
        stamp = list(model.stamp) if model and model.stamp is not None else None
        response.message = json.dumps({"boundary": self.boundary, "version": model.version if model else 0,
                                       "stamp": stamp, "estimate_reset": self.estimate_reset,
                                       "received": self.n_received, "rejected": self.n_rejected,
                                       "foreign": self.n_foreign, **self._gate.status(),
                                       "paths": dict(self.paths), "uncertainty": status(model, self.uncertainty),
                                       **self.meter.status()})
        return response

    def wait_idle(self, timeout=None) -> bool:
        """Block until every accepted compliance (or reset) is handled, one held back by ``max_rebuild_rate``
        included (tests, scripts; released here when due, also while nothing spins the node)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while self._gate.pending:
            if deadline is not None and time.monotonic() >= deadline:
                return False
            if self._gate.due(time.monotonic(), self._worker.put) is None:
                time.sleep(0.01)
        return self._worker.wait_idle(None if deadline is None else max(0.0, deadline - time.monotonic()))

    def destroy_node(self):
        """Stop the worker, then destroy the node."""
        self._worker.stop()
        return super().destroy_node()

