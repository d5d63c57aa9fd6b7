"""How set-up and query costs grow with the mesh: ``python -m cbc_ros.bench scaling [--out DIR]``.

Models: a 0.1 m cube of n^3 hexes split into 6 n^3 linear tetrahedra (``box_mesh``), bottom face held,
one material (E = 10 kPa, nu = ``--nu``), from about 1k to about 300k DOFs.  For each size: assembly
time (``stiffness``), then for each solver its set-up time, the time of one query (one solve for one
force vector: a unit downward load on the top face; median of a few), memory, and the relative
residual ``|K u - f| / |f|``:

- ``splu MMD_AT_PLUS_A``: SuperLU, minimum degree on A^T + A, symmetric mode, no pivoting (the core's
  :func:`~cbc_ros.core.linalg.solve.factorize`); memory = L + U;
- ``splu COLAMD``: SuperLU with scipy's default column ordering and partial pivoting; memory = L + U;
- ``cg jacobi``: conjugate gradients with the diagonal preconditioner to a relative residual of
  ``--rtol``; set-up = extracting the diagonal; memory = the matrix and the preconditioner;
- ``pcg amg`` / ``pcg two-level``: the core's iterative path, :class:`~cbc_ros.core.linalg.solve.LinearSolver`
  with its size threshold forced to 0 and the node coordinates given (:mod:`cbc_ros.core.linalg.iterative`: CG
  preconditioned by one V-cycle of smoothed-aggregation AMG with the rigid-body modes, pyamg; or, the
  fallback without pyamg, by the two-level cycle of :mod:`cbc_ros.core.linalg.twolevel`; without coordinates
  either the fallback is block Jacobi, about as fast as ``cg jacobi``); set-up = building ``LinearSolver`` on the full stiffness (held DOFs
  decoupled, hierarchy); query = ``LinearSolver.solve``, to the core's relative residual
  (:data:`~cbc_ros.core.linalg.iterative.RTOL`, not ``--rtol``); memory = operator and hierarchy (or blocks);
  ``vs direct`` = |u - u_splu| / |u_splu| where SuperLU ran at that size.

The target (issue 11): assembly + set-up + one query of the full model within 120 s at >= 300k DOFs;
the report states it for the largest size run.  ``--nu`` takes several ratios (one table each).

A solver is skipped at the next size when its set-up plus one query is predicted (:func:`_predict`) to
take more than ``--step-limit`` seconds there; skipped sizes are reported.
Exponents p of ``cost ~ DOFs^p`` are least-squares fits (``np.polyfit``) on log-log axes over the sizes
with at least 3000 DOFs (the smallest ones are overhead-dominated).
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
from cbc_ros.core.linalg import iterative
from cbc_ros.core.linalg.solve import LinearSolver, node_dofs

DIVISIONS = (6, 9, 14, 21, 31, 46)            # 3 (n + 1)^3 DOFs: 1029 ... 311469
SOLVERS = ("splu MMD_AT_PLUS_A", "splu COLAMD", "cg jacobi", "pcg amg", "pcg two-level")
FIT_MIN_DOFS = 3000
TARGET_S, TARGET_DOFS = 120.0, 300_000


def box_problem(n: int, nu: float):
    """Assembly seconds, the free-DOF stiffness (CSC), the top-face load on the free DOFs, and the full
    model ``(K, fixed DOFs, node points, free DOFs)`` of the n^3-hex cube."""
    mesh = box_mesh((0.1, 0.1, 0.1), (n, n, n))
    t0 = time.perf_counter()
    K = stiffness(mesh, {1: (1.0e4, nu)})
    t_asm = time.perf_counter() - t0
    fixed = node_dofs(mesh.node_sets["min2"], 3)
    free = np.setdiff1d(np.arange(mesh.n_dofs), fixed)
    f = np.zeros(mesh.n_dofs)
    f[node_dofs(mesh.node_sets["max2"], 3, [2])] = -1.0 / mesh.node_sets["max2"].size
    return t_asm, mesh.n_dofs, sp.csc_matrix(K[free][:, free]), f[free], (K, fixed, mesh.points, free)


def _lu_bytes(lu) -> int:
    return sum(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes for m in (lu.L, lu.U))


def _pcg_solver(name: str, full, rtol: float):
    """The core's CG path on the full model; solve(b) takes and returns free-DOF vectors."""
    K, fixed, points, free = full
    saved = iterative.pyamg
    if name == "pcg two-level":
        iterative.pyamg = None
    elif saved is None:
        raise RuntimeError("pyamg is not installed")
    try:
        solver = LinearSolver(K, fixed, points=points, direct_max_dofs=0, rtol=rtol)
    finally:
        iterative.pyamg = saved
    info = {}

    def solve(b):
        f = np.zeros(solver.n)
        f[free] = b
        x = solver.solve(f)[0][free]
        info["iterations"] = solver.iterations[0]
        return x
    solve.info = info
    return solve, sum(m.nnz for m in solver._pcg.matrices()), solver._pcg.memory_bytes()


def setup_solver(name: str, A, rtol: float, full=None):
    """(solve(b) -> x, memory nnz, memory bytes) for solver ``name``; ``full``: see :func:`box_problem`."""
    if name.startswith("pcg"):
        return _pcg_solver(name, full, rtol)
    if name.startswith("splu"):
        spec = name.split()[1]
        opts = dict(diag_pivot_thresh=0.0, options={"SymmetricMode": True}) if spec == "MMD_AT_PLUS_A" else {}
        lu = spla.splu(A, permc_spec=spec, **opts)
        return lu.solve, lu.L.nnz + lu.U.nnz, _lu_bytes(lu)
    A = sp.csr_matrix(A)
    M = sp.diags(1.0 / A.diagonal())
    info = {}

    def solve(b):
        count = [0]
        x, code = spla.cg(A, b, rtol=rtol, atol=0.0, M=M, maxiter=50 * A.shape[0],
                          callback=lambda _: count.__setitem__(0, count[0] + 1))
        if code != 0:
            raise RuntimeError(f"cg did not reach rtol {rtol} (info {code})")
        info["iterations"] = count[0]
        return x
    solve.info = info
    return solve, A.nnz + A.shape[0], A.data.nbytes + A.indices.nbytes + A.indptr.nbytes + 8 * A.shape[0]


def measure(name: str, A, b, rtol: float, repeat: int = 5, full=None, reference=None) -> dict:
    """Set-up and query seconds, memory and residual of one solver on one system (and its distance to the
    ``reference`` solution, when given)."""
    t0 = time.perf_counter()
    solve, nnz, nbytes = setup_solver(name, A, rtol, full)
    t_setup = time.perf_counter() - t0
    times, x = [], None
    while len(times) < repeat and sum(times) < 2.0:
        t0 = time.perf_counter()
        x = solve(b)
        times.append(time.perf_counter() - t0)
    res = float(np.linalg.norm(A @ x - b) / np.linalg.norm(b))
    out = {"setup_s": t_setup, "query_s": float(np.median(times)), "solves": len(times), "memory_nnz": int(nnz),
           "memory_bytes": int(nbytes), "residual": res}
    if hasattr(solve, "info"):
        out["iterations"] = solve.info["iterations"]
    if reference is not None:
        out["vs_direct"] = float(np.linalg.norm(x - reference) / np.linalg.norm(reference))
    out["x"] = x
    return out


def _predict(solver: str, points, dofs: int, nnz: int) -> float:
    """Set-up + query seconds at (dofs, nnz) from the last measured (dofs, nnz, seconds) points: for cg,
    work ~ nnz x iterations with iterations ~ sqrt(condition) ~ 1/h ~ DOFs^(1/3); for pcg, work ~ nnz;
    for splu, the power law through the last two sizes (at least linear)."""
    if not points:
        return 0.0
    n2, z2, t2 = points[-1]
    if solver.startswith("pcg"):                # iterations about constant in size (multilevel)
        return t2 * nnz / z2
    if solver.startswith("cg"):
        return t2 * (nnz / z2) * (dofs / n2) ** (1.0 / 3.0)
    if len(points) < 2:
        return 0.0
    n1, _, t1 = points[-2]
    return t2 * (dofs / n2) ** max(1.0, np.log(t2 / t1) / np.log(n2 / n1))


def run(divisions=DIVISIONS, solvers=SOLVERS, nu: float = 0.45, rtol: float = 1e-8, step_limit: float = 60.0,
        log=print) -> dict:
    """``{"sizes": [...], "exponents": {...}}``; each size has its DOFs, assembly time and per-solver results."""
    sizes, history = [], {s: [] for s in solvers}
    for n in divisions:
        t_asm, dofs, A, b, full = box_problem(n, nu)
        row = {"n": n, "dofs": dofs, "free_dofs": A.shape[0], "matrix_nnz": int(A.nnz), "assembly_s": t_asm, "solvers": {}}
        reference = None
        for s in solvers:
            guess = _predict(s, history[s], dofs, A.nnz)
            if s == "pcg amg" and iterative.pyamg is None:
                row["solvers"][s] = {"skipped": "pyamg is not installed"}
                continue
            if guess > step_limit:
                row["solvers"][s] = {"skipped": f"predicted {guess:.3g} s > {step_limit:g} s"}
                continue
            pcg = s.startswith("pcg")           # the core's own tolerance: what the full model runs with
            r = measure(s, A, b, iterative.RTOL if pcg else rtol, full=full, reference=reference if pcg else None)
            x = r.pop("x")
            if s == "splu MMD_AT_PLUS_A":
                reference = x
            history[s].append((dofs, A.nnz, r["setup_s"] + r["query_s"]))
            row["solvers"][s] = r
        sizes.append(row)
        log(f"scaling: nu {nu}, {dofs} DOFs done")
    return {"nu": nu, "rtol": rtol, "pcg_rtol": iterative.RTOL, "step_limit_s": step_limit, "sizes": sizes,
            "exponents": exponents(sizes, solvers)}


def _fit(x, y):
    x, y = np.asarray(x, float), np.asarray(y, float)
    keep = x >= FIT_MIN_DOFS
    return float(np.polyfit(np.log(x[keep]), np.log(y[keep]), 1)[0]) if keep.sum() >= 2 else None


def exponents(sizes, solvers) -> dict:
    """Fitted log-log slopes of assembly, and per solver of set-up, query and memory, against DOFs."""
    out = {"assembly": _fit([r["dofs"] for r in sizes], [r["assembly_s"] for r in sizes])}
    for s in solvers:
        done = [r for r in sizes if "setup_s" in r["solvers"].get(s, {})]
        x = [r["dofs"] for r in done]
        out[s] = {k: _fit(x, [r["solvers"][s][k] for r in done]) for k in ("setup_s", "query_s", "memory_bytes")}
    return out


def target(res, solver: str = "pcg amg") -> str:
    """The issue-11 target line: assembly + set-up + one query at the largest size ``solver`` ran."""
    done = [r for r in res["sizes"] if "setup_s" in r["solvers"].get(solver, {})]
    if not done:
        return f"Target: {solver} did not run."
    r = done[-1]
    v = r["solvers"][solver]
    total = r["assembly_s"] + v["setup_s"] + v["query_s"]
    met = "met" if total <= TARGET_S and r["dofs"] >= TARGET_DOFS else "not met"
    return (f"Target (assembly + set-up + one query <= {TARGET_S:g} s at >= {TARGET_DOFS} DOFs), {solver} at "
            f"{r['dofs']} DOFs: {r['assembly_s']:.1f} + {v['setup_s']:.1f} + {v['query_s']:.1f} = {total:.1f} s, {met}.")


def report(res) -> str:
    """Markdown tables of a :func:`run` result."""
    lines = [f"Cube of tetrahedra, bottom held, E = 10 kPa, nu = {res['nu']}; cg jacobi to relative residual "
             f"{res['rtol']:g}, pcg to {res.get('pcg_rtol', iterative.RTOL):g}.", "",
             "| DOFs | assembly s | solver | set-up s | query s | memory MiB (nnz) | residual | note |",
             "|---|---|---|---|---|---|---|---|"]
    for r in res["sizes"]:
        for s, v in r["solvers"].items():
            if "skipped" in v:
                lines.append(f"| {r['dofs']} | {r['assembly_s']:.3f} | {s} | - | - | - | - | skipped: {v['skipped']} |")
                continue
            note = f"{v['iterations']} iterations" if "iterations" in v else ""
            note += f"; vs direct {v['vs_direct']:.1e}" if "vs_direct" in v else ""
            lines.append(f"| {r['dofs']} | {r['assembly_s']:.3f} | {s} | {v['setup_s']:.3f} | {v['query_s']:.4f} "
                         f"| {v['memory_bytes'] / 2 ** 20:.1f} ({v['memory_nnz']}) | {v['residual']:.1e} | {note} |")
    fmt = lambda p: "-" if p is None else f"{p:.2f}"  # noqa: E731
    lines += ["", f"Fitted exponents p (cost ~ DOFs^p, sizes >= {FIT_MIN_DOFS} DOFs): assembly {fmt(res['exponents']['assembly'])}",
              "", "| solver | set-up | query | memory |", "|---|---|---|---|"]
    for s, e in res["exponents"].items():
        if s != "assembly":
            lines.append(f"| {s} | {fmt(e['setup_s'])} | {fmt(e['query_s'])} | {fmt(e['memory_bytes'])} |")
    return "\n".join(lines + ["", target(res)])


def main(argv=None) -> int:
    """Command-line entry: run the sizes per Poisson's ratio, print the tables, optionally write scaling.md / .json."""
    parser = argparse.ArgumentParser(prog="python -m cbc_ros.bench scaling", description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, help="directory for scaling.md and scaling.json")
    parser.add_argument("--divisions", type=int, nargs="+", default=list(DIVISIONS), help="hexes per edge, per size")
    parser.add_argument("--nu", type=float, nargs="+", default=[0.45, 0.49], help="Poisson's ratios (default 0.45 0.49)")
    parser.add_argument("--rtol", type=float, default=1e-8, help="cg jacobi relative residual (default 1e-8)")
    parser.add_argument("--step-limit", type=float, default=60.0, help="skip a solver predicted slower (s)")
    args = parser.parse_args(argv)
    if min(args.divisions) < 1 or not all(0 <= nu < 0.5 for nu in args.nu) or args.rtol <= 0:
        parser.error("--divisions must be >= 1, --nu in [0, 0.5), --rtol > 0")
    runs = [run(args.divisions, nu=nu, rtol=args.rtol, step_limit=args.step_limit) for nu in args.nu]
    md = "\n\n".join(f"## nu = {res['nu']}\n\n" + report(res) for res in runs)
    print(md)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "scaling.md").write_text(md + "\n")
        (args.out / "scaling.json").write_text(json.dumps({"runs": runs}, indent=1))
    return 0
