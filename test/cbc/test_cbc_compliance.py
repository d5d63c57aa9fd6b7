"""The Compliance container: its matrix, PSD projection and the JSON file format (exact round trip,
corrupt files rejected with the offending field named)."""
import json

import numpy as np
import pytest

from cbc_ros.core.cbc.compliance import Compliance, blocks_from_matrix, project_psd


def sample(d=3, n=4, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((n, d, d))
    blocks = a @ np.swapaxes(a, 1, 2) * 1e3
    return Compliance(np.array([7, 2, 9, 4])[:n], blocks, "block", {"n_observations": 5, "note": "x"})


def test_matrix_places_each_block_on_its_node_dofs():
    c = sample()
    n_nodes = 12
    C = c.matrix(n_nodes).toarray()
    ref = np.zeros((n_nodes * 3, n_nodes * 3))
    for node, blk in zip(c.nodes, c.blocks):
        ref[node * 3:node * 3 + 3, node * 3:node * 3 + 3] = blk
    assert np.array_equal(C, ref)
    assert np.array_equal(blocks_from_matrix(C, c.nodes, 3), c.blocks)
    assert c.min_eigenvalue() == pytest.approx(np.linalg.eigvalsh(ref[np.ix_(*[np.flatnonzero(ref.any(1))] * 2)]).min())


def test_project_psd_is_the_nearest_psd_block():
    rng = np.random.default_rng(1)
    a = rng.standard_normal((50, 3, 3))
    a = a + np.swapaxes(a, 1, 2)
    p = project_psd(a)
    assert np.linalg.eigvalsh(p).min() >= -1e-12 * np.abs(a).max()
    assert np.allclose(project_psd(p), p, rtol=0, atol=1e-12 * np.abs(a).max())    # idempotent
    # no PSD block is closer: compare against random PSD candidates
    for _ in range(20):
        b = rng.standard_normal((50, 3, 3))
        cand = p + 0.1 * b @ np.swapaxes(b, 1, 2) - 0.05 * np.eye(3)
        cand = project_psd(cand)
        assert np.all(np.linalg.norm(a - p, axis=(1, 2)) <= np.linalg.norm(a - cand, axis=(1, 2)) + 1e-12)


def test_save_load_round_trips_exactly(tmp_path):
    c = sample()
    path = tmp_path / "c.json"
    c.save(path)
    back = Compliance.load(path)
    assert np.array_equal(back.nodes, c.nodes) and np.array_equal(back.blocks, c.blocks)
    assert back.model == c.model and back.meta == c.meta
    assert json.loads(path.read_text())["format"] == "cbc_ros.compliance"
    assert not (tmp_path / "c.json.tmp").exists()


@pytest.mark.parametrize("field, corrupt", [
    ("format", lambda d: d.update(format="something.else")),
    ("version", lambda d: d.update(version=2)),
    ("blocks", lambda d: d.update(blocks=np.zeros((4, 3, 2)).tolist())),          # not square
    ("blocks", lambda d: d.update(blocks=np.zeros((3, 3, 3)).tolist())),          # one block short
    ("blocks", lambda d: d.update(dim=2)),                                         # 3x3 blocks in a 2D file
    ("blocks", lambda d: d.update(blocks=np.zeros(36).tolist())),                  # flat list
    ("nodes", lambda d: d.update(nodes=[1.5, 2, 3, 4])),
    ("nodes", lambda d: d.pop("nodes")),
    ("dim", lambda d: d.update(dim=4)),
    ("model", lambda d: d.update(model="full")),
    ("not finite", lambda d: d["blocks"][1][0].__setitem__(0, float("nan"))),
])
def test_corrupt_file_raises_value_error_naming_the_field(tmp_path, field, corrupt):
    data = sample().to_dict()
    corrupt(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=field):
        Compliance.load(path)


def test_constructor_rejects_wrong_shapes_and_non_finite_blocks():
    with pytest.raises(ValueError, match="blocks"):
        Compliance(np.arange(3), np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="node 5"):
        Compliance(np.array([4, 5]), np.stack([np.eye(2), np.full((2, 2), np.inf)]))
