"""The series floating base in the padding compliance cloud: exact round trip, every malformed base refused."""
from __future__ import annotations

import numpy as np
import pytest
from std_msgs.msg import Header

from cbc_ros.core.cbc.condensation import exact_compliance_matrix
from cbc_ros.core.cbc.registry import make_estimator
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.fem.materials import Material
from cbc_ros.core.fem.mesh import box_mesh
from cbc_ros.core.fem.submodel import cells_in_box
from cbc_ros.core.scene.model import Scene
from cbc_ros.ros.msgs.padding_cloud import BASE_CODE, padding_from_cloud, padding_to_cloud
from cbc_ros.ros.msgs.point_cloud import cloud_to_arrays, create_cloud
from cbc_ros.ros.msgs.rules import MessageError


def column():
    full = box_mesh((0.04, 0.04, 0.30), (4, 4, 30))
    return Scene(full, {1: Material(15e3, 0.45)}, full.node_sets["min2"],
                 cells_in_box(full, (0, 0, 0.24), (0.04, 0.04, 0.30)))


@pytest.fixture(scope="module")
def fitted():
    sc = column()
    est = make_estimator("oe_padding", sc.roi)
    truth = RoiSolver(sc.roi, exact_compliance_matrix(sc))
    top = np.flatnonzero(np.isclose(sc.roi.mesh.points[:, 2], 0.30))
    for node in top[[6, 12, 18]]:
        U = truth.solve(nodes=[int(node)], values=1e-3 * np.eye(3)[:, None, :])
        for u in U:
            est.update(u, [int(node)])
    comp = est.estimate()
    assert comp.meta["selected"] == "series"
    return sc, est, comp, padding_to_cloud(Header(frame_id="roi"), comp, est.basis.labels)


def fields(msg):
    return cloud_to_arrays(msg, {"thickness": "float", "group": "uint", "weight": "float", "entry": "uint"})


def test_round_trip_is_exact_on_another_roi_object(fitted):
    sc, est, comp, msg = fitted
    f = fields(msg)
    on_base = f["group"] == BASE_CODE
    assert on_base.sum() == 21 and np.array_equal(np.sort(f["entry"][on_base]), np.arange(21))
    other = column().roi                                   # the receiver's own ROI: the same mesh, rebuilt
    back = padding_from_cloud(msg, other, "roi").compliance(other)
    assert np.abs(back.coupled - comp.coupled).max() <= 1e-12 * np.abs(comp.coupled).max()
    assert np.allclose(back.meta["series_base_N_per_m"], comp.meta["series_base_N_per_m"], rtol=1e-15)


def test_a_cloud_without_a_base_is_the_plain_padding(fitted):
    sc, est, comp, msg = fitted
    f = fields(msg)
    keep = f["group"] != BASE_CODE
    plain = create_cloud(Header(frame_id="roi"), {k: v[keep] for k, v in f.items() if k != "entry"},
                         dtypes={"group": np.uint8})
    entries = padding_from_cloud(plain, sc.roi, "roi")
    assert entries.base is None
    assert "series_base_N_per_m" not in entries.compliance(sc.roi).meta


def _base_points(msg):
    return np.flatnonzero(fields(msg)["group"] == BASE_CODE)


@pytest.mark.parametrize("case, match", [
    ("entry_range", "entry' = 21"), ("entry_repeat", "each of its 21 entries once"), ("nan", "must be finite"),
    ("indefinite", "positive semi-definite"), ("thickness", "thickness 0"), ("no_entry_field", "needs the field 'entry'"),
    ("only_base", "no padding point")])
def test_a_malformed_base_is_refused_naming_it(fitted, case, match):
    sc, est, comp, msg = fitted
    f = fields(msg)
    base = _base_points(msg)
    if case == "entry_range":
        f["entry"][base[0]] = 21
    elif case == "entry_repeat":
        f["entry"][base[1]] = f["entry"][base[0]]
    elif case == "nan":
        f["weight"][base[3]] = np.nan
    elif case == "indefinite":
        f["weight"][base[f["entry"][base] == 0][0]] = -1e3     # K_b[0, 0] < 0
    elif case == "thickness":
        f["thickness"][base[2]] = 0.01
    if case == "no_entry_field":
        del f["entry"]
        cloud = create_cloud(Header(frame_id="roi"), f, dtypes={"group": np.uint8})
    else:
        if case == "only_base":
            f = {k: v[base] for k, v in f.items()}
        cloud = create_cloud(Header(frame_id="roi"), f, dtypes={"group": np.uint8, "entry": np.uint8})
    with pytest.raises(MessageError, match=match):
        padding_from_cloud(cloud, sc.roi, "roi")
