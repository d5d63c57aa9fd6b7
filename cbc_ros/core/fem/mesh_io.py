"""Reading mesh files with meshio: every failure is a :class:`~.mesh.MeshError` naming the file and why.

meshio reports a file it cannot parse by printing to stdout and stderr and calling ``sys.exit(1)``; other
readers raise whatever their parser raises (XML, zlib, index, unicode errors).  :func:`read_file` runs
the reader with both streams captured and turns every one of those outcomes, ``SystemExit`` included,
into a MeshError carrying meshio's own words; warnings of a successful read go to the log.  A Gmsh 1 file
(``$NOD`` / ``$ELM`` sections, no ``$MeshFormat``; meshio reads Gmsh 2.2 and 4.1 only) is named as such, with
the gmsh command that converts it.

:func:`load_mesh` is the reader a caller uses (:func:`read_file`, then :func:`mesh_from_meshio`).
:func:`facet_nodes` and :func:`point_data_nodes` give node sets from a file's facet labels (the cell
data of lower-dimensional cells, e.g. gmsh physical surfaces) and point-data arrays, for the node-set
selectors of :mod:`.node_sets`.
"""
from __future__ import annotations

import contextlib
import io
import logging
import os
from pathlib import Path

import numpy as np

from .mesh import Mesh, MeshError, orient_cells, validate_mesh

log = logging.getLogger(__name__)

_SIMPLEX = {"triangle": 2, "tetra": 3}
#: Cell types meshio may report for lower-dimensional (facet) cells of a first-order simplex mesh -> dim.
FACET_TYPES = {"vertex": 0, "line": 1, "triangle": 2}


def read_file(path):
    """The meshio.Mesh in ``path``; MeshError ``"<path>: <reason>"`` for anything meshio cannot read."""
    import meshio

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: no such file" if not path.exists() else f"{path}: not a regular file")
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), _unwrapped():
            mesh = meshio.read(path)
    except SystemExit:
        said = _said(out, err) or "no reader accepted it"
        raise MeshError(f"{path}: meshio cannot read it: {_gmsh1(path, said) or said}") from None
    except Exception as exc:  # noqa: BLE001  (every parser error is a bad file to the caller)
        said = f"{type(exc).__name__}: {exc}" + (f" ({_said(out, err)})" if _said(out, err) else "")
        raise MeshError(f"{path}: meshio cannot read it: {_gmsh1(path, said) or said}") from None
    said = _said(out, err)
    if said:
        log.warning("%s: meshio: %s", path, said)
    return mesh


def _gmsh1(path: Path, said: str) -> str:
    """The reason to give for a Gmsh 1 file that meshio refused (``said``), or "" for any other file."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(1 << 16)
    except OSError:
        return ""
    lines = {line.strip() for line in head.splitlines()}
    if not lines & {b"$NOD", b"$ELM"} or b"$MeshFormat" in lines:
        return ""
    out = path.with_name(f"{path.stem}.msh22.msh")
    return (f"a Gmsh 1 file ($NOD / $ELM sections, no $MeshFormat), which meshio does not read (it reads Gmsh 2.2 "
            f"and 4.1); convert it with `gmsh {path} -save -format msh22 -o {out}` (`pip install gmsh` has the "
            f"executable) and use that file (meshio said: {said})")


def load_mesh(path, scale: float = 1.0, label_key: str | None = None, orient: bool = False) -> Mesh:
    """Read a meshio file of first-order triangles or tetrahedra.

    scale: factor from file units to metres (1e-3 for mm).  Labels come from cell data ``label_key``
    (default: ``gmsh:physical``, else ``material``, else all 1).  Node sets come from integer or
    boolean point data (nonzero = member) and from named lower-dimensional gmsh physical groups.
    orient: flip inverted cells instead of rejecting them.  Every failure, a file meshio cannot read
    included, is a :class:`MeshError` naming the file and the reason.
    """
    return mesh_from_meshio(read_file(path), path, scale, label_key, orient)


def _point_dim(points: np.ndarray, cell_type: str) -> int:
    if cell_type == "tetra" or points.shape[1] == 2:
        return points.shape[1]
    z = points[:, 2]
    return 2 if np.ptp(z) == 0.0 else 3


def mesh_from_meshio(m, path, scale: float = 1.0, label_key: str | None = None, orient: bool = False,
                     warn_unused: bool = True) -> Mesh:
    """:func:`load_mesh` of a meshio.Mesh ``m`` read from ``path`` (named in the errors); ``warn_unused``: log
    the nodes no cell uses (a caller that drops them says so itself)."""
    types = {b.type for b in m.cells}
    vol = types & set(_SIMPLEX)
    if "tetra" in vol:
        vol = {"tetra"}
    unsupported = types - set(_SIMPLEX) - set(FACET_TYPES)
    if not vol or unsupported:
        raise MeshError(f"{path}: unsupported cell types {sorted(unsupported or types)}; need first-order "
                        "'tetra' (3D) or 'triangle' (2D, in a plane z = const), lower-dimensional cells optional")
    ctype = vol.pop()
    dim = _point_dim(m.points, ctype)
    if ctype == "triangle" and dim == 3:
        raise MeshError(f"{path}: triangles in 3D space (a surface mesh) and no tetrahedra; a 3D model needs "
                        "'tetra' cells, a 2D one triangles in a plane z = const")
    blocks = [i for i, b in enumerate(m.cells) if b.type == ctype]
    cells = np.concatenate([m.cells[i].data for i in blocks]).astype(np.int64)
    keys = [label_key] if label_key else ["gmsh:physical", "material"]
    labels = None
    for key in keys:
        if key in m.cell_data:
            labels = np.concatenate([np.asarray(m.cell_data[key][i]).ravel() for i in blocks])
            break
    else:
        if label_key:
            raise MeshError(f"{path}: no cell data field '{label_key}' (have {sorted(m.cell_data)})")
    points = np.asarray(m.points[:, :dim], dtype=np.float64) * scale
    node_sets = _node_sets(m, ctype)
    if orient:
        cells = orient_cells(points, cells)
    mesh = Mesh(points, cells, labels, node_sets)
    try:
        validate_mesh(mesh, warn_unused=warn_unused)
    except MeshError as exc:
        raise MeshError(f"{path}: {exc}") from None
    return mesh


def _node_sets(m, ctype: str) -> dict:
    sets = {}
    for name, arr in m.point_data.items():
        arr = np.asarray(arr)
        if arr.ndim == 1 and (arr.dtype.kind in "biu"):
            sets[name] = np.flatnonzero(arr)
    # gmsh physical tags are unique per dimension only: look names up by (tag, dim).
    names = {(int(v[0]), int(v[1])): k for k, v in m.field_data.items() if len(v) >= 2}
    phys = m.cell_data.get("gmsh:physical")
    if phys is not None:
        for i, block in enumerate(m.cells):
            if block.type == ctype:
                continue
            for tag in np.unique(phys[i]):
                name = names.get((int(tag), FACET_TYPES[block.type]), f"physical_{int(tag)}")
                nodes = np.unique(block.data[np.asarray(phys[i]) == tag])
                sets[name] = np.union1d(sets.get(name, np.empty(0, np.int64)), nodes)
    return sets


@contextlib.contextmanager
def _unwrapped():
    """meshio prints through rich, which wraps at 80 columns unless COLUMNS says otherwise."""
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100000"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old


def _said(*streams) -> str:
    lines = [line.strip().removeprefix("Error: ") for s in streams for line in s.getvalue().splitlines()]
    return "; ".join(line for line in lines if line)


def facet_nodes(m, field: str, values, volume_type: str) -> np.ndarray:
    """Nodes of the lower-dimensional cells of ``m`` whose cell data ``field`` is one of ``values``.

    ValueError naming the field when no facet block carries it (the fields facets do carry are listed).
    """
    values = np.asarray(values)
    found, nodes = False, []
    for i, block in enumerate(m.cells):
        if block.type == volume_type or block.type not in FACET_TYPES or field not in m.cell_data:
            continue
        data = np.asarray(m.cell_data[field][i]).ravel()
        found = True
        nodes.append(np.asarray(block.data, np.int64)[np.isin(data, values)].ravel())
    if not found:
        have = sorted(k for k in m.cell_data if any(b.type != volume_type for b in m.cells))
        raise ValueError(f"no facet cells with cell data {field!r} in the mesh file "
                         f"(facet fields: {have or 'none, the file has no facet cells'})")
    return np.unique(np.concatenate(nodes)) if nodes else np.empty(0, np.int64)


def point_data_nodes(m, field: str, values) -> np.ndarray:
    """Nodes where the mesh file's point data ``field`` (a scalar per node) is one of ``values``."""
    if field not in m.point_data:
        raise ValueError(f"no point data {field!r} in the mesh file (have {sorted(m.point_data)})")
    data = np.asarray(m.point_data[field])
    if data.ndim != 1:
        raise ValueError(f"point data {field!r} has shape {data.shape}; a node set needs one value per node")
    return np.flatnonzero(np.isin(data, np.asarray(values)))
