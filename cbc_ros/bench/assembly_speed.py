"""Stiffness assembly benchmark: ``python -m cbc_ros.bench assembly [--cells N] [--repeat R]``.

Builds a perturbed box of about N linear tetrahedra (6 per hex, two materials) and times, separately,
the element matrices (``assembly.element_stiffness``: shape gradients, B, D B, B^T D B |T|) and their
sparse summation (``assembly.assemble``: COO triplets to CSR), then the whole ``assembly.stiffness``.
Each stage runs once to warm up, then R times; the best and the median are printed.
"""
from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np
import scipy

from cbc_ros.core.fem.assembly import assemble, element_stiffness, stiffness
from cbc_ros.core.fem.mesh import box_mesh

MATERIALS = {1: (1.0e4, 0.45), 2: (5.0e4, 0.3)}          # Pa; soft tissue and a stiffer inclusion


def build_mesh(cells: int, seed: int = 0):
    """A 0.1 m cube of n^3 hexes split into 6 n^3 tetrahedra, n chosen so 6 n^3 is closest to ``cells``."""
    n = max(1, round((cells / 6.0) ** (1.0 / 3.0)))
    mesh = box_mesh((0.1, 0.1, 0.1), (n, n, n), perturb=0.2, seed=seed)
    centre = mesh.points[mesh.cells].mean(axis=1)
    mesh.labels = np.where(np.linalg.norm(centre - 0.05, axis=1) < 0.03, 2, 1)
    return mesh


def _times(fn, repeat: int):
    fn()                                                   # warm-up: page faults, allocator, caches
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def run(cells: int = 100_000, repeat: int = 5, seed: int = 0) -> dict:
    """Time the assembly stages; returns sizes and per-stage lists of wall-clock seconds."""
    mesh = build_mesh(cells, seed)
    blocks = element_stiffness(mesh, MATERIALS)
    K = assemble(mesh, blocks)
    return {
        "cells": len(mesh.cells), "nodes": mesh.n_nodes, "dofs": mesh.n_dofs, "nnz": K.nnz,
        "block_bytes": blocks.nbytes,
        "element matrices": _times(lambda: element_stiffness(mesh, MATERIALS), repeat),
        "sparse summation": _times(lambda: assemble(mesh, blocks), repeat),
        "stiffness() total": _times(lambda: stiffness(mesh, MATERIALS), repeat),
    }


def report(res: dict) -> str:
    """Human-readable table of a :func:`run` result."""
    lines = [f"assembly benchmark: {res['cells']} tetrahedra, {res['nodes']} nodes, {res['dofs']} DOFs, "
             f"nnz {res['nnz']} ({res['nnz'] / res['dofs']:.1f} per row), element blocks "
             f"{res['block_bytes'] / 2 ** 20:.0f} MiB",
             f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}",
             f"{'stage':<20}{'best (s)':>10}{'median (s)':>12}{'runs':>6}{'Mcells/s (best)':>17}"]
    for stage in ("element matrices", "sparse summation", "stiffness() total"):
        t = res[stage]
        lines.append(f"{stage:<20}{min(t):>10.3f}{statistics.median(t):>12.3f}{len(t):>6}"
                     f"{res['cells'] / min(t) / 1e6:>17.2f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    """Command-line entry: parse options, run, print."""
    parser = argparse.ArgumentParser(
        prog="python -m cbc_ros.bench assembly",
        description="Time stiffness assembly (element matrices, sparse summation, total) on a box of about N "
                    "linear tetrahedra.")
    parser.add_argument("--cells", type=int, default=100_000, help="target number of tetrahedra (default 100000)")
    parser.add_argument("--repeat", type=int, default=5, help="timed runs per stage after one warm-up (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the node perturbation")
    args = parser.parse_args(argv)
    if args.cells < 1 or args.repeat < 1:
        parser.error("--cells and --repeat must be >= 1")
    print(report(run(args.cells, args.repeat, args.seed)))
    return 0
