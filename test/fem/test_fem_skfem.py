"""Second opinion: scikit-fem assembles the same linear-elasticity stiffness (test-only dependency).

Two materials on an irregular mesh: skfem assembles each material's elements with its own Lame
parameters (``Basis(..., elements=...)``) and the parts are summed.  skfem numbers DOFs through
``basis.nodal_dofs[component, node]``; we number them node * dim + component.
"""
import numpy as np
import pytest

from cbc_ros.core.fem.assembly import stiffness
from cbc_ros.core.fem.mesh import box_mesh
from test_fem_helpers import delaunay_mesh

skfem = pytest.importorskip("skfem")
from skfem.models.elasticity import lame_parameters as skfem_lame  # noqa: E402
from skfem.models.elasticity import linear_elasticity  # noqa: E402

MATS = {1: (2.0e3, 0.28), 2: (9.0e4, 0.45)}


def two_labels(mesh):
    c = mesh.points[mesh.cells].mean(axis=1)
    mesh.labels = np.where(np.linalg.norm(c - 0.5, axis=1) < 0.3, 2, 1)
    assert set(np.unique(mesh.labels)) == {1, 2}
    return mesh


def skfem_stiffness(mesh):
    """Our DOF order, skfem's assembly: K[our, our] from a per-material sum."""
    Mesh = skfem.MeshTri if mesh.dim == 2 else skfem.MeshTet
    P1 = skfem.ElementTriP1() if mesh.dim == 2 else skfem.ElementTetP1()
    m = Mesh(mesh.points.T.copy(), mesh.cells.T.copy())
    K = 0
    for label, (E, nu) in MATS.items():
        basis = skfem.Basis(m, skfem.ElementVector(P1), elements=np.flatnonzero(mesh.labels == label))
        K = K + linear_elasticity(*skfem_lame(E, nu)).assemble(basis)
    nodal = basis.nodal_dofs                                       # (dim, n_nodes): skfem DOF of (component, node)
    assert nodal.shape == (mesh.dim, mesh.n_nodes)
    perm = nodal.T.ravel()                                         # our DOF i -> skfem DOF perm[i]
    return K.tocsr()[perm][:, perm]


@pytest.mark.parametrize("make", [lambda: box_mesh((1.0, 1.0), (9, 7), perturb=0.22, seed=3),
                                  lambda: delaunay_mesh(2, 150, seed=8),
                                  lambda: box_mesh((1.0, 1.0, 1.0), (4, 5, 3), perturb=0.22, seed=5),
                                  lambda: delaunay_mesh(3, 150, seed=9)],
                         ids=["box2d", "delaunay2d", "box3d", "delaunay3d"])
def test_stiffness_agrees_with_scikit_fem(make):
    mesh = two_labels(make())
    ours = stiffness(mesh, MATS, plane="strain")                   # skfem's 2D elasticity is plane strain
    ref = skfem_stiffness(mesh)
    assert abs(ours - ref).max() <= 1e-12 * abs(ref).max()
    # Not trivially equal: the two materials matter, and swapping them changes the matrix.
    swapped = stiffness(mesh, {1: MATS[2], 2: MATS[1]})
    assert abs(swapped - ref).max() > 1e-3 * abs(ref).max()
