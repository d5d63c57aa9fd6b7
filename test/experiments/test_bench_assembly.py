"""The benchmark dispatcher and the assembly benchmark run and report consistent sizes (no timing checks)."""
import re

from cbc_ros.bench import __main__ as bench
from cbc_ros.bench.assembly_speed import build_mesh, run


def test_dispatcher_lists_and_rejects(capsys):
    assert bench.main(["--help"]) == 0
    assert "assembly" in capsys.readouterr().out
    assert bench.main(["no-such-bench"]) == 2
    assert "unknown benchmark 'no-such-bench'" in capsys.readouterr().err
    assert bench.main([]) == 2


def test_assembly_benchmark_reports_mesh_sizes(capsys):
    assert bench.main(["assembly", "--cells", "48", "--repeat", "1"]) == 0
    out = capsys.readouterr().out
    # 48 cells = 6 * 2^3: a 2 x 2 x 2 box with 27 nodes and 81 DOFs.
    assert re.search(r"48 tetrahedra, 27 nodes, 81 DOFs", out)
    for stage in ("element matrices", "sparse summation", "stiffness() total"):
        assert re.search(rf"^{re.escape(stage)}\s+\d+\.\d+\s+\d+\.\d+\s+1\s", out, re.M), stage
    res = run(cells=48, repeat=2)
    mesh = build_mesh(48)
    assert res["dofs"] == mesh.n_dofs and len(res["element matrices"]) == 2
    # nnz = 9 per pair of nodes sharing an element (including each node with itself).
    pairs = {(a, b) for c in mesh.cells.tolist() for a in c for b in c}
    assert res["nnz"] == 9 * len(pairs)
