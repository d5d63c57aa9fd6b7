"""``ros2 run cbc_ros deformation_server``: the node of :mod:`cbc_ros.ros.nodes.server_node` as a process.

Kept free of slow imports so that ``main`` can take over SIGTERM first (:mod:`cbc_ros.ros.runtime.startup`); the node's
names (``DeformationServer``, ``PARAMS``, ...) are importable from here too, loaded on first use.
"""
import sys

from ..runtime import startup


def main(args=None):
    """Entry point of ``ros2 run cbc_ros deformation_server``; returns the exit code."""
    startup.guard()
    from ..runtime.plumbing import run
    from .server_node import DeformationServer
    return run(DeformationServer, args)


def __getattr__(name):
    if name.startswith("__"):   # the import system asks for __path__ on `from ... import main`: not a node name
        raise AttributeError(name)
    from . import server_node
    return getattr(server_node, name)


if __name__ == "__main__":
    sys.exit(main())
