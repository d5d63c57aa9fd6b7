"""The padding model's basis: its matrices as packed upper triangles, and the compliance of a set of moduli."""
from __future__ import annotations

import numpy as np

from .compliance import CoupledCompliance


class PaddingBasis:
    """Basis matrices (``size`` x ``size``, N/m per Pa), labelled ``labels[k]`` (``(thickness_m, group)``),
    each symmetric and stored as its upper triangle (row-major ``triu_indices``): ``packed``
    (k, size (size + 1) / 2), half the memory of the full matrices.

    They act on the displacements of the ROI nodes ``nodes`` (moving interface nodes) directly
    (``restriction`` None: size = |nodes| d, DOFs ``node_dofs(nodes)``), or on coarse interface DOFs that
    ``restriction`` (sparse, size x ROI DOFs) takes from the ROI's displacements
    (:mod:`~cbc_ros.core.scene.surface`): ``C = P^T (sum_k w_k C_k) P``.
    """

    def __init__(self, nodes, packed, labels, size: int, restriction=None):
        self.nodes, self.packed, self.labels, self.size = nodes, packed, labels, size
        self.restriction = restriction
        self._iu = np.triu_indices(size)
        self._full = None

    def _unpack(self, c: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The symmetric matrix whose upper triangle is ``c`` (exactly symmetric), in ``out`` if given."""
        C = np.empty((self.size, self.size)) if out is None else out
        C[self._iu] = c
        C.T[self._iu] = c
        return C

    def matrix(self, weights) -> np.ndarray:
        """``sum_k weights[k] mats[k]`` (dense, on the basis' DOFs; exactly symmetric)."""
        return self._unpack(np.asarray(weights, float) @ self.packed)

    def compliance(self, weights, dim: int, meta=None) -> CoupledCompliance:
        """The compliance of moduli ``weights`` (Pa) as a :class:`CoupledCompliance` on the ROI."""
        return CoupledCompliance(self.nodes, self.matrix(weights), dim, meta, self.restriction)

    @property
    def mats(self) -> np.ndarray:
        """Every basis matrix in full, (k, size, size), read-only: twice the memory of the basis, unpacked on the
        first call and shared by every caller after it (the estimator's fit, each predictive spread, each
        ranking of where to palpate next)."""
        if self._full is None:
            out = np.empty((len(self.packed), self.size, self.size))
            for M, c in zip(out, self.packed):
                self._unpack(c, M)
            out.setflags(write=False)
            self._full = out
        return self._full
