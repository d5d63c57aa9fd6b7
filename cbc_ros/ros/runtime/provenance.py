"""Whose compliance the server adopts (issue 24 item 9): the publishers of its ``compliance`` topic.

rclpy 7.1 hands a subscription callback a MessageInfo without the publisher's GID (source and reception
timestamps and sequence numbers only), so a message cannot be traced to its writer; and a token in the
cloud (``frame_id``, a field) would be a secret anyone reads with ``ros2 param get`` or on the wire.  What
rclpy does tell is who publishes on the topic (``get_publishers_info_by_topic``: node name and
namespace of every writer).  So the server adopts a compliance only while every publisher on its topic is
its ``estimator_node``; while another node publishes there, each compliance is dropped and counted
(``foreign``), since it may be that node's.  Node names are not authenticated: a third party can name its
node ``compliance_estimator``, and a writer seen by the data path before the graph (discovery) is not
caught.  Where the DDS supports it, SROS2 closes both (docs/robustness.md, SROS2).
"""
from __future__ import annotations


def qualified(namespace: str, name: str) -> str:
    """``/ns/name`` of a node (``name`` as given when it starts with ``/``)."""
    if name.startswith("/"):
        return name
    return namespace.rstrip("/") + "/" + name


def foreign_publishers(node, topic: str, estimator: str) -> list:
    """The fully qualified names of the nodes publishing on ``topic`` other than ``estimator`` (a node name
    in ``node``'s namespace, or ``/ns/name``); empty when ``estimator`` is '' (any publisher is trusted)."""
    if not estimator:
        return []
    wanted = qualified(node.get_namespace(), estimator)
    names = {qualified(i.node_namespace, i.node_name) for i in node.get_publishers_info_by_topic(topic)}
    return sorted(names - {wanted})
