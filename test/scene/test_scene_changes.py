"""Changed bodies (issue 23): the exterior's compliance is the Schur complement of the exterior's own
stiffness, linear in its Young's moduli, so scaling them by k scales C by exactly k and leaves the ROI
model alone; holding exterior nodes only stiffens (C grows by a PSD matrix)."""
import numpy as np
import pytest

from cbc_ros.core.cbc.condensation import exact_compliance
from cbc_ros.core.scene.changes import exterior_cells, held_exterior, scaled_exterior
from test_cbc_helpers import scene


@pytest.mark.parametrize("dim", [2, 3])
def test_scaled_exterior_scales_the_compliance(dim):
    sc = scene(dim, "top")
    assert scaled_exterior(sc, 1.0) is sc
    k = 3.0
    new = scaled_exterior(sc, k)
    assert np.array_equal(new.sub.node_map, sc.sub.node_map)
    assert abs(new.roi.K - sc.roi.K).max() <= 1e-12 * abs(sc.roi.K).max()
    C0, C1 = exact_compliance(sc), exact_compliance(new)
    np.testing.assert_allclose(C1, k * C0, rtol=1e-9, atol=1e-9 * abs(C0).max())
    assert exterior_cells(sc).sum() == len(sc.full.cells) - sc.roi_cells.sum()


def test_held_exterior_stiffens_and_refuses_roi_nodes():
    sc = scene(2, "top")
    ext = np.flatnonzero(sc.sub.full_to_sub < 0)
    far = ext[np.argsort(sc.full.points[ext, 0])[-4:]]            # four exterior nodes at the right edge
    C0, C1 = exact_compliance(sc), exact_compliance(held_exterior(sc, far))
    assert np.linalg.eigvalsh(C1 - C0).min() >= -1e-9 * abs(C0).max() and abs(C1 - C0).max() > 0
    with pytest.raises(ValueError, match="ROI nodes"):
        held_exterior(sc, sc.sub.node_map[:2])
    with pytest.raises(ValueError, match="factor"):
        scaled_exterior(sc, 0.0)
