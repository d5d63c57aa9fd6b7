"""``ros2 run cbc_ros phantom_scanner``: the node of :mod:`cbc_ros.ros.nodes.scanner_node` as a process.

Kept free of slow imports so that ``main`` can take over SIGTERM first (:mod:`cbc_ros.ros.runtime.startup`); the node's
names (``PhantomScanner``, ``probe_nodes``, ...) are importable from here too, loaded on first use.
"""
import sys

from ..runtime import startup


def main(args=None):
    """Entry point of ``ros2 run cbc_ros phantom_scanner``; returns the exit code."""
    startup.guard()
    from ..runtime.plumbing import run
    from .scanner_node import PhantomScanner
    return run(PhantomScanner, args)


def __getattr__(name):
    if name.startswith("__"):   # the import system asks for __path__ on `from ... import main`: not a node name
        raise AttributeError(name)
    from . import scanner_node
    return getattr(scanner_node, name)


if __name__ == "__main__":
    sys.exit(main())
