"""Load cases of one query: many cases answered at once, as full fields or contact-only.

A query carries points ``p`` with a ROI node, a vector (a force in N or a prescribed displacement in m) and
the load case it belongs to (``0 .. q - 1``).  :func:`answer` answers every case by the response columns
(:class:`~.responses.Responses`) where they exist and by the solver's solve otherwise, a group of cases
with the same number of points at a time (one product or one stacked solve per group):

- full field: ``u`` (q, n, d), the displacement of every ROI node per case;
- contact-only: per query point the displacement at its node (``contact``, (p, d); for a displacement
  query the prescribed value itself) and, for displacement queries, the reaction ``(K + C) u`` there
  (``reactions``, (p, d): the force the probe applies).  The field is never formed on the columns' path.

Force cases may load a node more than once (the loads add up); a displacement case names each node once.

:func:`answer_std` gives every case's predictive standard deviation (:class:`~.uncertainty.PredictiveStd`):
force cases together, displacement cases one group per distinct set of prescribed nodes (held there), in
chunks of at most ``max_bytes`` of sensitivities; :func:`answer_with_std` answers and gives it, also for
contact-only answers (their field is formed then: the spread needs it).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .responses import Responses
from .roi import RoiSolver

KINDS = ("force", "displacement")


@dataclass(frozen=True)
class LoadCases:
    """Points of one query: ``kind`` ('force' / 'displacement'), ``node`` (p,), ``values`` (p, d), ``case`` (p,)
    in 0..q-1 (every case has a point), ``q`` the number of cases."""

    kind: str
    node: np.ndarray
    values: np.ndarray
    case: np.ndarray
    q: int


@dataclass(frozen=True)
class Answer:
    """``u`` (q, n, d) or None (contact-only); ``contact`` and ``reactions`` (p, d) per query point or None."""

    u: np.ndarray | None
    contact: np.ndarray | None = None
    reactions: np.ndarray | None = None


def groups(case: np.ndarray, q: int):
    """``(cases (m,), points (m, k))`` per distinct number k of points in a case, points in query order."""
    order = np.argsort(case, kind="stable")
    counts = np.bincount(case, minlength=q)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    for k in np.unique(counts):
        sel = np.flatnonzero(counts == k)
        yield sel, order[starts[sel][:, None] + np.arange(k)]


def _split(parts, node, responses):
    """The groups again, each split into its cases loaded on loadable nodes only and the others."""
    for sel, idx in parts:
        ok = np.ones(len(sel), bool) if responses is None else (responses.position[node[idx]] >= 0).all(axis=1)
        for part in (ok, ~ok):
            if part.any():
                yield sel[part], idx[part]


def answer(solver: RoiSolver, responses: Responses | None, cases: LoadCases, contact: bool,
           counts: dict | None = None) -> Answer:
    """Every case of ``cases``: the full fields, or (``contact``) the answers at the query's own points.

    Cases loaded on loadable nodes only are products with ``responses``; every other case (and every case
    when ``responses`` is None) is a solve, counted in ``counts['solve']`` (the responses count their own).  Raises ValueError / SolveError as the solver and the responses do."""
    if cases.kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {cases.kind!r}")
    n, d = solver.roi.mesh.n_nodes, solver.roi.dim
    p = cases.node.size
    u = None if contact else np.empty((cases.q, n, d))
    at = np.empty((p, d)) if contact else None
    lam = np.empty((p, d)) if contact and cases.kind == "displacement" else None
    one = [(np.zeros(1, np.int64), np.arange(p)[None])] if cases.q == 1 else groups(cases.case, cases.q)
    for sel, idx in _split(one, cases.node, responses):
        nodes, vals = cases.node[idx], cases.values[idx]
        use = responses if responses is not None and (responses.position[nodes] >= 0).all() else None
        if use is not None and (nodes == nodes[0]).all():
            nodes = nodes[0]                      # the same nodes in every case: one product for all
        if cases.kind == "force":
            field, local = _forces(solver, use, nodes, vals, contact)
        else:
            field, local = _displace(solver, use, nodes, vals, contact)
            if contact:
                at[idx], lam[idx] = vals, local
        if contact and cases.kind == "force":
            at[idx] = local
        if not contact:
            u[sel] = field
        if use is None and counts is not None:
            counts["solve"] = counts.get("solve", 0) + len(sel)
    return Answer(u, at, lam)


def _forces(solver, responses, nodes, f, contact):
    """Forces f (m, k, d) at nodes (m, k) (or (k,) for all): (field (m, n, d), None) or (None, contact (m, k, d))."""
    if responses is not None:
        return (None, responses.contact(nodes, f)) if contact else (responses.forces(nodes, f), None)
    n, d = solver.roi.mesh.n_nodes, solver.roi.dim
    F = np.zeros((nodes.shape[0], n, d))
    np.add.at(F, (np.arange(nodes.shape[0])[:, None], nodes), f)
    u = solver.solve(forces=F)
    return (None, u[np.arange(nodes.shape[0])[:, None], nodes]) if contact else (u, None)


def _displace(solver, responses, nodes, g, contact):
    """Prescribed g (m, k, d) at nodes (m, k) (or (k,)): (field (m, n, d) or None, reactions (m, k, d))."""
    if responses is not None:
        return responses.displace(nodes, g, field=not contact)
    u = np.stack([solver.solve(nodes=row, values=gi) for row, gi in zip(nodes, g)])
    lam = np.stack([solver.reactions(ui)[row] for row, ui in zip(nodes, u)])
    return u, lam


STD_BYTES = 64 * 2**20      # sensitivities answer_std holds at once (about three (p, chunk, n, d) float64 arrays)


def answer_std(spread, cases: LoadCases, u: np.ndarray, max_bytes: int = STD_BYTES) -> np.ndarray:
    """``(q, n, d)``: ``spread.std`` (a :class:`~.uncertainty.PredictiveStd`) of every case's field ``u``
    (q, n, d), the prescribed nodes of a displacement case held."""
    u = np.asarray(u, float)
    q, n, d = u.shape
    out = np.empty_like(u)
    chunk = max(1, int(max_bytes // (24 * max(spread.sens.size, 1) * n * d)))
    if cases.kind == "force":
        sets = [(np.arange(q), None)]
    else:
        order = np.argsort(cases.case, kind="stable")
        per_case = np.split(cases.node[order], np.cumsum(np.bincount(cases.case, minlength=q))[:-1])
        keys = {}
        for c, nodes in enumerate(per_case):
            keys.setdefault(tuple(np.unique(nodes).tolist()), []).append(c)
        sets = [(np.array(cs), np.array(key, np.int64)) for key, cs in keys.items()]
    for sel, held in sets:
        for at in range(0, sel.size, chunk):
            part = sel[at:at + chunk]
            out[part] = spread.std(u[part], held)
    return out


def answer_with_std(solver: RoiSolver, responses: Responses | None, spread, cases: LoadCases, contact: bool,
                    counts: dict | None = None) -> tuple:
    """``(Answer, sigma)``: :func:`answer` and the standard deviation of its displacements by ``spread``, (q, n, d)
    per case or (``contact``) (p, d) at the query's points (0 at a displacement query's prescribed nodes)."""
    a = answer(solver, responses, cases, False, counts)
    sigma = answer_std(spread, cases, a.u)
    if not contact:
        return a, sigma
    lam = None
    if cases.kind == "displacement":
        lam = np.empty((cases.node.size, solver.roi.dim))
        for c in range(cases.q):
            at = np.flatnonzero(cases.case == c)
            lam[at] = solver.reactions(a.u[c])[cases.node[at]]
        return Answer(None, cases.values.copy(), lam), sigma[cases.case, cases.node]
    return Answer(None, a.u[cases.case, cases.node], None), sigma[cases.case, cases.node]
