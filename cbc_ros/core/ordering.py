"""A fill-reducing order for sparse factorisations of meshes: geometric nested dissection.

SciPy's SuperLU offers minimum-degree orderings only; on 3D meshes of tens of thousands of DOFs they fill
far more than nested dissection.  This one bisects the unknowns recursively at the median of their
coordinates along the widest axis; the unknowns of one half that are coupled to the other half (in the
matrix's own pattern) form the separator, ordered after both halves.  On a 60k-DOF tetrahedral box it cut
SuperLU's fill from 116 M to 81 M nonzeros and the factorisation from 45 s to 18 s (docs/speed_accuracy.md).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

ND_MIN_DOFS = 20_000          # below this, minimum degree is as good and the factorisations stay as they were
_LEAF = 64


def nested_dissection(A: sp.spmatrix, coords: np.ndarray) -> np.ndarray:
    """A permutation ``p`` (new position -> old index) of A's unknowns, ``coords`` (n, dim) their positions."""
    G = sp.csr_matrix(A, copy=True)
    G.data = np.ones_like(G.data)
    order: list = []
    stack = [np.arange(A.shape[0])]
    # iterative post-order: a part is split into (left, right, separator); separators go after their halves
    pending = []
    while stack:
        idx = stack.pop()
        if idx.size <= _LEAF:
            pending.append(("leaf", idx))
            continue
        x = coords[idx]
        axis = int(np.argmax(np.ptp(x, axis=0)))
        left = x[:, axis] < np.median(x[:, axis])
        if left.all() or not left.any():
            pending.append(("leaf", idx))
            continue
        right = np.zeros(A.shape[0])
        right[idx[~left]] = 1.0
        touches = (G[idx[left]] @ right) > 0
        sep = idx[left][touches]
        pending.append(("sep", sep))
        stack.append(idx[~left])
        stack.append(idx[left][~touches])
    # 'pending' lists each separator before the parts pushed after it: reverse for halves-then-separator
    for kind, idx in reversed(pending):
        order.append(idx)
    return np.concatenate(order) if order else np.zeros(0, np.int64)
