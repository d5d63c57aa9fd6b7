"""In-process ROS test harness: a private Context, one SingleThreadedExecutor, spin-until with deadline.

Also the small scenes the ROS tests run on (3D box, a few hundred nodes at most) as parameter overrides.
"""
from __future__ import annotations

import time

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

# 60 mm cube at 10 mm, bottom fixed; ROI the upper half of a central 40 x 40 mm column: 100 nodes.
SMALL = {"scene.box_lengths": [0.06, 0.06, 0.06], "scene.box_divisions": [6, 6, 6],
         "scene.roi_box": [0.01, 0.01, 0.03, 0.05, 0.05, 0.06], "palpation_points": [0.03, 0.03, 0.06],
         "frame_id": "roi", "estimator": "equation_error", "model": "diag",
         "estimator_node": ""}                  # the tests' own nodes publish compliance to the server
# 40 mm cube at 10 mm; ROI a 20 mm cube at the top centre: 27 nodes (output-error fits in well under 1 s).
TINY = {"scene.box_lengths": [0.04, 0.04, 0.04], "scene.box_divisions": [4, 4, 4],
        "scene.roi_box": [0.01, 0.01, 0.02, 0.03, 0.03, 0.04], "palpation_points": [0.02, 0.02, 0.04],
        "frame_id": "roi", "estimator_node": ""}


def overrides(*dicts, **extra) -> list:
    """Parameter overrides from dictionaries (later ones win)."""
    merged = {}
    for d in dicts + (extra,):
        merged.update(d)
    return [Parameter(k, value=v) for k, v in merged.items()]


class Harness:
    """Nodes on a private context, spun by one executor; ``close`` destroys everything."""

    def __init__(self):
        self.context = Context()
        rclpy.init(context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes = []

    def add(self, node_class, *dicts, **extra):
        """Create ``node_class`` with parameter overrides on this context and add it to the executor."""
        node = node_class(context=self.context, parameter_overrides=overrides(*dicts, **extra))
        return self.add_node(node)

    def add_node(self, node):
        """Add an existing node (created with this context)."""
        self.executor.add_node(node)
        self.nodes.append(node)
        return node

    def plain_node(self, name: str) -> Node:
        """A bare node for publishers, subscriptions and clients of the test."""
        return self.add_node(Node(name, context=self.context))

    def remove(self, node) -> None:
        """Destroy one node."""
        self.executor.remove_node(node)
        self.nodes.remove(node)
        node.destroy_node()

    def spin_until(self, condition, timeout: float = 10.0) -> bool:
        """Spin until ``condition()`` holds or the deadline passes; returns the final ``condition()``."""
        deadline = time.monotonic() + timeout
        while not condition() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)
        return bool(condition())

    def wait_matched(self, publisher, count: int = 1, timeout: float = 10.0) -> None:
        """Spin until ``publisher`` has ``count`` subscriptions (messages sent earlier would be lost)."""
        if not self.spin_until(lambda: publisher.get_subscription_count() >= count, timeout):
            raise TimeoutError(f"{publisher.topic_name}: no subscriber after {timeout} s")

    def call(self, client, request, timeout: float = 10.0, attempts: int = 1):
        """Call a service and spin until the response arrives.

        attempts > 1 (idempotent services only, e.g. status): send the request again when no answer came
        within ``timeout / attempts``.  A client's first request can be lost in DDS even though
        ``service_is_ready()`` holds, when the server's reply writer has not matched the client's reader yet.
        """
        if not self.spin_until(client.service_is_ready, timeout):
            raise TimeoutError(f"service {client.srv_name} not available")
        for _ in range(attempts):
            future = client.call_async(request)
            if self.spin_until(future.done, timeout / attempts):
                return future.result()
            client.remove_pending_request(future)
        raise TimeoutError(f"service {client.srv_name} did not answer")

    def scan_and_swap(self, scan_client, observed: list, server, timeout: float = 60.0) -> None:
        """One palpation through the scanner's ``scan_client``; waits until the observation arrived in
        ``observed`` and ``server`` runs on the estimate that holds it (its model's stamp is the
        observation's)."""
        n = len(observed)
        assert self.call(scan_client, Trigger.Request()).success
        assert self.spin_until(lambda: len(observed) > n)
        want = (observed[-1].header.stamp.sec, observed[-1].header.stamp.nanosec)
        assert self.spin_until(lambda: server.model is not None and server.model.stamp == want, timeout)

    def close(self) -> None:
        """Destroy every node, the executor and the context."""
        for node in list(self.nodes):
            self.remove(node)
        self.executor.shutdown()
        rclpy.try_shutdown(context=self.context)
