"""DeformationClient: query the deformation server from a planner's own node, without blocking it.

    client = DeformationClient(node)                    # topics relative to the node's namespace
    future = client.query_force(forces, nodes=[12, 40], timeout=1.0)
    future.add_done_callback(on_answer)                 # or: await future in an async callback
    ...
    answer = future.result()                            # Deformation(nodes, u, stamp)
    haptic = client.query_contact("force", [[0, 0, -0.5]], nodes=[12])          # Contact(nodes, case, u, f, stamp)
    plans = client.query_batch("force", candidates, nodes=[12])  # candidates (q, k, d): Batch(nodes, u (q, n, 3))
    truth = DeformationClient(node, **topics(GROUND_TRUTH))   # the phantom_scanner's full model
    roi = RoiListener(node)                             # cbc_ros.ros.msgs.roi_cloud: the server's ROI, .roi


The future is an ``rclpy.task.Future`` completed from the answer subscription's callback (answers are
matched to questions by header stamp; every query gets a fresh one), or failed with
``QueryTimeout`` by a timer, or with ``QueryRejected`` when the server answers with an empty cloud.
Nothing here waits inside a callback; :func:`wait` is for scripts whose executor spins elsewhere.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
from rclpy.task import Future
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from .msgs.cases import batch_from_cloud, cases_to_cloud, contact_from_cloud
from .msgs.point_cloud import CloudError
from .msgs.queries import deformation_from_cloud, query_to_cloud, sigma_from_cloud
from .runtime.plumbing import RELIABLE


#: Prefix of the phantom_scanner's ground-truth topics (``ground_truth/force_query`` ...).
GROUND_TRUTH = "ground_truth"


def topics(prefix: str = "") -> dict:
    """The DeformationClient topic arguments of a deformation interface under ``prefix`` ('' : the server's)."""
    head = f"{prefix.rstrip('/')}/" if prefix else ""
    return {"force_topic": f"{head}force_query", "displacement_topic": f"{head}displacement_query",
            "answer_topic": f"{head}deformation", "contact_topic": f"{head}contact_query",
            "contact_answer_topic": f"{head}contact"}


class QueryTimeout(TimeoutError):
    """No answer within the query's timeout."""


class QueryRejected(RuntimeError):
    """The server could not answer (its log says why)."""


@dataclass
class Deformation:
    """An answer: ROI nodes, their displacements (q, 3) in m, the query's stamp (sec, nanosec), and the
    displacements' standard deviation (q, d) in m when the server sends it (``uncertainty``; else None)."""

    nodes: np.ndarray
    u: np.ndarray
    stamp: tuple
    sigma: np.ndarray | None = None


@dataclass
class Contact:
    """A contact-only answer, per query point in query order: ROI node, load case, displacement (p, 3) m,
    and for a displacement query the reaction force (p, 3) N (None for a force query); ``sigma`` (p, d) m as
    for :class:`Deformation`."""

    nodes: np.ndarray
    case: np.ndarray
    u: np.ndarray
    f: np.ndarray | None
    stamp: tuple
    sigma: np.ndarray | None = None


@dataclass
class Batch:
    """A batch's full fields: ROI nodes (n,), displacements (q, n, 3) m per load case, the query's stamp;
    ``sigma`` (q, n, d) m as for :class:`Deformation`."""

    nodes: np.ndarray
    u: np.ndarray
    stamp: tuple
    sigma: np.ndarray | None = None


class DeformationClient:
    """Sends force/displacement queries and completes one Future per query from the answer topic."""

    def __init__(self, node, frame_id: str = "roi", force_topic: str = "force_query",
                 displacement_topic: str = "displacement_query", answer_topic: str = "deformation",
                 check_period: float = 0.02, contact_topic: str = "contact_query",
                 contact_answer_topic: str = "contact"):
        self.node, self.frame_id = node, frame_id
        self._force = node.create_publisher(PointCloud2, force_topic, RELIABLE)
        self._disp = node.create_publisher(PointCloud2, displacement_topic, RELIABLE)
        self._contact = node.create_publisher(PointCloud2, contact_topic, RELIABLE)
        self._sub = node.create_subscription(PointCloud2, answer_topic, self._on_answer, RELIABLE)
        self._contact_sub = node.create_subscription(PointCloud2, contact_answer_topic, self._on_answer, RELIABLE)
        self._timer = node.create_timer(check_period, self._expire)
        self._lock = threading.Lock()
        self._pending = {}                    # stamp -> (future, deadline, decode)

    def server_ready(self) -> bool:
        """True once a server subscribes to the force queries and publishes answers (discovery done)."""
        return self._force.get_subscription_count() > 0 and self._sub.get_publisher_count() > 0

    def new_stamp(self):
        """A stamp from the node's clock, strictly later than any this process handed out before."""
        with _STAMP_LOCK:
            now = max(self.node.get_clock().now().nanoseconds, _LAST[0] + 1)
            _LAST[0] = now
        return now // 10**9, now % 10**9

    def expect(self, stamp, timeout: float = 1.0, decode=None) -> Future:
        """A Future for the answer with ``stamp`` (for a query another publisher sends); ``decode(msg, stamp)``
        makes the result (default: a :class:`Deformation`)."""
        future = Future()
        with self._lock:
            self._pending[tuple(stamp)] = (future, time.monotonic() + timeout, decode or _deformation)
        return future

    def query_force(self, forces, nodes=None, points=None, timeout: float = 1.0, stamp=None) -> Future:
        """Apply ``forces`` (k, d) N at ROI ``nodes`` (k,) or at ``points`` (k, d) m; Future of the answer."""
        return self._send(self._force, "force", forces, nodes, points, timeout, stamp)

    def query_displacement(self, values, nodes=None, points=None, timeout: float = 1.0, stamp=None) -> Future:
        """Prescribe displacements ``values`` (k, d) m at ``nodes`` or ``points``; Future of the answer."""
        return self._send(self._disp, "displacement", values, nodes, points, timeout, stamp)

    def query_contact(self, kind: str, vectors, nodes, timeout: float = 1.0, stamp=None) -> Future:
        """Contact-only ('force' or 'displacement' ``vectors`` (k, d), or (q, k, d) for q cases, at ROI ``nodes``
        (k,) or (q, k)): a Future of the :class:`Contact` answer on ``contact`` (the haptic loop)."""
        node, case, v = _flatten(vectors, nodes)
        return self._post(self._contact, cases_to_cloud(self._header(stamp), kind, v, node, case), timeout, _contact)

    def query_batch(self, kind: str, vectors, nodes, timeout: float = 1.0, stamp=None) -> Future:
        """q load cases in one message: ``vectors`` (q, k, d) at ROI ``nodes`` (k,) (every case) or (q, k);
        a Future of the :class:`Batch` of their full fields."""
        node, case, v = _flatten(vectors, nodes, batch=True)
        pub = self._force if kind == "force" else self._disp
        return self._post(pub, cases_to_cloud(self._header(stamp), kind, v, node, case), timeout, _batch)

    def _header(self, stamp):
        stamp = tuple(stamp) if stamp is not None else self.new_stamp()
        header = Header(frame_id=self.frame_id)
        header.stamp.sec, header.stamp.nanosec = int(stamp[0]), int(stamp[1])
        return header

    def _post(self, pub, msg, timeout, decode):
        future = self.expect((msg.header.stamp.sec, msg.header.stamp.nanosec), timeout, decode)
        pub.publish(msg)
        return future

    def _send(self, pub, kind, vectors, nodes, points, timeout, stamp):
        header = self._header(stamp)
        return self._post(pub, query_to_cloud(header, kind, vectors, nodes, points), timeout, _deformation)

    def _on_answer(self, msg):
        stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        with self._lock:
            entry = self._pending.pop(stamp, None)
        if entry is None or entry[0].done():
            return                                # not ours, or already timed out
        if msg.width * msg.height == 0:
            entry[0].set_exception(QueryRejected("the server could not answer this query (see its log)"))
            return
        try:
            result = entry[2](msg, stamp)
        except CloudError as exc:
            entry[0].set_exception(QueryRejected(f"malformed answer: {exc}"))
            return
        entry[0].set_result(result)

    def _expire(self):
        now = time.monotonic()
        with self._lock:
            late = [s for s, (_, deadline, _) in self._pending.items() if deadline < now]
            expired = [self._pending.pop(s)[0] for s in late]
        for future in expired:
            if not future.done():
                future.set_exception(QueryTimeout("no answer within the timeout"))

    def destroy(self) -> None:
        """Remove the client's publishers, subscription and timer from the node."""
        for entity, destroy in ((self._force, self.node.destroy_publisher), (self._disp, self.node.destroy_publisher),
                                (self._contact, self.node.destroy_publisher), (self._sub, self.node.destroy_subscription),
                                (self._contact_sub, self.node.destroy_subscription),
                                (self._timer, self.node.destroy_timer)):
            destroy(entity)


def _flatten(vectors, nodes, batch=False):
    """Points (p,) of cases (q, k, d) at nodes (k,) / (q, k): ``(node, case or None, vectors (p, d))``."""
    v = np.asarray(vectors, float)
    if batch and v.ndim != 3:
        raise ValueError(f"a batch's vectors must be (q, k, d), got shape {v.shape}")
    if v.ndim == 2:
        return np.asarray(nodes).ravel(), None, v
    q, k = v.shape[:2]
    node = np.broadcast_to(np.asarray(nodes), (q, k))
    return node.ravel(), np.repeat(np.arange(q), k), v.reshape(q * k, -1)


def _deformation(msg, stamp) -> Deformation:
    nodes, u = deformation_from_cloud(msg)
    return Deformation(nodes, u, stamp, sigma_from_cloud(msg))


def _contact(msg, stamp) -> Contact:
    a = contact_from_cloud(msg)
    return Contact(a["node"], a["case"], a["u"], a["f"], stamp, sigma_from_cloud(msg))


def _batch(msg, stamp) -> Batch:
    case, node, u = batch_from_cloud(msg)
    order = np.lexsort((node, case))
    q = int(case.max()) + 1
    sigma = sigma_from_cloud(msg)
    sigma = None if sigma is None else sigma[order].reshape(q, -1, sigma.shape[1])
    return Batch(node[order][: len(node) // q], u[order].reshape(q, -1, 3), stamp, sigma)


_LAST = [0]                                   # newest stamp handed out (ns), per process
_STAMP_LOCK = threading.Lock()


def scan_until_observed(scan, received, wait_until, wanted: int = 1, max_scans: int = 6,
                        settle: float = 5.0) -> int:
    """Trigger scans until every estimator has taken ``wanted`` observations, the last scan's included.

    The graph can list an estimator's subscription before the scanner's writer has matched it, and a
    volatile observation sent in between is lost to that estimator; so a scan is repeated (bounded).
    ``scan()`` triggers one scan (raising if it fails); ``received()`` lists every estimator's count of
    observations taken in; ``wait_until(condition, timeout)`` spins or polls until ``condition()`` or the
    timeout, whichever comes first.  Returns the number of scans; RuntimeError after ``max_scans``.
    """
    counts = list(received())
    for scans in range(1, max_scans + 1):
        scan()
        target = [c + 1 for c in counts]
        wait_until(lambda: all(n >= t for n, t in zip(received(), target)), settle)
        counts = list(received())
        if all(n >= t for n, t in zip(counts, target)) and min(counts) >= wanted:
            return scans
    raise RuntimeError(f"estimators took {counts} observations of {max_scans} scans")


def wait(future: Future, timeout: float | None = None):
    """Block until ``future`` is done and return its result (re-raising its exception).

    Only for code whose executor spins in another thread; never call it from a callback.
    """
    done = threading.Event()
    future.add_done_callback(lambda _: done.set())
    if not done.wait(timeout):
        raise QueryTimeout("future not done within the wait timeout")
    return future.result()
