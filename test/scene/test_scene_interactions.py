"""cbc_ros.core.scene.interactions (no ROS): palpation directions, SNR noise and the needle load, checked
against their definitions (NOTES items 6 and 8, paper III-D) and the physics of the scaling."""
from __future__ import annotations

import numpy as np
import pytest

from cbc_ros.core.fem.assembly import stiffness
from cbc_ros.core.fem.materials import Material
from cbc_ros.core.fem.mesh import box_mesh
from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
from cbc_ros.core.scene.interactions import (NEEDLE_TIP_DISPLACEMENT, NOISE_MODES, add_noise, needle_load,
                                             palpation_directions, point_weights, segment_distance)
from cbc_ros.core.scene import interactions


def test_palpation_directions_follow_the_notes():
    d2 = palpation_directions(2, [7])
    assert np.allclose(np.linalg.norm(d2, axis=1), 1.0)
    assert np.allclose(np.arctan2(d2[:, 1], d2[:, 0]) % (2 * np.pi), np.pi * np.arange(1, 8) / 7)
    d3 = palpation_directions(3, [2, 3])
    assert d3.shape == (6, 3) and np.allclose(np.linalg.norm(d3, axis=1), 1.0)
    t, p = np.pi * 1 / 2, np.pi * 2 / 3                              # i = 1, j = 2 -> row (i-1)*n + (j-1)
    np.testing.assert_allclose(d3[1], [np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])
    assert np.allclose(np.arccos(palpation_directions(3, [3, 3])[:, 2]), np.repeat(np.pi * np.arange(1, 4) / 3, 3))
    with pytest.raises(ValueError, match=r"\[m, n\]"):
        palpation_directions(3, [3])
    with pytest.raises(ValueError, match="positive counts"):
        palpation_directions(2, [0])


@pytest.mark.parametrize("grid, count", [([2, 2], 3), ([3, 4], 9), ([1, 1], 1), ([2, 3], 4)])
def test_distinct_palpation_directions_drop_the_repeated_pole(grid, count):
    """Issue 24, item 17: the paper's 3D grid repeats -z n times (t = pi) and the scanner scanned it n times
    while its log counted them all; the scanner's list keeps each direction once, in the grid's order."""
    full = palpation_directions(3, grid)
    kept = interactions.distinct_directions(3, grid)
    assert len(kept) == count and len(full) == grid[0] * grid[1]
    gaps = np.linalg.norm(kept[:, None] - kept[None], axis=2) + np.eye(len(kept))
    assert gaps.min() > 1e-6
    first = [int(np.flatnonzero(np.linalg.norm(full - k, axis=1) < 1e-9)[0]) for k in kept]
    assert first == sorted(first)
    np.testing.assert_array_equal(kept, full[first])
    np.testing.assert_array_equal(interactions.distinct_directions(2, [7]), palpation_directions(2, [7]))



@pytest.mark.parametrize("up", [(0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (0.3, -0.2, 0.9)])
def test_scan_protocols_are_distinct_unit_directions_and_both_joins_grid_and_ring(up):
    from cbc_ros.core.scene.interactions import distinct_directions, ring_directions, scan_directions
    up = np.asarray(up) / np.linalg.norm(up)
    grid, ring = distinct_directions(3, [3, 3]), ring_directions(up, 3)
    assert np.array_equal(scan_directions("grid", 3, [3, 3], up), grid)
    assert np.array_equal(scan_directions("ring", 3, [3, 3], up), ring)
    both = scan_directions("both", 3, [3, 3], up)
    assert np.array_equal(both[:len(grid)], grid)                       # the grid's first, in its order
    gaps = np.linalg.norm(both[:, None] - both[None], axis=2) + np.eye(len(both))
    assert gaps.min() > 1e-9 and np.allclose(np.linalg.norm(both, axis=1), 1.0)
    in_both = [np.linalg.norm(both - r, axis=1).min() < 1e-9 for r in ring]
    assert all(in_both)                                                  # every ring direction, once
    shared = sum(np.linalg.norm(grid - r, axis=1).min() < 1e-9 for r in ring)   # e.g. -up = the pole -z
    assert len(both) == len(grid) + len(ring) - shared and (shared >= 1) == (abs(up[1]) > 0.99 or up[2] > 0.99)
    with pytest.raises(ValueError, match="spiral"):
        scan_directions("spiral", 3, [3, 3], up)


def test_noise_is_bounded_by_max_displacement_over_snr_and_spares_known_nodes():
    rng = np.random.default_rng(1)
    u = rng.normal(size=(200, 3))
    noisy = add_noise(u, [3, 7], 20.0, rng)
    a = np.linalg.norm(u, axis=1).max() / 20.0
    assert np.array_equal(noisy[[3, 7]], u[[3, 7]])
    err = np.abs(noisy - u)
    assert err.max() <= a and err.max() > 0.9 * a            # uniform on (-a, a): fills the interval
    assert abs(np.mean(noisy - u)) < 0.1 * a


def test_noise_modes_scale_as_documented():
    rng = np.random.default_rng(2)
    u = rng.normal(size=(20000, 2))
    rms = np.sqrt(np.mean((add_noise(u, [], 10.0, rng, "rms") - u) ** 2))
    assert abs(rms - np.sqrt(np.mean(u * u)) / 10.0) < 0.02 * rms           # noise RMS = signal RMS / SNR
    rel = np.abs(add_noise(u, [], 10.0, rng, "node") - u) / np.linalg.norm(u, axis=1)[:, None]
    assert rel.max() <= 0.1 and rel.max() > 0.099
    with pytest.raises(ValueError, match="noise mode must be one of"):
        add_noise(u, [], 10.0, rng, "loud")
    with pytest.raises(ValueError, match="snr must be a positive number"):
        add_noise(u, [], 0.0, rng)
    assert set(NOISE_MODES) == {"max", "rms", "node"}


@pytest.fixture(scope="module")
def block():
    """A 60 x 60 x 80 mm block on a 10 mm grid (Kuhn tetrahedra), bottom fixed."""
    return box_mesh((0.06, 0.06, 0.08), (6, 6, 8))


def test_needle_load_is_unit_force_along_the_shaft_inversely_weighted(block):
    entry, tip = np.array([0.032, 0.027, 0.08]), np.array([0.031, 0.029, 0.035])   # off the grid lines
    free = np.setdiff1d(np.arange(block.n_nodes), block.node_sets["min2"])
    load = needle_load(block, free, entry, tip, 8)
    r = segment_distance(block.points[load.nodes], entry, tip)
    assert load.nodes.size >= 8 and np.isin(load.nodes, free).all()
    assert np.isclose(load.R, np.sort(segment_distance(block.points[free], entry, tip))[7])
    assert r.max() <= load.R * (1 + 1e-9)
    outside = np.setdiff1d(free, load.nodes)
    assert segment_distance(block.points[outside], entry, tip).min() > load.R
    axis = (tip - entry) / np.linalg.norm(tip - entry)
    np.testing.assert_allclose(load.forces.sum(axis=0), axis)               # 1 N along the shaft
    np.testing.assert_allclose(load.forces / np.linalg.norm(load.forces, axis=1)[:, None], np.tile(axis, (r.size, 1)))
    mag = np.linalg.norm(load.forces, axis=1)
    w = 1 / np.maximum(r, load.R / 4)
    np.testing.assert_allclose(mag / mag.sum(), w / w.sum())
    F = load.field(block.n_nodes, 2.5)
    assert F.shape == (block.n_nodes, 3) and np.isclose(np.linalg.norm(F.sum(axis=0)), 2.5)


def test_tip_interpolation_is_exact_for_linear_fields(block):
    x = np.array([0.0234, 0.0411, 0.0517])
    nodes, weights = point_weights(block, x)
    assert np.isclose(weights.sum(), 1.0) and weights.min() >= -1e-9
    np.testing.assert_allclose(weights @ block.points[nodes], x)
    load = needle_load(block, np.arange(block.n_nodes), [0.03, 0.03, 0.08], x)
    A = np.array([[1.0, 2.0, 3.0], [0.0, 1.0, 0.0], [0.5, 0.0, -1.0]])
    np.testing.assert_allclose(load.at_tip(block.points @ A), x @ A)
    np.testing.assert_allclose(load.at_tip(np.stack([block.points @ A, 2 * block.points @ A])), [x @ A, 2 * x @ A])
    with pytest.raises(ValueError, match="lies in no cell"):
        point_weights(block, [0.1, 0.0, 0.0])


def test_scaled_needle_moves_the_true_tip_by_the_target(block):
    """Linear elasticity: the 1 N response times scale_for(...) puts the tip point 4.5 mm away."""
    K = stiffness(block, {1: Material(10e3, 0.45)})
    solver = LinearSolver(K, node_dofs(block.node_sets["min2"], 3))
    free = np.setdiff1d(np.arange(block.n_nodes), block.node_sets["min2"])
    load = needle_load(block, free, [0.03, 0.03, 0.08], [0.03, 0.03, 0.04])
    u_unit = solver.solve(load.field(block.n_nodes).ravel())[0].reshape(-1, 3)
    s = load.scale_for(u_unit)
    u = solver.solve(load.field(block.n_nodes, s).ravel())[0].reshape(-1, 3)
    assert np.isclose(np.linalg.norm(load.at_tip(u)), NEEDLE_TIP_DISPLACEMENT, rtol=1e-9)
    assert load.at_tip(u) @ load.direction > 0                               # pushed along the insertion
    with pytest.raises(ValueError, match="does not move"):
        load.scale_for(np.zeros_like(u_unit))


def test_needle_load_rejects_bad_input(block):
    pts = np.arange(block.n_nodes)
    with pytest.raises(ValueError, match="finite and distinct"):
        needle_load(block, pts, [0.03, 0.03, 0.05], [0.03, 0.03, 0.05])
    with pytest.raises(ValueError, match="3 coordinates"):
        needle_load(block, pts, [0.03, 0.05], [0.03, 0.02])
    with pytest.raises(ValueError, match="the mesh offers 3"):
        needle_load(block, pts[:3], [0.03, 0.03, 0.08], [0.03, 0.03, 0.04])
    with pytest.raises(ValueError, match="lie on the needle shaft"):            # 5 grid nodes on the shaft
        needle_load(block, pts, [0.03, 0.03, 0.08], [0.03, 0.03, 0.04], n_nodes=3)
    with pytest.raises(ValueError, match="lies in no cell"):
        needle_load(block, pts, [0.03, 0.03, 0.08], [0.03, 0.03, 0.2])
