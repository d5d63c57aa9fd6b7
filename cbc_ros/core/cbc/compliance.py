"""Node-wise compliance: one symmetric d x d spring block per interface node, and its file format.

File format (JSON, UTF-8)::

    {"format": "cbc_ros.compliance", "version": 1, "dim": 3, "model": "diag",
     "nodes": [i, ...],                  # ROI node indices
     "blocks": [[[kxx, kxy, kxz], ...], ...],  # N/m, one symmetric d x d block per node
     "meta": {...}}                      # free-form: estimator state, observation count

A coupled compliance (:class:`CoupledCompliance`, model ``"coupled"``) also has the field
``"matrix"``: the dense symmetric PSD stiffness (N/m) on the DOFs of ``nodes`` (node-major, d |nodes|
square); its ``"blocks"`` are that matrix's node-diagonal blocks, for readers that only use those.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..fem.assembly import element_dofs, scatter_blocks

FORMAT = "cbc_ros.compliance"


@dataclass
class Compliance:
    """Spring blocks ``blocks[k]`` (N/m, symmetric d x d) at ROI node ``nodes[k]``."""

    nodes: np.ndarray
    blocks: np.ndarray
    model: str = "block"
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.nodes = np.asarray(self.nodes, dtype=np.int64).ravel()
        self.blocks = np.asarray(self.blocks, dtype=float)
        if self.blocks.ndim != 3 or self.blocks.shape[0] != self.nodes.size or \
                self.blocks.shape[1] != self.blocks.shape[2]:
            raise ValueError(f"blocks must be ({self.nodes.size}, d, d), got {self.blocks.shape}")
        bad = np.flatnonzero(~np.isfinite(self.blocks).all(axis=(1, 2)))
        if bad.size:
            raise ValueError(f"compliance block of node {self.nodes[bad[0]]} is not finite")
        asym = np.abs(self.blocks - np.swapaxes(self.blocks, 1, 2)).max(axis=(1, 2), initial=0.0)
        bad = np.flatnonzero(asym > 1e-9 * np.abs(self.blocks).max(axis=(1, 2), initial=0.0))
        if bad.size:
            raise ValueError(f"compliance block of node {self.nodes[bad[0]]} is not symmetric")
        uniq, counts = np.unique(self.nodes, return_counts=True)
        if uniq.size != self.nodes.size or (uniq.size and uniq[0] < 0):
            raise ValueError(f"compliance nodes must be distinct and non-negative; repeated: "
                             f"{uniq[counts > 1][:10].tolist()}, smallest: {uniq[:1].tolist()}")
        if self.model not in self._MODELS:
            raise ValueError(f"compliance model must be one of {self._MODELS}, got {self.model!r}")

    _MODELS = ("diag", "block")

    @property
    def dim(self) -> int:
        """Spatial dimension."""
        return self.blocks.shape[1]

    def matrix(self, n_nodes: int) -> sp.csr_matrix:
        """The block-diagonal compliance as a sparse (n_nodes d, n_nodes d) matrix."""
        return scatter_blocks(element_dofs(self.nodes[:, None], self.dim), self.blocks, n_nodes * self.dim)

    def min_eigenvalue(self) -> float:
        """Smallest eigenvalue over all blocks (>= 0 for a physical, PSD compliance)."""
        return float(np.linalg.eigvalsh(_sym(self.blocks)).min()) if self.nodes.size else 0.0

    def to_dict(self) -> dict:
        """JSON-ready dictionary in the documented file format."""
        return {"format": FORMAT, "version": 1, "dim": self.dim, "model": self.model,
                "nodes": self.nodes.tolist(), "blocks": self.blocks.tolist(), "meta": self.meta}

    def save(self, path) -> None:
        """Write the documented JSON file (atomically: a temporary file renamed into place)."""
        tmp = f"{path}.tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(self.to_dict(), fh)
        os.replace(tmp, path)

    @classmethod
    def from_dict(cls, data: dict) -> "Compliance":
        """Parse the documented format; raises ValueError naming the bad field."""
        if not isinstance(data, dict):
            raise ValueError(f"compliance data must be a JSON object, got {type(data).__name__}")
        if data.get("format") != FORMAT or data.get("version") != 1:
            raise ValueError(f"not a {FORMAT} version 1 file (format={data.get('format')!r}, "
                             f"version={data.get('version')!r})")
        missing = [k for k in ("dim", "nodes", "blocks") if k not in data]
        if missing:
            raise ValueError(f"compliance file lacks field(s) {missing}")
        d = data["dim"]
        if d not in (2, 3):
            raise ValueError(f"field 'dim' must be 2 or 3, got {d!r}")
        try:
            nodes = np.asarray(data["nodes"], float)
            blocks = np.asarray(data["blocks"], float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"fields 'nodes' and 'blocks' must be numeric arrays ({exc})") from None
        if nodes.ndim != 1 or np.any(nodes != np.round(nodes)) or np.any(nodes < 0):
            raise ValueError(f"field 'nodes' must be a list of non-negative integers, got shape {nodes.shape}")
        if blocks.shape != (nodes.size, d, d):
            raise ValueError(f"field 'blocks' must have shape ({nodes.size}, {d}, {d}) for {nodes.size} nodes "
                             f"in {d}D, got {blocks.shape}")
        model = data.get("model", "block")
        if model == "coupled":
            P = _restriction_field(data)
            k = nodes.size * d if P is None else P.shape[0]
            return CoupledCompliance.from_matrix(nodes.astype(np.int64), _matrix_field(data, k), d,
                                                 dict(data.get("meta", {})), P)
        if model not in ("diag", "block"):
            raise ValueError(f"field 'model' must be 'diag', 'block' or 'coupled', got {model!r}")
        return cls(nodes.astype(np.int64), blocks, model, dict(data.get("meta", {})))

    @classmethod
    def load(cls, path) -> "Compliance":
        """Read a file written by :meth:`save`."""
        with open(path, encoding="utf-8") as fh:
            return cls.from_dict(json.load(fh))


class CoupledCompliance(Compliance):
    """A dense symmetric PSD stiffness ``coupled`` (N/m) that also couples different interface nodes.

    Without ``restriction`` it acts on the DOFs of ``nodes`` (node-major, d |nodes| square).  With a
    ``restriction`` P (sparse, c x ROI DOFs: coarse interface DOFs from the ROI's displacements) it is
    c x c and the ROI sees ``P^T coupled P`` (low rank: :mod:`~cbc_ros.core.scene.surface`); ``nodes`` are then
    the ROI nodes P reads.  ``blocks`` holds the node-diagonal blocks of the stiffness on ``nodes``.
    """

    _MODELS = ("coupled",)

    def __init__(self, nodes, coupled, dim: int, meta: dict | None = None, restriction=None):
        nodes = np.asarray(nodes, dtype=np.int64).ravel()
        coupled = np.asarray(coupled, dtype=float)
        P = None if restriction is None else sp.csr_matrix(restriction)
        k = nodes.size * dim if P is None else P.shape[0]
        if coupled.shape != (k, k):
            raise ValueError(f"coupled compliance must be ({k}, {k}) for {nodes.size} nodes in {dim}D"
                             f"{'' if P is None else ' through its restriction'}, got {coupled.shape}")
        if not np.isfinite(coupled).all() or (P is not None and not np.isfinite(P.data).all()):
            raise ValueError("coupled compliance has non-finite entries")
        scale = np.abs(coupled).max(initial=0.0)
        if np.abs(coupled - coupled.T).max(initial=0.0) > 1e-9 * scale:
            raise ValueError("coupled compliance is not symmetric")
        self.coupled = 0.5 * (coupled + coupled.T)
        self.restriction = P
        if P is None:
            blocks = blocks_from_matrix(self.coupled, np.arange(nodes.size), dim)
        else:
            blocks = _restricted_blocks(P, self.coupled, nodes, dim)
        super().__init__(nodes, blocks, "coupled", dict(meta or {}))

    @classmethod
    def from_matrix(cls, nodes, coupled, dim: int, meta=None, restriction=None) -> "CoupledCompliance":
        """The same as the constructor (named for symmetry with :meth:`Compliance.from_dict`)."""
        return cls(nodes, coupled, dim, meta, restriction)

    @property
    def low_rank(self) -> bool:
        """True when the stiffness acts through a restriction (``P^T coupled P``)."""
        return self.restriction is not None

    def matrix(self, n_nodes: int) -> sp.csr_matrix:
        """The coupled compliance as a sparse (n_nodes d, n_nodes d) matrix (dense on the interface)."""
        if self.restriction is not None:
            P = self.restriction
            if P.shape[1] != n_nodes * self.dim:
                raise ValueError(f"compliance restriction reads {P.shape[1]} DOFs but the ROI has {n_nodes * self.dim}")
            return sp.csr_matrix(P.T @ sp.csr_matrix(self.coupled) @ P)
        dofs = element_dofs(self.nodes[:, None], self.dim).ravel()
        return scatter_blocks(dofs[None, :], self.coupled[None], n_nodes * self.dim)

    def min_eigenvalue(self) -> float:
        """Smallest eigenvalue of the coupled matrix (>= 0 for a physical compliance)."""
        return float(np.linalg.eigvalsh(self.coupled).min()) if self.nodes.size else 0.0

    def to_dict(self) -> dict:
        """JSON-ready dictionary: the node-wise format plus the field ``"matrix"`` (and ``"restriction"``:
        ``{"shape", "rows", "cols", "values"}`` triplets, when low rank)."""
        out = dict(super().to_dict(), matrix=self.coupled.tolist())
        if self.restriction is not None:
            coo = self.restriction.tocoo()
            out["restriction"] = {"shape": list(coo.shape), "rows": coo.row.tolist(), "cols": coo.col.tolist(),
                                  "values": coo.data.tolist()}
        return out


def _restricted_blocks(P: sp.csr_matrix, C: np.ndarray, nodes: np.ndarray, d: int) -> np.ndarray:
    """Node-diagonal d x d blocks of ``P^T C P`` at ``nodes``: ``sum P[r, (n, a)] (C P)[r, (n, b)]`` over the
    few nonzeros of each column of P, without forming the (n d)^2 matrix."""
    cols = (nodes[:, None] * d + np.arange(d)).ravel()
    Pn = P[:, cols].tocsc()
    CP = np.asarray((Pn.T @ C).T)                     # (c, n d) dense: C times the selected columns of P
    coo = Pn.tocoo()
    node, a = np.divmod(coo.col, d)
    blocks = np.zeros((nodes.size, d, d))
    np.add.at(blocks, (node, a), coo.data[:, None] * CP[coo.row[:, None], node[:, None] * d + np.arange(d)])
    return blocks


def _restriction_field(data: dict):
    """The optional sparse restriction of a coupled compliance file (None when absent)."""
    r = data.get("restriction")
    if r is None:
        return None
    try:
        shape = tuple(int(x) for x in r["shape"])
        rows, cols = np.asarray(r["rows"], np.int64), np.asarray(r["cols"], np.int64)
        vals = np.asarray(r["values"], float)
        return sp.csr_matrix((vals, (rows, cols)), shape=shape)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"field 'restriction' must hold 'shape', 'rows', 'cols', 'values' ({exc})") from None


def _matrix_field(data: dict, k: int) -> np.ndarray:
    if "matrix" not in data:
        raise ValueError("a 'coupled' compliance file lacks the field 'matrix'")
    try:
        C = np.asarray(data["matrix"], float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"field 'matrix' must be a numeric array ({exc})") from None
    if C.shape != (k, k):
        raise ValueError(f"field 'matrix' must have shape ({k}, {k}), got {C.shape}")
    return C


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def project_psd(blocks: np.ndarray) -> np.ndarray:
    """Nearest symmetric PSD blocks in the Frobenius norm (negative eigenvalues clipped to 0)."""
    w, v = np.linalg.eigh(_sym(blocks))
    return np.einsum("...ij,...j,...kj->...ik", v, np.clip(w, 0.0, None), v)


def blocks_from_matrix(C, nodes, dim: int) -> np.ndarray:
    """The node-diagonal d x d blocks of a (sparse or dense) matrix at ``nodes``."""
    dofs = np.asarray(nodes)[:, None] * dim + np.arange(dim)
    C = C.toarray() if sp.issparse(C) else np.asarray(C)
    return C[dofs[:, :, None], dofs[:, None, :]]
