"""The shipped meshes (meshes/pelvis.vtu, pelvis_fine.vtu, phantom2d.vtu, slender.vtu, stalk.vtu) against their
documentation.

Only meshio and numpy (plus the package's own loader).  Every figure below is a documented target
from meshes/README.md or the paper, with a tolerance; none is copied from a generator run.  The last
test regenerates every file with the mesh scripts (needs gmsh) and compares the bytes.
"""
import subprocess
import sys
from pathlib import Path

import meshio
import numpy as np
import pytest

MESHES = Path(__file__).resolve().parents[1] / "meshes"
PELVIS_EXTENT = np.array([131.0, 185.0, 137.0])
PELVIS_ROI = (np.array([41.5, 65.0, 0.0]), np.array([89.5, 106.0, 76.0]))
PROSTATE = (np.array([65.5, 85.0, 55.0]), np.array([19.5, 15.0, 15.0]))
NEEDLE = (np.array([65.5, 85.0, 0.0]), np.array([65.5, 85.0, 60.0]))
PHANTOM_EXTENT = np.array([140.0, 160.0])
PHANTOM_ROI = (np.array([40.0, 80.0]), np.array([100.0, 160.0]))
TOL = 1e-6   # mm; box-face coordinates are exact in the files
# Slender bodies (issue 20): name -> parts (lo, hi, material label, documented element size), the ROI first.
BODIES = {"slender": [((0.0, 0.0, 240.0), (40.0, 40.0, 300.0), 1, 8.0), ((0.0, 0.0, 0.0), (40.0, 40.0, 240.0), 1, 8.0)],
          "stalk": [((0.0, 0.0, 100.0), (60.0, 60.0, 160.0), 1, 10.0), ((20.0, 20.0, 0.0), (40.0, 40.0, 100.0), 2, 5.0)]}


PELVES = ("pelvis", "pelvis_fine")


@pytest.fixture(scope="module")
def pelvis():
    return meshio.read(MESHES / "pelvis.vtu")


@pytest.fixture(scope="module")
def pelvis_fine():
    return meshio.read(MESHES / "pelvis_fine.vtu")


@pytest.fixture(scope="module")
def phantom():
    return meshio.read(MESHES / "phantom2d.vtu")


@pytest.fixture(scope="module")
def slender():
    return meshio.read(MESHES / "slender.vtu")


@pytest.fixture(scope="module")
def stalk():
    return meshio.read(MESHES / "stalk.vtu")


def _cells(m, kind):
    assert [b.type for b in m.cells] == [kind], "only one block of first-order simplices"
    return m.cells[0].data.astype(np.int64)


def _volumes(points, cells):
    d = cells.shape[1] - 1
    x = points[cells][:, :, :d]
    return np.linalg.det(x[:, 1:] - x[:, :1]) / (2.0 if d == 2 else 6.0)


def _boundary_facets(cells):
    faces = np.concatenate([np.delete(cells, j, axis=1) for j in range(cells.shape[1])])
    _, inv, cnt = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
    return faces[cnt[inv.ravel()] == 1]


def _n_pieces(n_nodes, cells):
    label = np.arange(n_nodes)
    while True:
        new = label.copy()
        np.minimum.at(new, cells, label[cells].min(axis=1, keepdims=True))
        if np.array_equal(new, label):
            return len(np.unique(label[np.unique(cells)]))
        label = new


def _in_box(points, box, strict=False):
    lo, hi = box
    if strict:
        return ((points > lo + TOL) & (points < hi - TOL)).all(axis=1)
    return ((points >= lo - TOL) & (points <= hi + TOL)).all(axis=1)


@pytest.mark.parametrize("name, kind, cell_keys, point_keys", [
    ("pelvis", "tetra", {"material", "roi"}, {"bone", "skin"}),
    ("pelvis_fine", "tetra", {"material", "roi"}, {"bone", "skin"}),
    ("phantom", "triangle", {"material", "roi"}, {"bottom", "top"}),
    ("slender", "tetra", {"material", "roi"}, {"bottom", "top"}),
    ("stalk", "tetra", {"material", "roi"}, {"bottom", "top"}),
])
def test_documented_arrays(request, name, kind, cell_keys, point_keys):
    m = request.getfixturevalue(name)
    cells = _cells(m, kind)
    assert cell_keys <= set(m.cell_data) and point_keys <= set(m.point_data)
    for key in cell_keys:
        assert m.cell_data[key][0].dtype == np.int32 and len(m.cell_data[key][0]) == len(cells)
    for key in point_keys:
        assert m.point_data[key].dtype == np.uint8 and set(np.unique(m.point_data[key])) == {0, 1}
    assert set(np.unique(m.cell_data["roi"][0])) == {0, 1}
    assert np.array_equal(np.unique(cells), np.arange(len(m.points))), "every node used"
    assert _n_pieces(len(m.points), cells) == 1, "one connected piece"


@pytest.mark.parametrize("name, kind", [("pelvis", "tetra"), ("pelvis_fine", "tetra"), ("phantom", "triangle")])
def test_positive_volumes_fill_the_domain(request, name, kind):
    m = request.getfixturevalue(name)
    vol = _volumes(m.points, _cells(m, kind))
    extent = PELVIS_EXTENT if kind == "tetra" else PHANTOM_EXTENT
    assert vol.min() > 1e-3 * vol.mean(), "no inverted or degenerate cell"
    xy = m.points[:, :len(extent)]
    assert np.allclose(xy.min(axis=0), 0.0) and np.allclose(xy.max(axis=0), extent)
    if kind == "triangle":
        assert np.all(m.points[:, 2] == 0.0)
        assert vol.sum() == pytest.approx(np.prod(extent), rel=1e-9)
    else:   # box minus the bone cavity: bone is a few per cent of the volume
        assert 0.85 * np.prod(extent) < vol.sum() < np.prod(extent)


def test_counts_near_paper(pelvis, phantom):
    cells, roi = _cells(pelvis, "tetra"), pelvis.cell_data["roi"][0] == 1
    for value, paper in ((len(pelvis.points), 3499), (len(cells), 16239),
                         (len(np.unique(cells[roi])), 345), (roi.sum(), 1197)):
        assert abs(value / paper - 1) < 0.25
    tri, roi2 = _cells(phantom, "triangle"), phantom.cell_data["roi"][0] == 1
    assert abs(len(phantom.points) / 479 - 1) < 0.05
    assert abs(len(np.unique(tri[roi2])) / 111 - 1) < 0.05


@pytest.mark.parametrize("name, kind, box", [("pelvis", "tetra", PELVIS_ROI), ("pelvis_fine", "tetra", PELVIS_ROI),
                                             ("phantom", "triangle", PHANTOM_ROI)])
def test_roi_is_conforming_box(request, name, kind, box):
    m = request.getfixturevalue(name)
    cells, roi = _cells(m, kind), m.cell_data["roi"][0] == 1
    pts = m.points[:, :len(box[0])]
    assert _in_box(pts, box)[cells].all(axis=1).tolist() == roi.tolist(), "ROI = cells inside the box"
    assert not _in_box(pts, box, strict=True)[cells[~roi]].any(), "no outside cell reaches into the box"
    roi_vol = _volumes(m.points, cells[roi]).sum()
    if kind == "triangle":
        assert roi_vol == pytest.approx(np.prod(box[1] - box[0]), rel=1e-9)
    else:   # the pubic arch cuts a corner of the box: the ROI touches bone but is mostly tissue
        assert 0.95 * np.prod(box[1] - box[0]) < roi_vol < np.prod(box[1] - box[0])


@pytest.mark.parametrize("name", PELVES)
def test_prostate_conforms_inside_roi(request, name):
    pelvis = request.getfixturevalue(name)
    cells, mat = _cells(pelvis, "tetra"), pelvis.cell_data["material"][0]
    roi = pelvis.cell_data["roi"][0] == 1
    assert set(np.unique(mat)) == {1, 2, 3}
    level = np.linalg.norm((pelvis.points - PROSTATE[0]) / PROSTATE[1], axis=1)
    prostate = mat == 2
    assert roi[prostate].all()
    assert (level[cells[prostate]] <= 1 + 1e-6).all(), "prostate cells inside the ellipsoid"
    assert (level[cells[~prostate]] >= 1 - 1e-6).all(), "other cells outside it"
    exact = 4 / 3 * np.pi * PROSTATE[1].prod()
    assert 0.75 * exact < _volumes(pelvis.points, cells[prostate]).sum() <= exact


@pytest.mark.parametrize("name", PELVES)
def test_anatomical_order(request, name):
    pelvis = request.getfixturevalue(name)
    p, cells, mat = pelvis.points, _cells(pelvis, "tetra"), pelvis.cell_data["material"][0]
    prostate, bladder = np.unique(cells[mat == 2]), np.unique(cells[mat == 3])
    assert p[prostate, 2].mean() < p[bladder, 2].mean()
    assert p[prostate, 2].max() < p[bladder, 2].min(), "prostate wholly inferior to the bladder"
    assert not (pelvis.cell_data["roi"][0][mat == 3]).any(), "bladder outside the ROI"
    bone = p[pelvis.point_data["bone"] == 1]
    zlo, zhi = p[prostate, 2].min(), p[prostate, 2].max()
    ylo, yhi = p[prostate, 1].min(), p[prostate, 1].max()
    midline = bone[(np.abs(bone[:, 0] - PELVIS_EXTENT[0] / 2) < 10) & (bone[:, 2] > zlo) & (bone[:, 2] < zhi)]
    assert (midline[:, 1] > yhi).any(), "pubic symphysis anterior to the prostate"
    assert not ((midline[:, 1] >= ylo) & (midline[:, 1] <= yhi)).any()


@pytest.mark.parametrize("name", PELVES)
def test_skin_is_the_inferior_face(request, name):
    pelvis = request.getfixturevalue(name)
    p, cells, skin = pelvis.points, _cells(pelvis, "tetra"), pelvis.point_data["skin"] == 1
    assert np.array_equal(skin, p[:, 2] == 0.0)
    faces = _boundary_facets(cells)
    on_skin = skin[faces].all(axis=1)
    area = 0.5 * np.linalg.norm(np.cross(p[faces[on_skin, 1]] - p[faces[on_skin, 0]],
                                         p[faces[on_skin, 2]] - p[faces[on_skin, 0]]), axis=1).sum()
    assert area == pytest.approx(PELVIS_EXTENT[0] * PELVIS_EXTENT[1], rel=1e-9)


@pytest.mark.parametrize("name", PELVES)
def test_bone_is_the_cavity_surface_and_holds(request, name):
    pelvis = request.getfixturevalue(name)
    p, cells = pelvis.points, _cells(pelvis, "tetra")
    boundary = np.unique(_boundary_facets(cells))
    on_box = ((p[boundary] == 0.0) | (p[boundary] == PELVIS_EXTENT)).any(axis=1)
    expected = np.zeros(len(p), bool)
    expected[boundary[~on_box]] = True
    bone = pelvis.point_data["bone"] == 1
    assert np.array_equal(bone, expected), "bone = every boundary node off the outer box"
    spread = lambda q: np.linalg.matrix_rank(q[1:] - q[0], tol=1.0)  # noqa: E731
    assert spread(p[bone]) == 3, "fixed bone nodes hold the full model"
    roi_nodes = np.unique(cells[pelvis.cell_data["roi"][0] == 1])
    assert spread(p[roi_nodes[bone[roi_nodes]]]) >= 2, "ROI touches bone (baseline 'only bone')"


@pytest.mark.parametrize("name", PELVES)
def test_needle_path_runs_through_tissue_into_prostate(request, name):
    pelvis = request.getfixturevalue(name)
    p, cells, mat = pelvis.points, _cells(pelvis, "tetra"), pelvis.cell_data["material"][0]
    samples = NEEDLE[0] + np.linspace(0.0, 1.0, 61)[:, None] * (NEEDLE[1] - NEEDLE[0])
    x0 = p[cells[:, 0]]
    lam = np.einsum("mij,msj->msi", np.linalg.inv(np.swapaxes(p[cells[:, 1:]] - x0[:, None], 1, 2)),
                    samples[None] - x0[:, None])
    bary = np.concatenate([1 - lam.sum(axis=2, keepdims=True), lam], axis=2)
    inside = (bary >= -1e-9).all(axis=2)                                  # (cells, samples)
    assert inside.any(axis=0).all(), "every point of the needle path lies in tissue, none in bone"
    assert (pelvis.cell_data["roi"][0][inside.any(axis=1)] == 1).all(), "needle stays in the ROI"
    assert (mat[inside[:, -1]] == 2).all(), "tip in the prostate"


def test_fine_pelvis_is_the_same_anatomy_at_about_three_times_the_nodes(pelvis, pelvis_fine):
    ratio = len(pelvis_fine.points) / len(pelvis.points)
    assert 2.5 < ratio < 3.5, f"{ratio:.2f}x the nodes"
    assert set(pelvis_fine.cell_data) == set(pelvis.cell_data) and set(pelvis_fine.point_data) == set(pelvis.point_data)
    for key in pelvis.cell_data:
        assert set(np.unique(pelvis_fine.cell_data[key][0])) == set(np.unique(pelvis.cell_data[key][0]))
    for key in pelvis.point_data:
        coarse, fine = pelvis.point_data[key] == 1, pelvis_fine.point_data[key] == 1
        assert 2.0 < fine.sum() / coarse.sum() < 3.5, key                 # a surface set: ~ ratio^(2/3)
    roi = lambda m: np.unique(_cells(m, "tetra")[m.cell_data["roi"][0] == 1])  # noqa: E731
    assert len(roi(pelvis_fine)) > 2 * len(roi(pelvis))
    bone_in_roi = pelvis_fine.point_data["bone"][roi(pelvis_fine)] == 1
    assert 0 < bone_in_roi.sum() < 0.1 * len(roi(pelvis_fine)), "the ROI touches the pubic arch, as the coarse one"


def test_phantom_node_sets(phantom):
    p = phantom.points
    assert np.array_equal(phantom.point_data["bottom"] == 1, p[:, 1] == 0.0)
    assert np.array_equal(phantom.point_data["top"] == 1, p[:, 1] == PHANTOM_EXTENT[1])
    assert (phantom.cell_data["material"][0] == 1).all()


def _box(lo, hi):
    return np.asarray(lo), np.asarray(hi)


@pytest.mark.parametrize("name", sorted(BODIES))
def test_body_parts_are_conforming_boxes_with_their_labels(request, name):
    m = request.getfixturevalue(name)
    cells, mat, roi = _cells(m, "tetra"), m.cell_data["material"][0], m.cell_data["roi"][0] == 1
    vol = _volumes(m.points, cells)
    assert vol.min() > 1e-3 * vol.mean(), "no inverted or degenerate cell"
    centroids = m.points[cells].mean(axis=1)
    owned = np.zeros(len(cells), int)
    for k, (lo, hi, label, _) in enumerate(BODIES[name]):
        box = _box(lo, hi)
        own = _in_box(centroids, box)
        owned += own
        assert _in_box(m.points, box)[cells[own]].all(), "the part's cells lie in its box"
        assert (mat[own] == label).all()
        assert vol[own].sum() == pytest.approx(np.prod(box[1] - box[0]), rel=1e-9), "the part is filled"
        if k == 0:                                                        # the ROI
            assert np.array_equal(own, roi), "ROI = the cells of the ROI box"
            assert _in_box(m.points, box)[cells].all(axis=1).tolist() == roi.tolist()
            assert not _in_box(m.points, box, strict=True)[cells[~roi]].any()
    assert (owned == 1).all(), "every cell in exactly one part"
    hi = np.max([p[1] for p in BODIES[name]], axis=0)
    assert np.allclose(m.points.min(axis=0), 0.0) and np.allclose(m.points.max(axis=0), hi)


@pytest.mark.parametrize("name", sorted(BODIES))
def test_body_node_sets_are_the_foot_and_the_top(request, name):
    m = request.getfixturevalue(name)
    p, cells = m.points, _cells(m, "tetra")
    height = p[:, 2].max()
    assert np.array_equal(m.point_data["bottom"] == 1, p[:, 2] == 0.0)
    assert np.array_equal(m.point_data["top"] == 1, p[:, 2] == height)
    faces = _boundary_facets(cells)
    for key, (lo, hi) in (("bottom", BODIES[name][-1][:2]), ("top", BODIES[name][0][:2])):
        on = (m.point_data[key] == 1)[faces].all(axis=1)
        area = 0.5 * np.linalg.norm(np.cross(p[faces[on, 1]] - p[faces[on, 0]], p[faces[on, 2]] - p[faces[on, 0]]),
                                    axis=1).sum()
        assert area == pytest.approx((hi[0] - lo[0]) * (hi[1] - lo[1]), rel=1e-9), key


@pytest.mark.parametrize("name", sorted(BODIES))
def test_body_sizes_stay_small(request, name):
    """About the documented element size per part; a few hundred ROI nodes; at most a few thousand in all."""
    m = request.getfixturevalue(name)
    cells = _cells(m, "tetra")
    centroids = m.points[cells].mean(axis=1)
    edges = np.linalg.norm(m.points[cells[:, [0, 0, 0, 1, 1, 2]]] - m.points[cells[:, [1, 2, 3, 2, 3, 3]]], axis=2)
    for lo, hi, _, size in BODIES[name]:
        median = np.median(edges[_in_box(centroids, _box(lo, hi))])     # gmsh's edges run ~5-20 % long
        assert 0.8 * size < median < 1.4 * size, (lo, hi, median)
    roi_nodes = np.unique(cells[m.cell_data["roi"][0] == 1])
    assert 200 <= len(roi_nodes) <= 600 and len(m.points) <= 4000


def test_core_loader_reads_both():
    from cbc_ros.core.fem.mesh_io import load_mesh

    pelvis = load_mesh(MESHES / "pelvis.vtu", scale=1e-3)
    assert pelvis.dim == 3 and set(pelvis.labels.tolist()) == {1, 2, 3}
    assert {"bone", "skin"} <= set(pelvis.node_sets)
    assert np.allclose(pelvis.points.max(axis=0), PELVIS_EXTENT * 1e-3)
    phantom = load_mesh(MESHES / "phantom2d.vtu", scale=1e-3)
    assert phantom.dim == 2 and {"bottom", "top"} <= set(phantom.node_sets)


def test_mesh_scripts_regenerate_every_shipped_file_byte_for_byte(tmp_path):
    pytest.importorskip("gmsh")
    script = MESHES.parent / "scripts" / "make_meshes.py"
    subprocess.run([sys.executable, str(script), "--out", str(tmp_path)], check=True, capture_output=True, timeout=400)
    written = sorted(p.name for p in tmp_path.iterdir())
    shipped = sorted(p.name for p in MESHES.glob("*.vtu"))
    assert written == shipped
    for name in written:
        assert (tmp_path / name).read_bytes() == (MESHES / name).read_bytes(), name
