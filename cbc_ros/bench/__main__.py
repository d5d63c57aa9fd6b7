"""Benchmark dispatcher: ``python -m cbc_ros.bench <name> [options]``; ``<name> --help`` lists its options.

Each benchmark is a module with ``main(argv) -> int``, imported only when chosen (so a ROS benchmark's
imports never load for the numerical ones).  Adding a benchmark is one line in ``SUBCOMMANDS``.
"""
from __future__ import annotations

import os

# Benchmarks time single-threaded work on a shared 2-core machine: OpenBLAS threads spinning against
# other processes made one 700 x 700 Cholesky take 1-2 s instead of 15 ms.  Set before numpy is imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import importlib  # noqa: E402
import sys  # noqa: E402

# name: (module with main(argv), one-line description)
SUBCOMMANDS = {
    "assembly": ("cbc_ros.bench.assembly_speed", "stiffness assembly of a ~100k-tetrahedron box"),
    "tradeoff": ("cbc_ros.bench.tradeoff", "speed against accuracy: full, condensed, CBC, conventional, grown ROIs"),
    "scaling": ("cbc_ros.bench.scaling", "set-up/query cost and memory against mesh size; splu orderings against cg"),
    "cholesky": ("cbc_ros.bench.cholesky", "sparse direct solvers: SuperLU against the supernodal Cholesky, 2D and 3D"),
    "resolution": ("cbc_ros.bench.resolution", "every model at real resolution: estimate, memory, build, query, error"),
    "ros": ("cbc_ros.bench.ros", "through ROS: server round trip vs a bare echo, 1 kHz sustained load, estimator rate"),
    "queries": ("cbc_ros.bench.queries", "query paths on precomputed responses: force, contact-only, displacement, batch"),
    "observations": ("cbc_ros.bench.observations", "observation clouds of markers: first parse (located) vs repeated (cached)"),
    "uncertainty": ("cbc_ros.bench.uncertainty", "the predictive uncertainty's cost: report, sigma per query"),
}


def usage() -> str:
    """The list of benchmarks, as printed by ``--help``."""
    width = max(map(len, SUBCOMMANDS))
    lines = ["usage: python -m cbc_ros.bench <name> [options]   (<name> --help for its options)", "",
             "benchmarks:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def main(argv=None) -> int:
    """Run the benchmark named by the first argument with the remaining arguments."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"unknown benchmark {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
