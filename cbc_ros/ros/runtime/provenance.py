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

Discovery tells a writer before its node: until the participant's node information arrives, the graph names
the writer ``_NODE_NAMESPACE_UNKNOWN_/_NODE_NAME_UNKNOWN_`` (seen for the estimator's first compliance in the
demo: the server dropped every estimate of the run and never adopted one).  Such a writer is *unresolved*, not
foreign: the server holds the newest compliance until the graph names it, for at most :data:`RESOLVE_S`, and
only then, still unnamed, counts it foreign.
"""
from __future__ import annotations


def qualified(namespace: str, name: str) -> str:
    """``/ns/name`` of a node (``name`` as given when it starts with ``/``)."""
    if name.startswith("/"):
        return name
    return namespace.rstrip("/") + "/" + name


UNKNOWN_NAME = "_NODE_NAME_UNKNOWN_"   # the graph's name for a writer whose node discovery has not told yet
RESOLVE_S = 2.0                        # how long a compliance waits for the graph to name its topic's writers


def foreign_publishers(node, topic: str, estimator: str) -> tuple:
    """``(foreign, unresolved)``: the fully qualified names of the nodes publishing on ``topic`` other than
    ``estimator`` (a node name in ``node``'s namespace, or ``/ns/name``), and whether a writer there is not named
    yet (:data:`UNKNOWN_NAME`, left out of ``foreign``); ``([], False)`` when ``estimator`` is '' (any publisher
    is trusted)."""
    if not estimator:
        return [], False
    wanted = qualified(node.get_namespace(), estimator)
    infos = node.get_publishers_info_by_topic(topic)
    names = {qualified(i.node_namespace, i.node_name) for i in infos if i.node_name != UNKNOWN_NAME}
    return sorted(names - {wanted}), any(i.node_name == UNKNOWN_NAME for i in infos)
