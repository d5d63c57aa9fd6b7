"""Reading mesh files: every file meshio rejects is a MeshError naming the file and the reason (no SystemExit,
nothing printed), and a node started on one, or on a misnamed or empty node set, exits 2 with the FATAL
line; facet labels and point data."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

import meshio
import numpy as np
import pytest

from cbc_ros.core.fem.mesh import MeshError
from cbc_ros.core.fem.mesh_io import facet_nodes, load_mesh, point_data_nodes, read_file

ROOT = Path(__file__).resolve().parents[2]
LIB = ROOT / "install" / "cbc_ros" / "lib" / "cbc_ros"
GMSH1 = "$NOD\n4\n1 0 0 0\n2 1 0 0\n3 0 1 0\n4 0 0 1\n$ENDNOD\n$ELM\n1\n1 4 1 1 4 1 2 3 4\n$ENDELM\n"
POLYDATA = ("# vtk DataFile Version 3.0\nsurface\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n0 0 0 1 0 0 0 1 0\n"
            "POLYGONS 1 4\n3 0 1 2\n")
BAD = {"gmsh1.msh": (GMSH1, "as either of ansys, gmsh"), "surface.vtk": (POLYDATA, "not POLYDATA"),
       "junk.vtu": ("garbage", "as vtu"), "empty.vtk": ("", "as vtk"),
       "mesh.unknownext": ("1 2 3", "Could not deduce file format")}


def _cut(path, n):
    data = (ROOT / "meshes" / "pelvis_roi.vtu").read_bytes()
    path.write_bytes(data[:n])


@pytest.mark.parametrize("name", sorted(BAD))
def test_files_meshio_rejects_are_mesh_errors_naming_file_and_reason(tmp_path, capsys, name):
    text, reason = BAD[name]
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(MeshError) as err:
        load_mesh(path)
    assert str(err.value).startswith(f"{path}: meshio cannot read it") and reason in str(err.value)
    out = capsys.readouterr()
    assert out.out == out.err == "", "meshio's own printing is captured into the error"


@pytest.mark.parametrize("name", ["gmsh1.msh", "gmsh1.txt"])
def test_a_gmsh_1_file_is_named_with_how_to_convert_it(tmp_path, name):
    """Issue 24, item 15: meshio's "Couldn't read file ... as either of ansys, gmsh" did not say the file is Gmsh 1
    nor what to do; the command the message gives turns it into a file that loads."""
    import shlex
    import shutil
    path = tmp_path / name
    path.write_text(GMSH1)
    with pytest.raises(MeshError) as err:
        read_file(path)
    text = str(err.value)
    assert text.startswith(f"{path}: meshio cannot read it: a Gmsh 1 file ($NOD / $ELM sections, no $MeshFormat)")
    command = text.split("convert it with `")[1].split("`")[0]
    assert command == f"gmsh {path} -save -format msh22 -o {tmp_path / 'gmsh1.msh22.msh'}"
    if shutil.which("gmsh") is None:
        pytest.skip("no gmsh executable to try the conversion")
    subprocess.run(shlex.split(command), capture_output=True, timeout=60, check=True)
    mesh = load_mesh(tmp_path / "gmsh1.msh22.msh")
    assert mesh.cells.shape == (1, 4) and mesh.n_nodes == 4


@pytest.mark.parametrize("n", [200, 3000])
def test_truncated_files_are_mesh_errors(tmp_path, n):
    path = tmp_path / "cut.vtu"
    _cut(path, n)
    with pytest.raises(MeshError, match=f"{path}: meshio cannot read it"):
        read_file(path)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(MeshError, match=f"{tmp_path / 'no.vtu'}: no such file"):
        load_mesh(tmp_path / "no.vtu")
    with pytest.raises(MeshError, match=f"{tmp_path}: not a regular file"):
        load_mesh(tmp_path)


def test_refused_cell_types_name_the_file(tmp_path):
    path = tmp_path / "hex.vtu"
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    meshio.write(path, meshio.Mesh(pts, [("hexahedron", np.arange(8)[None])]))
    with pytest.raises(MeshError, match=rf"{path}: unsupported cell types \['hexahedron'\]; need first-order"):
        load_mesh(path)


def _two_tets_with_facets(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float)
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    m = meshio.Mesh(pts, [("tetra", tets), ("triangle", np.array([[0, 1, 2], [1, 2, 4]]))],
                    point_data={"region": np.array([0, 2, 2, 5, 5], np.int32)},
                    cell_data={"gmsh:physical": [np.array([1, 1]), np.array([7, 8])]})
    path = tmp_path / "facets.vtu"
    meshio.write(path, m)
    return read_file(path)


def test_facet_labels_and_point_data_select_nodes(tmp_path):
    m = _two_tets_with_facets(tmp_path)
    assert facet_nodes(m, "gmsh:physical", [7], "tetra").tolist() == [0, 1, 2]
    assert facet_nodes(m, "gmsh:physical", [7, 8], "tetra").tolist() == [0, 1, 2, 4]
    assert facet_nodes(m, "gmsh:physical", [9], "tetra").size == 0
    assert point_data_nodes(m, "region", [5]).tolist() == [3, 4]
    with pytest.raises(ValueError, match="no point data 'regoin' in the mesh file"):
        point_data_nodes(m, "regoin", [1])
    with pytest.raises(ValueError, match="no facet cells with cell data 'bc'"):
        facet_nodes(m, "bc", [1], "tetra")


LIB_MISSING = not (LIB / "compliance_estimator").exists()


@pytest.mark.skipif(LIB_MISSING, reason="no colcon install space: run `make setup`")
@pytest.mark.parametrize("name", ["gmsh1.msh", "surface.vtk"])
def test_a_node_on_a_file_meshio_rejects_exits_2_with_the_fatal_line(tmp_path, name):
    path = tmp_path / name
    path.write_text(BAD[name][0])
    run = subprocess.run([str(LIB / "compliance_estimator"), "--ros-args", "-p", f"scene.mesh_file:={path}",
                          "-p", "persist:=false"], capture_output=True, text=True, timeout=60, env=os.environ)
    lines = [line for line in run.stderr.splitlines() if "cannot start" in line]
    assert run.returncode == 2 and len(lines) == 1 and "Traceback" not in run.stderr, run.stderr
    assert "[FATAL]" in lines[0] and f"MeshError: {path}: meshio cannot read it" in lines[0], lines[0]
    assert "Couldn't read file" not in run.stdout


@pytest.mark.skipif(LIB_MISSING, reason="no colcon install space: run `make setup`")
@pytest.mark.parametrize("name, override, words", [
    ("deformation_server", "scene.interface_sets:=[intrface]", "interface_sets ['intrface'] are not node sets"),
    ("compliance_estimator", "scene.node_sets:=['cut: box 9 9 9 10 10 10']", "['cut'] select no nodes"),
    ("phantom_scanner", "scene.roi_only:=true", "scene.roi_only is true"),
])
def test_a_misnamed_or_empty_set_stops_start_up_naming_it(name, override, words):
    params = ROOT / "config" / "phantom3d_roi.yaml"
    run = subprocess.run([str(LIB / name), "--ros-args", "--params-file", str(params), "-p", override,
                          "-p", "persist:=false"], capture_output=True, text=True, timeout=60, env=os.environ)
    lines = [line for line in run.stderr.splitlines() if "cannot start" in line]
    assert run.returncode == 2 and len(lines) == 1 and "Traceback" not in run.stderr, run.stderr
    assert "[FATAL]" in lines[0] and words in lines[0], lines[0]
