"""Sparse direct solvers side by side: ``python -m cbc_ros.bench cholesky --out DIR [--sizes ...]``.

On the 3D phantom's ROI box (60 x 60 x 80 mm, tetrahedra of size h, bottom face held, nu 0.45) and on a
2D square of about as many DOFs (triangles, bottom held): SuperLU as ``factorize``
used it before (minimum degree on A^T + A, symmetric mode, no pivoting) against the supernodal Cholesky
(:mod:`~cbc_ros.core.linalg.cholesky`) with the geometric and the graph dissection.  Per matrix: factorisation
time, entries of the factor (L + U for SuperLU, L for Cholesky), one right-hand side, ``--rhs`` right-hand
sides at once, and the largest relative difference of the solutions.  Each timing is the median of
``--repeat`` runs, the solvers interleaved so that load from other processes falls on all of them.
Writes ``cholesky.json`` and ``cholesky.md`` to DIR.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from cbc_ros.core.fem.assembly import stiffness
from cbc_ros.core.fem.mesh import box_mesh
from cbc_ros.core.linalg.cholesky import SupernodalCholesky
from cbc_ros.core.linalg.solve import node_dofs

ROI_MM = (60.0, 60.0, 80.0)


def held_box(lengths, cells):
    """SPD stiffness of a box held on its ``min`` face of the last axis, and its unknowns' positions."""
    mesh = box_mesh(lengths, cells)
    d = len(lengths)
    K = stiffness(mesh, {1: (1.0e4, 0.45)})
    free = np.setdiff1d(np.arange(mesh.n_dofs), node_dofs(mesh.node_sets[f"min{d - 1}"], d))
    return sp.csr_matrix(K[free][:, free]), mesh.points[free // d]


def _superlu(A):
    lu = spla.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                   options={"SymmetricMode": True})
    return lu.solve, lu.L.nnz + lu.U.nnz


def _supernodal(A, coords):
    ch = SupernodalCholesky(A, coords)
    return ch.solve, ch.nnz


def measure(A, coords, k, repeat):
    """Per solver: median seconds of factorisation, 1 and k right-hand sides; nnz; difference to SuperLU."""
    rng = np.random.default_rng(0)
    b, B = rng.standard_normal(A.shape[0]), rng.standard_normal((A.shape[0], k))
    makers = {"superlu": lambda: _superlu(A), "supernodal": lambda: _supernodal(A, coords),
              "supernodal (graph)": lambda: _supernodal(A, None)}
    times = {name: {"factor_s": [], "solve1_s": [], f"solve{k}_s": []} for name in makers}
    out = {}
    for _ in range(repeat):
        for name, make in makers.items():
            t0 = time.perf_counter()
            solve, nnz = make()
            times[name]["factor_s"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            x = solve(b)
            times[name]["solve1_s"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            X = solve(B)
            times[name][f"solve{k}_s"].append(time.perf_counter() - t0)
            out[name] = {"nnz": int(nnz), "x": x, "X": X}
    ref = out["superlu"]
    rows = {}
    for name, r in out.items():
        rel = max(np.abs(r["x"] - ref["x"]).max() / np.abs(ref["x"]).max(),
                  np.abs(r["X"] - ref["X"]).max() / np.abs(ref["X"]).max())
        medians = {key: float(np.median(v)) for key, v in times[name].items()}
        rows[name] = {"nnz": r["nnz"], "rel_diff": float(rel), **medians}
    return rows


def main(argv=None) -> int:
    """Parse options, measure every size, write the tables."""
    p = argparse.ArgumentParser(prog="python -m cbc_ros.bench cholesky", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="cholesky")
    p.add_argument("--sizes", type=float, nargs="+", default=[20.0, 10.0, 20 / 3, 5.0], help="3D mesh sizes h (mm)")
    p.add_argument("--rhs", type=int, default=795, help="right-hand sides of the many-column solve")
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args(argv)
    rows = []
    for h in args.sizes:
        cells = tuple(round(L / h) for L in ROI_MM)
        boxes = [(3, held_box(tuple(L / 1e3 for L in ROI_MM), cells), cells)]
        side = round(np.sqrt(boxes[0][1][0].shape[0] / 2))
        boxes.append((2, held_box((0.08, 0.08), (side, side)), (side, side)))
        for dim, (A, X), div in boxes:
            res = measure(A, X, args.rhs, args.repeat)
            for name, r in res.items():
                rows.append({"dim": dim, "cells": list(div), "dofs": A.shape[0], "solver": name, **r})
                print(f"{dim}D {A.shape[0]:6d} DOFs {name:19s} factor {r['factor_s']:7.3f} s, "
                      f"nnz {r['nnz'] / 1e6:6.2f} M, 1 rhs {1e3 * r['solve1_s']:7.2f} ms, "
                      f"{args.rhs} rhs {r[f'solve{args.rhs}_s']:7.2f} s, "
                      f"rel diff {r['rel_diff']:.1e}", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    command = "python -m cbc_ros.bench cholesky " + " ".join(argv if argv is not None else [])
    (out / "cholesky.json").write_text(json.dumps({"command": command, "rows": rows}, indent=1))
    k = f"solve{args.rhs}_s"
    lines = [f"# Sparse direct solvers: `{command.strip()}`", "",
             f"| dim | DOFs | solver | factor (s) | nnz of the factor (M) | 1 rhs (ms) | {args.rhs} rhs (s) "
             "| rel. diff. to SuperLU |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['dim']} | {r['dofs']} | {r['solver']} | {r['factor_s']:.3f} | {r['nnz'] / 1e6:.2f} | "
              f"{1e3 * r['solve1_s']:.2f} | {r[k]:.3f} | {r['rel_diff']:.1e} |" for r in rows]
    (out / "cholesky.md").write_text("\n".join(lines) + "\n")
    return 0
