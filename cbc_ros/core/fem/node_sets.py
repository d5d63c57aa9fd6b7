"""Node sets from the configuration, for meshes that carry none (or not the ones a scene needs).

Each entry of ``scene.node_sets`` is one string ``"NAME: KIND ARGS..."``; entries are applied in order,
entries with the same NAME add up (union), and ``"NAME: not KIND ARGS..."`` removes what that selector
picks from NAME as built so far.  Coordinates are in metres (after ``mesh_scale``), in the mesh's frame.

Geometric selectors pick **boundary nodes** only (node sets of a scene are held, interface or free
surface nodes, all on the boundary):

``box LO... HI...``      boundary nodes in the closed axis-aligned box (2 * dim numbers)
``halfspace N... C``     boundary nodes with N . x >= C (dim + 1 numbers; N need not be a unit vector)
``sphere C... R``        boundary nodes within R of the centre C (dim + 1 numbers)
``boundary``             every boundary node

File selectors pick what the file says, interior nodes included:

``facets FIELD V...``    nodes of the file's lower-dimensional cells (facets: triangles of a tetrahedral
                         mesh, lines of a triangular one) whose cell data FIELD is one of the values,
                         e.g. ``facets gmsh:physical 3`` for gmsh physical surface 3
``point_data FIELD V...`` nodes whose point data FIELD is one of the values
``set NAME...``          the union of node sets defined already (in the file or by earlier entries)

Every mistake (unknown kind, wrong count, a number that is not one, a field the file lacks, a set that
ends up empty, a name the file already has) is a ValueError naming the entry.
"""
from __future__ import annotations

import numpy as np

from .mesh import Mesh
from .mesh_io import facet_nodes, point_data_nodes

GEOMETRIC = ("box", "halfspace", "sphere", "boundary")
FROM_FILE = ("facets", "point_data", "set")
KINDS = GEOMETRIC + FROM_FILE
REL_TOL = 1e-9                  # of the mesh's largest extent: coordinates on a selector's face count


def with_node_sets(mesh: Mesh, entries, source=None) -> Mesh:
    """``mesh`` with the node sets ``entries`` define added; ``source``: the meshio.Mesh it was read
    from, same node numbering (None for a mesh built in code: file selectors are then refused)."""
    entries = list(entries or [])
    if not entries:
        return mesh
    sets, defined = dict(mesh.node_sets), {}
    boundary = mesh.boundary_nodes()
    for entry in entries:
        name, negate, kind, args = _parse(entry)
        if name in mesh.node_sets:
            raise ValueError(f"scene.node_sets entry {entry!r}: the mesh file already has a node set {name!r} "
                             "(choose another name)")
        try:
            nodes = _select(mesh, boundary, sets, kind, args, source)
        except ValueError as exc:
            raise ValueError(f"scene.node_sets entry {entry!r}: {exc}") from None
        have = defined.get(name, np.empty(0, np.int64))
        defined[name] = sets[name] = np.setdiff1d(have, nodes) if negate else np.union1d(have, nodes)
    empty = [n for n, v in defined.items() if v.size == 0]
    if empty:
        raise ValueError(f"scene.node_sets: node set(s) {empty} select no nodes")
    return Mesh(mesh.points, mesh.cells, mesh.labels, sets)


def _parse(entry):
    if not isinstance(entry, str) or ":" not in entry:
        raise ValueError(f"scene.node_sets entry {entry!r} is not 'NAME: KIND ARGS...' (kinds: {list(KINDS)})")
    name, rest = (part.strip() for part in entry.split(":", 1))
    words = rest.split()
    negate = bool(words) and words[0] == "not"
    words = words[1:] if negate else words
    if not name or not words or words[0] not in KINDS:
        got = words[0] if words else "nothing"
        raise ValueError(f"scene.node_sets entry {entry!r}: need 'NAME: [not] KIND ARGS...' with KIND one of "
                         f"{list(KINDS)}, got name {name!r} and kind {got!r}")
    return name, negate, words[0], words[1:]


def _numbers(args, count: int, what: str) -> np.ndarray:
    if len(args) != count:
        raise ValueError(f"{what} needs {count} numbers, got {len(args)}")
    try:
        values = np.array([float(a) for a in args])
    except ValueError:
        raise ValueError(f"{what} needs numbers, got {args}") from None
    if not np.isfinite(values).all():
        raise ValueError(f"{what} needs finite numbers, got {args}")
    return values


def _select(mesh, boundary, sets, kind, args, source) -> np.ndarray:
    d, pts = mesh.dim, mesh.points[boundary]
    tol = REL_TOL * float(np.ptp(mesh.points, axis=0).max())
    if kind == "boundary":
        if args:
            raise ValueError(f"'boundary' takes no arguments, got {args}")
        return boundary
    if kind == "box":
        v = _numbers(args, 2 * d, f"'box' in {d}D (lo then hi)")
        if (v[:d] > v[d:]).any():
            raise ValueError(f"'box' lo {v[:d].tolist()} exceeds hi {v[d:].tolist()}")
        return boundary[((pts >= v[:d] - tol) & (pts <= v[d:] + tol)).all(axis=1)]
    if kind == "halfspace":
        v = _numbers(args, d + 1, f"'halfspace' in {d}D (normal then offset)")
        scale = np.linalg.norm(v[:d])
        if scale == 0:
            raise ValueError("'halfspace' needs a nonzero normal")
        return boundary[pts @ v[:d] >= v[d] - tol * scale]
    if kind == "sphere":
        v = _numbers(args, d + 1, f"'sphere' in {d}D (centre then radius)")
        return boundary[np.linalg.norm(pts - v[:d], axis=1) <= v[d] + tol]
    if kind == "set":
        missing = [a for a in args if a not in sets]
        if not args or missing:
            raise ValueError(f"'set' needs names of node sets defined already; unknown {missing or 'none given'} "
                             f"(have {sorted(sets)})")
        return np.unique(np.concatenate([sets[a] for a in args]))
    if source is None:
        raise ValueError(f"{kind!r} reads the mesh file, and this mesh is built in code (no scene.mesh_file)")
    if len(args) < 2:
        raise ValueError(f"{kind!r} needs a field name and at least one value, got {args}")
    values = _numbers(args[1:], len(args) - 1, f"{kind!r} values")
    if kind == "facets":
        return facet_nodes(source, args[0], values, "tetra" if mesh.dim == 3 else "triangle")
    return point_data_nodes(source, args[0], values)
