"""The compliance_estimator node: observations in, the compliance estimate out (latched) and on disk.

Topics: ``observations`` (sub, PointCloud2), ``compliance`` (pub, transient local, depth 1; header stamp
= the newest observation taken in; layout: node-wise springs for ``model`` 'diag' / 'block'
(:func:`cbc_ros.ros.msgs.compliance_cloud.compliance_to_cloud`), padding moduli for the default 'padding'
(:mod:`cbc_ros.ros.msgs.padding_cloud`)).  Services (std_srvs/Trigger), node-private: ``~/reset`` (forget
every observation and delete the state file; ``/compliance_estimator/reset`` by default), ``~/status`` (JSON:
observation count, rejected messages, estimator, ``uncertainty``: whether the last estimate published carries
the parameter covariance; ``publish_uncertainty`` puts it there, :mod:`cbc_ros.ros.runtime.quality`).
An observation without a manipulated node, or with a fixed one, is rejected (:mod:`cbc_ros.core.cbc.assumptions`),
as is one the estimator cannot take (a partial one for the equation-error fit, one whose points cannot
constrain the estimate: the estimator's ``admit``).
Observation clouds may hold any subset of the ROI, at nodes or between them
(:mod:`cbc_ros.ros.msgs.observation_cloud`);
``observe`` declares what the node will be fed and is checked against the estimator at start-up.  Health on
``/diagnostics`` (:mod:`cbc_ros.ros.runtime.diagnostics`).
Changes of the body (:mod:`cbc_ros.core.cbc.change`): ``forget_half_life`` lets old observations lose weight;
``change_action`` ('off', 'warn', 'drop', 'downweight') tests every observation against the current
estimate's prediction; a detected change is a WARN log line and is counted in ``~/status`` and
``/diagnostics`` (``change``), and 'drop' / 'downweight' make the estimate follow the new body.
Validation runs in the callback; updates and fits run on a worker thread, in arrival order (a burst
of observations is fitted once).  A reset publishes an empty compliance cloud (the same fields, no
points; stamp: the time of the reset), so that late joiners get "no estimate" rather than the
pre-reset one; the next observation brings a new estimate.
Persistence (``persist``, default true): the estimate and the statistics are written to ``state_file``
after every fit, before the estimate is published (:mod:`cbc_ros.ros.runtime.fit_loop`; observations are journaled
when accepted, before they are queued, :mod:`cbc_ros.ros.runtime.journal`), and reloaded at start-up; ``-p persist:=false`` keeps nothing
(rcl cannot parse an empty ``-p state_file:=``; in a parameter file ``state_file: ''`` also turns it off).
Where to palpate next (``suggest*`` parameters): the service ``~/suggest`` and the latched topic ``~/suggestions``
(std_msgs/String JSON), computed on the worker after a fit (:mod:`cbc_ros.ros.runtime.suggestions`).
"""
from __future__ import annotations

import json
import os
import threading

from rclpy.node import Node
from scipy.spatial import cKDTree
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header, String
from std_srvs.srv import Trigger

from cbc_ros.core.cbc import registry
from cbc_ros.core.cbc.assumptions import check_assumptions
from cbc_ros.core.cbc.change import CHANGE_ACTIONS, DEFAULT_THRESHOLD, ChangeDetector
from cbc_ros.core.cbc.estimators import ObservationError
from cbc_ros.core.scene.config import roi_from_config
from ..msgs.compliance_cloud import compliance_to_cloud
from ..msgs.observation_cloud import LayoutCache, observation_from_cloud
from ..msgs.padding_cloud import warm_up
from ..msgs.point_cloud import CloudError
from ..msgs.rules import observation_stamp
from ..runtime import diagnostics, quality, state
from ..runtime.bounds import PARAMS as BOUNDS, Bounds
from ..runtime.fit_loop import FitLoop
from ..runtime.journal import Journal
from ..runtime.overload import LossMeter
from ..runtime.params import (MODELS, OBSERVE, SCENE, Spec, check_estimator_model, choice, declare, expand,
                              scene_config)
from ..runtime.plumbing import LATCHED, RELIABLE, BatchWorker
from ..runtime.restore import restore
from ..runtime.suggestions import PARAMS as SUGGEST, Suggester, suggest_config

PARAMS = [
    Spec("estimator", "output_error", "'output_error' (noise-robust) or 'equation_error' (the paper's)"),
    Spec("model", "padding", "'padding' (coupled: moduli of condensed virtual paddings; output_error only) or "
         "a spring block per interface node: 'diag' or 'block'"),
    Spec("alpha", 0.0, "output_error, models diag and block: relative ridge weight towards the equation-error "
         "prior", 0.0, 1e6),
    Spec("force_weight", 1.0, "output_error (every model): weight of the measured probe forces' misfit "
         "(1: chi^2 when observations carry sigma and sigma_f, else force and displacement data weigh alike)",
         0.0, 1e6),
    Spec("persist", True, "keep the estimate and its statistics in state_file and reload them at start-up; "
         "false: nothing is read or written (persist:=false; an empty state_file cannot be given with -p)"),
    Spec("state_file", "$ROS_HOME/cbc_ros/compliance.json",
         "where persist keeps the estimate + statistics ($ROS_HOME defaults to ~/.ros)"),
    Spec("observe", "nodes", "the observation layout it is fed: 'nodes' (every ROI node), 'surface' or 'markers' "
         "(partial: any subset of the ROI, at nodes or between them); checked at start-up: the equation-error "
         "estimator needs 'nodes'"),
    Spec("load_tolerance", 0.0, "reject an observation whose free-surface or interior nodes carry a load: largest "
         "|K u| there relative to the manipulated nodes' (noise-free data: ~1e-13; SNR 20: 2-8); 0: off",
         0.0, 1e9),
    Spec("forget_half_life", 0.0, "observations after which an observation's weight in the statistics halves "
         "(exponential forgetting); 0: every observation counts forever", 0.0, 1e9),
    Spec("fit_quality", "full", "model padding: the quality report of each estimate in ~/status, /diagnostics "
         "and the fit's log line: 'full' (residual, force-answer spread, and leave-one-probe-out while no "
         "observation waits), 'quick' (no leave-one-probe-out) or 'off'"),
    Spec("change_action", "warn", "on a detected change of the body (prediction residual r above "
         "change_threshold): 'drop' the old observations, 'downweight' them, 'warn' only, or 'off' (no test)"),
    Spec("change_threshold", DEFAULT_THRESHOLD, "normalised prediction residual above which an observation "
         "signals a change (r is about 1 without one; docs/results.md, Tracking)", 1.01, 1e9),
    quality.PUBLISH_UNCERTAINTY, diagnostics.DIAGNOSTICS,
]
CHANGE_CHOICES = ("off",) + CHANGE_ACTIONS


class ComplianceEstimator(Node):
    """Keeps the compliance estimate of the configured ROI current from observed displacements."""

    NAME = "compliance_estimator"

    def __init__(self, **kwargs):
        super().__init__(self.NAME, **kwargs)
        os.environ.setdefault("ROS_HOME", os.path.expanduser("~/.ros"))
        p = declare(self, SCENE + PARAMS + SUGGEST + BOUNDS)
        self._kind, model = choice(p, "estimator", state.ESTIMATORS), choice(p, "model", MODELS)
        check_estimator_model(self._kind, model)
        self._observe = choice(p, "observe", OBSERVE)
        state.check_observe(self._kind, model, self._observe, p["load_tolerance"])
        self._padding = model == "padding"
        self._uncertainty = quality.check_uncertainty(p["publish_uncertainty"], model, p["fit_quality"])
        self.uncertainty = quality.published(None, self._uncertainty)   # of the last estimate published
        self.roi = roi_from_config(scene_config(p), need_interface=True)
        self._frame, self._tol, self._load_tol = p["frame_id"], p["position_tolerance"], p["load_tolerance"]
        self._path = expand(p["state_file"]) if p["persist"] and p["state_file"] else ""
        if self._path:
            state.make_directory(self._path)
        self.estimator = state.make_estimator(self._kind, self.roi, model, p["alpha"], p["forget_half_life"],
                                              p["force_weight"])
        if choice(p, "change_action", CHANGE_CHOICES) != "off":
            self.estimator = ChangeDetector(self.estimator, p["change_action"], p["change_threshold"],
                                            on_change=self._on_change)
        self._tree = cKDTree(self.roi.mesh.points)
        self.layouts = LayoutCache(self.roi, self._tol, tree=self._tree)
        self.bounds = Bounds.from_params(self.roi, p)
        self.n_received = self.n_rejected = 0
        self.latest = None                      # (Compliance, stamp) last published
        self._pub = self.create_publisher(PointCloud2, "compliance", LATCHED)
        self.meter = LossMeter(self.get_logger())
        ranked = self.create_publisher(String, "~/suggestions", LATCHED)
        self._suggest = Suggester(suggest_config(p, self.roi, model, p["fit_quality"]), self.estimator,
                                  lambda text: ranked.publish(String(data=text)), self.get_logger(),
                                  lambda: self.latest, lambda: not self._worker.waiting(),
                                  lambda item: self._worker.put(item), self._frame, self._padding)
        self._journal = Journal(self._path) if self._path else None
        self._after = 0                         # the last journal record the restored estimate includes
        replay = self._restore()
        self._counted, self._accepting = threading.Lock(), threading.Lock()   # _accepting: journal and queue order
        self._ready = threading.Event()         # the estimator's admit is cheap (the padding basis is built)
        if not self._padding:
            self._ready.set()
        self._loop = FitLoop(self.estimator, self._path, self._publish, self.get_logger(), self._warm, self._journal,
                             self._reject, self.latest[1] if self.latest else None, self._after,
                             choice(p, "fit_quality", quality.MODES), lambda: not self._worker.waiting(),
                             self._uncertainty)
        self._worker = BatchWorker(self._suggest.wrap(self._loop.handle), self._on_error, "compliance-fit")
        if self._padding:
            self._worker.put(("warm",))           # the padding basis (seconds in 3D) before the first fit
        if replay:
            self._worker.put(("replay", replay))
        self.create_subscription(PointCloud2, "observations", self.meter.wrap("observations", self._on_observation),
                                 RELIABLE)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.create_service(Trigger, "~/status", self._on_status)
        self.create_service(Trigger, "~/suggest", self._suggest.on_request)
        diagnostics.attach(self, p["diagnostics_period"], diagnostics.estimator_status)
        self.get_logger().info(f"estimating {p['model']} compliance ({self._kind}) on {self.roi.interface.size} "
                               f"interface nodes of a {self.roi.mesh.n_nodes}-node ROI")

    def _restore(self) -> list:
        """Load the state file, publish its estimate; the journal's newer observations to replay."""
        got = restore(self._path, self.estimator, self._journal, self._cloud, self.get_logger(), self.roi,
                      self.bounds, self.layouts)
        self._after = got.after
        if got.comp is not None:
            self._pub.publish(got.msg)
            self.latest = (got.comp, list(got.comp.meta["stamp"]))
        return got.replay

    def _on_observation(self, msg):
        self.n_received += 1
        try:
            stamp = observation_stamp(msg.header)
            obs = observation_from_cloud(msg, self.roi, self._tree, self._frame, self._tol, self.layouts)
            self.bounds.check_observation(obs)
            check_assumptions(self.roi, obs.u, obs.manipulated, self._load_tol, obs.layout)
            admitted = obs.layout.full or self._ready.is_set()
            if admitted:                         # what this estimator can take (partial, enough information)
                self.estimator.admit(obs)
        except (CloudError, ObservationError) as exc:
            self._reject(str(exc))
            return
        except Exception as exc:  # noqa: BLE001  (whatever a parser raises, the node stays up)
            self._reject(f"{type(exc).__name__}: {exc}")
            return
        with self._accepting:                    # on disk before it waits behind the warm-up or a fit
            self._worker.put(("obs", obs, stamp, admitted, self._loop.accept(obs, stamp)))

    def _reject(self, reason: str) -> None:
        """Count and log an observation that is not taken in (the callback's checks, or the worker's admit)."""
        with self._counted:
            self.n_rejected += 1
        self.get_logger().warning(f"observation dropped: {reason}")

    def _warm(self) -> None:
        """On the worker, before the first fit: the padding basis (seconds in 3D)."""
        warm_up(self.roi, self.estimator.thicknesses)
        self.estimator.basis                     # noqa: B018  (the estimator's own reference to it)
        self._ready.set()

    def _on_change(self, decision: dict) -> None:
        """A change of the body detected (on the worker): the WARN line."""
        self.get_logger().warning(f"change of the body at observation {decision['observation']}: prediction "
                                  f"residual r = {decision['r']:.3g} above {self.estimator.threshold:g}; "
                                  f"action: {decision['action']}")

    def _on_reset(self, request, response):
        with self._accepting:                    # forgets the journal records of what came before it
            self._worker.put(("reset", self._journal.seq if self._journal is not None else 0))
        response.success, response.message = True, "reset queued after the observations already received"
        return response

    def _on_status(self, request, response):
        latest = self.latest[1] if self.latest else None
        response.success = True
        response.message = json.dumps({"n_observations": self.estimator.n_observations,
                                       "received": self.n_received, "rejected": self.n_rejected,
                                       "estimator": self._kind, "model": self.estimator.model,
                                       "observe": self._observe, "layouts": {"hits": self.layouts.hits,
                                                                             "misses": self.layouts.misses},
                                       "stamp": latest, "interface_nodes": int(self.roi.interface.size),
                                       **self._loop.status(), "bounds": self.bounds.as_dict(),
                                       **self.meter.status(), "change": diagnostics.change_status(self.estimator),
                                       "uncertainty": self.uncertainty})
        return response

    def _cloud(self, comp, stamp):
        header = Header(frame_id=self._frame)
        header.stamp.sec, header.stamp.nanosec = int(stamp[0]), int(stamp[1])
        if self._padding:
            labels = self.estimator.basis.labels if comp is not None else ()
            msg, self.uncertainty = quality.padding_cloud(header, comp, labels, self._uncertainty, self.get_logger())
            return msg
        return compliance_to_cloud(header, comp, self.roi.mesh.points)

    def _publish(self, comp, stamp):
        """Publish ``comp`` (None: the empty "no estimate" cloud) with ``stamp`` (sec, nanosec; None: now)."""
        stamp = self._now() if stamp is None else stamp
        self._pub.publish(self._cloud(comp, stamp))
        self.latest = (comp, list(stamp)) if comp is not None else None

    @property
    def persist_error(self):
        """Why the last journal append or save failed; None while the state file is current."""
        return self._loop.persist_error

    @property
    def n_persist_errors(self) -> int:
        """Failed saves (and journal appends) so far, for /diagnostics."""
        return self._loop.n_persist_errors

    def _now(self):
        t = self.get_clock().now().nanoseconds
        return t // 10**9, t % 10**9

    def _on_error(self, exc):
        self.get_logger().error(f"compliance worker failed, estimate unchanged: {type(exc).__name__}: {exc}")

    def wait_idle(self, timeout=None) -> bool:
        """Block until every accepted observation is in the estimate (tests, scripts)."""
        return self._worker.wait_idle(timeout)

    def destroy_node(self):
        """Stop the worker, then destroy the node."""
        self._worker.stop()
        return super().destroy_node()

