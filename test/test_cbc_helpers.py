"""Scenes and independent reference computations for the CBC tests (imported by the other test_cbc_*).

Scenes are structured box meshes (2D 8 x 8, 3D 5 x 5 x 5) with the bottom face fixed, two materials
split by a plane that cuts both the ROI and the exterior, interior nodes perturbed so that no symmetry
makes a result right by accident, and a grid-aligned ROI box.  Because the ROI is a box of grid cells,
its node classes can be derived from grid indices alone, independently of the core's cell-based rule.

The reference least-squares systems are written from the paper's eq. (6) (rows ``c1 ux + c3 uy = bx``,
``c3 ux + c2 uy = by``) and their 3D analogue, not from the estimator's basis matrices.
"""
from functools import lru_cache

import numpy as np
import pytest

from cbc_ros.core.cbc.compliance import Compliance
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.fem.mesh import Mesh, box_mesh
from cbc_ros.core.scene.model import RoiModel, Scene

MATS = {1: (3.0e3, 0.3), 2: (2.5e4, 0.45)}
DIVS = {2: (8, 8), 3: (5, 5, 5)}
# ROI boxes in grid-cell indices (lo, hi) per axis; the last axis is vertical, index 0 the fixed bottom.
ROI_BOXES = {
    (2, "top"): ((2, 6), (3, 8)),           # touches the free top, no fixed nodes
    (2, "bottom"): ((2, 6), (0, 8)),        # a full-height column: stands on the fixed bottom
    (3, "top"): ((1, 4), (1, 4), (2, 5)),
    (3, "bottom"): ((1, 4), (1, 4), (0, 5)),
}


@lru_cache(maxsize=None)
def scene(dim: int, where: str) -> Scene:
    """A full model with a fixed bottom and the ROI box ``ROI_BOXES[(dim, where)]`` (cached: read-only!)."""
    div = np.array(DIVS[dim])
    base = box_mesh([1.0] * dim, div)
    ijk = np.rint(base.points * div).astype(int)                   # grid index of every node
    cell_lo = ijk[base.cells].min(axis=1)
    box = ROI_BOXES[(dim, where)]
    roi_cells = np.all([(cell_lo[:, a] >= lo) & (cell_lo[:, a] < hi) for a, (lo, hi) in enumerate(box)], axis=0)
    rng = np.random.default_rng(dim)
    pts = base.points.copy()
    inner = np.all((ijk > 0) & (ijk < div), axis=1)
    pts[inner] += 0.15 / div * rng.uniform(-1, 1, (inner.sum(), dim))
    centroid = pts[base.cells].mean(axis=1)
    labels = np.where(centroid[:, 0] + 0.3 * centroid[:, -1] < 0.62, 1, 2)
    mesh = Mesh(pts, base.cells, labels, base.node_sets)
    fixed = np.flatnonzero(ijk[:, -1] == 0)
    sc = Scene(mesh, MATS, fixed, roi_cells)
    sc.grid_index = ijk                                            # for the independent classification
    sc.roi_box = box
    return sc


def grid_classes(sc: Scene) -> dict:
    """ROI node classes from grid indices: the box faces inside the body are the interface."""
    ijk = sc.grid_index[sc.sub.node_map]
    div = np.array(DIVS[sc.dim])
    on_face = np.zeros(len(ijk), bool)
    on_inner_face = np.zeros(len(ijk), bool)
    for a, (lo, hi) in enumerate(sc.roi_box):
        for face, inside in ((lo, lo > 0), (hi, hi < div[a])):
            hit = ijk[:, a] == face
            on_face |= hit
            on_inner_face |= hit & inside
    fixed = ijk[:, -1] == 0
    return {"fixed": np.flatnonzero(fixed), "interface": np.flatnonzero(on_inner_face & ~fixed),
            "surface": np.flatnonzero(on_face & ~on_inner_face & ~fixed), "interior": np.flatnonzero(~on_face)}


def top_nodes(roi: RoiModel) -> np.ndarray:
    """ROI nodes on its top face (largest last coordinate), in ROI numbering."""
    z = roi.mesh.points[:, -1]
    return np.flatnonzero(np.isclose(z, z.max()))


def random_spd_blocks(rng, n: int, d: int, scale: float, model: str) -> np.ndarray:
    """n well-conditioned spring blocks with eigenvalues in [0.2, 2] scale; diagonal for 'diag'."""
    if model == "diag":
        return np.einsum("na,ab->nab", scale * rng.uniform(0.2, 2.0, (n, d)), np.eye(d))
    q, _ = np.linalg.qr(rng.standard_normal((n, d, d)))
    w = scale * rng.uniform(0.2, 2.0, (n, d))
    return np.einsum("nij,nj,nkj->nik", q, w, q)


def spring_scale(roi: RoiModel) -> float:
    """A spring stiffness of the order of the ROI's own nodal stiffness (N/m)."""
    return float(np.median(roi.K.diagonal()))


def spring_roi(dim, where, model, seed=5):
    """A stand-alone ROI model held by known springs ``truth`` at its interface, and its solver."""
    sc = scene(dim, where)
    roi = RoiModel(sc.roi.mesh, MATS, sc.roi.fixed, sc.roi.interface)
    rng = np.random.default_rng(seed)
    truth = Compliance(roi.interface, random_spd_blocks(rng, roi.interface.size, dim, spring_scale(roi), model),
                       model)
    return roi, truth, RoiSolver(roi, truth), rng


def fitted(estimator, observations):
    """Feed ``(u, manipulated)`` observations to a streaming estimator and return its estimate."""
    for u, m in observations:
        estimator.update(u, m)
    return estimator.estimate()


def palpations(rng, solver: RoiSolver, nodes, per_node: int, d0: float = 1e-3):
    """Noise-free palpation observations: for each node, ``per_node`` random probe displacements.

    Returns a list of ``(u (n, d), manipulated (1,))``.
    """
    out = []
    d = solver.roi.dim
    for node in np.atleast_1d(nodes):
        for _ in range(per_node):
            g = rng.standard_normal(d)
            g *= d0 / np.linalg.norm(g)
            out.append((solver.solve(nodes=[node], values=g[None]), np.array([node])))
    return out


def paper_rows(u_i: np.ndarray, b_i: np.ndarray, model: str):
    """The least-squares rows of one node and one observation, from the paper's eq. (6).

    Unknowns: 2D (c1, c2, c3) = (Cxx, Cyy, Cxy); 3D (Cxx, Cyy, Czz, Cxy, Cxz, Cyz); 'diag' keeps the first d.
    """
    if u_i.size == 2:
        ux, uy = u_i
        A = np.array([[ux, 0.0, uy],            # c1 ux + c3 uy = bx
                      [0.0, uy, ux]])           # c3 ux + c2 uy = by
    else:
        ux, uy, uz = u_i
        A = np.array([[ux, 0.0, 0.0, uy, uz, 0.0],     # Cxx ux + Cxy uy + Cxz uz = bx
                      [0.0, uy, 0.0, ux, 0.0, uz],     # Cxy ux + Cyy uy + Cyz uz = by
                      [0.0, 0.0, uz, 0.0, ux, uy]])    # Cxz ux + Cyz uy + Czz uz = bz
    d = u_i.size
    return (A[:, :d] if model == "diag" else A), b_i


def params_to_block(theta: np.ndarray, d: int) -> np.ndarray:
    """The symmetric block of the paper's unknown vector (see :func:`paper_rows`)."""
    C = np.diag(theta[:d])
    if theta.size > d:
        pairs = [(0, 1)] if d == 2 else [(0, 1), (0, 2), (1, 2)]
        for (a, b), c in zip(pairs, theta[d:]):
            C[a, b] = C[b, a] = c
    return C


def stacked_system(roi: RoiModel, observations, node: int, model: str):
    """The stacked rows of one interface node over all observations that do not manipulate it."""
    rows, rhs = [], []
    K = roi.K.toarray()
    for u, manipulated in observations:
        if node in set(np.atleast_1d(manipulated).tolist()):
            continue
        b = -(K @ u.ravel()).reshape(u.shape)
        A, r = paper_rows(u[node], b[node], model)
        rows.append(A)
        rhs.append(r)
    p = roi.dim if model == "diag" else roi.dim * (roi.dim + 1) // 2
    if not rows:
        return np.zeros((0, p)), np.zeros(0)
    return np.vstack(rows), np.concatenate(rhs)


def batch_min_norm(roi: RoiModel, observations, model: str) -> tuple[np.ndarray, list]:
    """Per interface node: min-norm least-squares block (np.linalg.lstsq) and the rank-deficient nodes."""
    d = roi.dim
    blocks, deficient = [], []
    for node in roi.interface:
        A, r = stacked_system(roi, observations, int(node), model)
        if A.shape[0] == 0:
            theta, rank = np.zeros(A.shape[1]), 0
        else:
            theta, _, rank, _ = np.linalg.lstsq(A, r, rcond=None)
        if rank < A.shape[1]:
            deficient.append(int(node))
        blocks.append(params_to_block(theta, d))
    return np.array(blocks), deficient


def normal_equation_tol(A) -> float:
    """Round-off bound of a fit through the normal equations (A^T A): eps times cond(A)^2 on A's range."""
    sv = np.linalg.svd(A, compute_uv=False) if A.size else np.zeros(1)
    sv = sv[sv > sv.max() * 1e-12]
    if sv.size == 0:
        return 1e-10
    return max(1e-10, 1e3 * np.finfo(float).eps * (sv.max() / sv.min()) ** 2)


def rel_err(a, b) -> float:
    """Largest absolute difference relative to the largest magnitude of b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def test_grid_classes_partition_every_scene():
    """The grid-index classification used as reference is itself a partition of the ROI nodes."""
    for key in ROI_BOXES:
        sc = scene(*key)
        cls = grid_classes(sc)
        allnodes = np.sort(np.concatenate(list(cls.values())))
        assert np.array_equal(allnodes, np.arange(sc.roi.mesh.n_nodes))
        assert (cls["fixed"].size > 0) == (key[1] == "bottom")


def test_paper_rows_reproduce_the_block_product():
    """Rows A(u) theta equal C(theta) u for random theta and u (2D and 3D)."""
    rng = np.random.default_rng(0)
    for d in (2, 3):
        theta = rng.standard_normal(d * (d + 1) // 2)
        u = rng.standard_normal(d)
        A, _ = paper_rows(u, np.zeros(d), "block")
        assert np.allclose(A @ theta, params_to_block(theta, d) @ u, rtol=1e-14, atol=1e-14)


@pytest.fixture(params=[2, 3], ids=["2d", "3d"])
def dim(request):
    """Spatial dimension."""
    return request.param


def palpated_default(scene, probe: int, values):
    """The default estimator fed full-model palpations of full-mesh node ``probe`` by each row of ``values``
    (m), estimated, with its quality report made without leave-one-probe-out (the covariance of
    :mod:`cbc_ros.core.cbc.uncertainty`): ``(est, comp)``."""
    from cbc_ros.core.cbc.registry import make_estimator
    from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
    d = scene.dim
    solver = LinearSolver(scene.K_full, node_dofs(scene.fixed, d))
    est = make_estimator("oe_padding", scene.roi)
    for v in np.atleast_2d(values):
        u = solver.solve(extra_dofs=node_dofs([probe], d), extra_values=v)[0].reshape(-1, d)
        est.update(u[scene.sub.node_map], [int(scene.sub.full_to_sub[probe])])
    comp = est.estimate()
    est.quality(comp, lopo=False)
    return est, comp
