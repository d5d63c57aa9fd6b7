"""``python -m cbc_ros.roi cut`` (issue 24, item 14): an ROI file and its parameter file cut out of a full mesh by
the mesh's topology; reloaded with ``scene.roi_only`` it is the ROI the full configuration builds, interface
included, also on a jagged cut where geometric selectors miss interface nodes."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import meshio
import numpy as np
import pytest

from cbc_ros.core.fem.mesh import box_mesh
from cbc_ros.core.scene.config import roi_from_config, scene_from_config
from cbc_ros.ros.runtime.params import read_params_file, scene_config

ROOT = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
BOX = [0.01, 0.01, 0.02, 0.03, 0.03, 0.04]                        # lo, hi in m (the file is in mm)


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    """A 40 mm cube in mm, perturbed (a jagged ROI boundary), two materials, node set ``bottom`` in point data."""
    mesh = box_mesh([40.0] * 3, [4] * 3, perturb=0.2, seed=3)
    labels = np.where(mesh.points[mesh.cells].mean(axis=1)[:, 2] > 20.0, 2, 1).astype(np.int32)
    bottom = np.zeros(mesh.n_nodes, np.uint8)
    bottom[mesh.node_sets["min2"]] = 1
    path = tmp_path_factory.mktemp("cut") / "full.vtu"
    meshio.write(path, meshio.Mesh(mesh.points, [("tetra", mesh.cells)], point_data={"bottom": bottom},
                                   cell_data={"material": [labels], "roi": [(labels == 2).astype(np.int32)]}))
    return path


FULL = {"mesh_scale": 1e-3, "label_field": "material", "material_labels": [1, 2], "youngs_modulus": [1e4, 2e4],
        "poisson_ratio": [0.49, 0.45], "fixed_sets": ["bottom"]}


def cut(full, tmp_path, *select):
    out = tmp_path / "roi.vtu"
    run = subprocess.run([sys.executable, "-m", "cbc_ros.roi", "cut", str(full), *select, "--scale", "1e-3",
                          "--label-field", "material", "--fixed", "bottom", "--material", "1", "1e4", "0.49",
                          "--material", "2", "2e4", "0.45", "--out", str(out)],
                         capture_output=True, text=True, timeout=120, cwd=ROOT, env=ENV)
    assert run.returncode == 0, run.stderr
    return out, roi_from_config(scene_config(read_params_file(out.with_suffix(".yaml"))), need_interface=True), run


def same_roi(a, b):
    for x, y in [(a.mesh.points, b.mesh.points), (a.mesh.cells, b.mesh.cells), (a.mesh.labels, b.mesh.labels),
                 (a.interface, b.interface), (a.fixed, b.fixed)]:
        np.testing.assert_array_equal(x, y)
    for k in np.unique(a.mesh.labels).tolist():                       # the ROI's labels (the full config has more)
        assert (a.materials[k].E, a.materials[k].nu) == (b.materials[k].E, b.materials[k].nu)


def test_a_box_cut_reloads_as_the_full_configurations_roi(full, tmp_path):
    out, roi, run = cut(full, tmp_path, "--box", *map(str, BOX))
    scene = scene_from_config(dict(FULL, mesh_file=str(full), roi_box=BOX))
    same_roi(roi, scene.roi)
    assert f"{scene.roi.interface.size} interface" in run.stdout
    data = meshio.read(out)
    assert data.point_data["interface"].sum() == scene.roi.interface.size
    x = roi.mesh.points[roi.interface]                                  # jagged: off the box's faces, found anyway
    on_faces = (np.abs(x - np.asarray(BOX[:3])) < 1e-9).any(axis=1) | (np.abs(x - np.asarray(BOX[3:])) < 1e-9).any(1)
    assert (~on_faces).sum() > 0


def test_a_label_cut_holds_the_roi_on_the_bone_it_touches(full, tmp_path):
    """Cells of label 2 (the upper half): its interface is its bottom face, shared with label 1's cells."""
    _, roi, _ = cut(full, tmp_path, "--labels", "2")
    scene = scene_from_config(dict(FULL, mesh_file=str(full), roi_field="roi"))
    same_roi(roi, scene.roi)


def test_half_spaces_intersect_and_a_cut_without_outside_cells_is_refused(full, tmp_path):
    planes = ["--halfspace", "1", "0", "0", "0.01", "--halfspace", "-1", "0", "0", "-0.03", "--halfspace", "0", "1",
              "0", "0.01", "--halfspace", "0", "-1", "0", "-0.03", "--halfspace", "0", "0", "1", "0.02"]
    _, roi, _ = cut(full, tmp_path, *planes)
    scene = scene_from_config(dict(FULL, mesh_file=str(full), roi_box=BOX))
    same_roi(roi, scene.roi)
    run = subprocess.run([sys.executable, "-m", "cbc_ros.roi", "cut", str(full), "--box", "-1", "-1", "-1", "99",
                          "99", "99", "--out", str(tmp_path / "all.vtu")], capture_output=True, text=True,
                         timeout=120, cwd=ROOT, env=ENV)
    assert run.returncode == 2 and "no interface" in run.stderr and "Traceback" not in run.stderr
