"""Health on ``/diagnostics`` (diagnostic_msgs/DiagnosticArray), the way ROS tools (rqt_robot_monitor,
diagnostic_aggregator) read it: one DiagnosticStatus per node every ``diagnostics_period`` seconds.

Status ``name`` ``<node's fully qualified name without the leading slash>: <task>``, ``hardware_id`` the
frame id, ``level`` OK or WARN, a one-line ``message`` and string ``values`` (key/value); the keys of each
node are listed in docs/interfaces.md and built by :func:`server_status`, :func:`estimator_status` and
:func:`scanner_status` from the node's counters.  The period is wall-clock time (a steady timer), so the reports
go on under ``use_sim_time`` without ``/clock``; the header stamp and the ages are the node's clock.
"""
from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Header

from cbc_ros.core.cbc.change import ChangeDetector
from . import quality
from .params import Spec
from .plumbing import wall_timer

DIAGNOSTICS = Spec("diagnostics_period", 1.0, "s between health reports on /diagnostics "
                   "(diagnostic_msgs/DiagnosticArray); 0: none", 0.0, 3600.0)
#: /diagnostics as diagnostic_updater publishes it: reliable, volatile, depth 10.
QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
OK, WARN = DiagnosticStatus.OK, DiagnosticStatus.WARN


def attach(node, period: float, collect):
    """Publish ``collect(node)`` -> ``(task, level, message, values)`` every ``period`` s (0: never)."""
    if period <= 0:
        return None
    pub = node.create_publisher(DiagnosticArray, "/diagnostics", QOS)
    name = node.get_fully_qualified_name().lstrip("/")
    frame = node.get_parameter("frame_id").value

    def publish():
        task, level, message, values = collect(node)
        status = DiagnosticStatus(level=level, name=f"{name}: {task}", message=message, hardware_id=frame,
                                  values=[KeyValue(key=k, value=_text(v)) for k, v in values.items()])
        pub.publish(DiagnosticArray(header=_header(node), status=[status]))
    return wall_timer(node, period, publish)


def _header(node):
    return Header(stamp=node.get_clock().now().to_msg())


def _text(value) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def age(node, stamp):
    """Seconds from ``stamp`` ([sec, nanosec]) to the node's clock now; None without a stamp."""
    if stamp is None:
        return None
    return node.get_clock().now().nanoseconds * 1e-9 - (stamp[0] + stamp[1] * 1e-9)


def overloaded(node) -> int:
    """Messages the node lost because it was busy: the sum of ``node.meter.lost`` (messages lost per topic
    before the callback) where the node keeps such a meter, else ``node.n_overloaded``, else 0."""
    meter = getattr(node, "meter", None)
    if meter is not None:
        return int(sum(meter.lost.values()))
    return int(getattr(node, "n_overloaded", 0))


def _counts(node) -> dict:
    return {"received": node.n_received, "rejected": node.n_rejected, "overloaded": overloaded(node)}


def server_status(node):
    """deformation_server: the model in use, its estimate's age, the query counters."""
    model = node.model
    stamp = list(model.stamp) if model and model.stamp is not None else None
    values = {"boundary": node.boundary, "model_version": model.version if model else 0,
              "estimate_stamp": stamp and f"{stamp[0]}.{stamp[1]:09d}", "estimate_age_s": age(node, stamp),
              "estimate_reset": node.estimate_reset, **_counts(node), "foreign": node.n_foreign,
              **node._gate.status()}
    if model is None:
        return "model", WARN, "no compliance estimate yet: queries are rejected", values
    if node.estimate_reset:
        return "model", WARN, f"estimate reset upstream; serving model version {model.version}", values
    return "model", OK, f"serving model version {model.version} ({model.source})", values


def estimator_status(node):
    """compliance_estimator: observations in the estimate, its age, persistence errors (WARN while the last
    journal append or save failed; the count stays in ``persistence_errors``)."""
    stamp = node.latest[1] if node.latest else None
    errors = getattr(node, "n_persist_errors", 0)
    values = {"n_observations": node.estimator.n_observations,
              "estimate_stamp": stamp and f"{stamp[0]}.{stamp[1]:09d}", "estimate_age_s": age(node, stamp),
              **_counts(node), "persistence_errors": errors, "state_file": node._path or "none"}
    change = change_status(node.estimator)
    if change is not None:
        values.update(change_detections=change["changes"], change_action=change["action"])
    problem = getattr(node, "persist_error", None)
    if problem:                                  # WARN while the state file is behind, OK after a good save
        return "estimate", WARN, f"state file write failed ({errors} failure(s) so far): {problem}", values
    if stamp is None:
        return "estimate", OK, "no estimate yet: waiting for observations", values
    loop = getattr(node, "_loop", None)
    report = getattr(loop, "quality", None)
    if report:
        values.update({f"fit_{k}": v for k, v in report.items()})
        flag = quality.problem(report)
        if flag:
            return "estimate", WARN, f"estimate of {node.estimator.n_observations} observation(s): {flag}", values
    if change is not None and change["last_change"]:       # the newest observation signalled a change
        return "estimate", WARN, (f"estimate of {node.estimator.n_observations} observation(s); "
                                  f"{change['changes']} change(s) of the body detected"), values
    return "estimate", OK, f"estimate of {node.estimator.n_observations} observation(s)", values


def scanner_status(node):
    """phantom_scanner: scans taken, ground-truth queries answered."""
    values = {"scans": node.n_scans, "ground_truth_queries": node.n_received,
              "overloaded": overloaded(node), "exterior_stiffness": getattr(node, "exterior_stiffness", 1.0)}
    return "scanner", OK, f"{node.n_scans} scan(s) taken", values


def change_status(estimator) -> dict | None:
    """The change detector's counters and last test (None when ``estimator`` is no ChangeDetector:
    ``change_action`` 'off')."""
    if not isinstance(estimator, ChangeDetector):
        return None
    det = estimator
    return {**det.counts, "action": det.action, "threshold": det.threshold, "last_r": det.last.get("r"),
            "last_change": bool(det.last.get("change", False)), "forget_half_life": det.forget_half_life}
