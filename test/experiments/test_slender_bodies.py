"""Why the slender bodies are shipped (issue 20, NOTES item 11): their exterior has soft global modes.

Under a palpation at the ROI top, the true ROI displacement (full model, ``ExperimentScene.palpate``) of
the slender column and of the block on a stalk is almost a rigid motion of the ROI, so the palpations'
fields show the exterior's stiffness mostly on the six rigid motions of the interface; on the compact 3D
phantom they do not.  The
rigid fraction of a field ``u`` is ``1 - |u - R c| / |u|`` with ``R c`` its least-squares fit by the ROI's
six rigid modes.  Measured (4 probes x 3 directions): slender 0.89 (vertical push) to 0.998, stalk 0.987 to
0.9998; 3D phantom 0.86 (tangential) and 0.51-0.54 (vertical), 0.74 on average.  A tangential push on the
phantom shears the ROI with a profile that decays with depth, which a rotation partly fits: so the phantom
is told apart by its vertical push and by the non-rigid remainder, 4x (vertical) to 29x (tangential) the
slender column's and 37x to 76x the stalk's.
"""
from functools import lru_cache

import numpy as np
import pytest

from cbc_ros.core.fem.mesh import rigid_modes
from cbc_ros.core.scene.interactions import distinct_directions
from cbc_ros.experiments import scenes
from cbc_ros.experiments.probes import probe_node

PROBES = [(1 / 2, 1 / 2), (1 / 3, 1 / 3), (2 / 3, 1 / 6), (1 / 6, 2 / 3)]   # fractions of the ROI top face
DIRECTIONS = distinct_directions(3, (2, 2))                                  # +y, -x, -z (the configs' grid)
VERTICAL = 2
SLENDER = ("slender", "stalk")


@lru_cache(maxsize=None)
def scene(name):
    return getattr(scenes, name)()


def rigid_fraction(points, u) -> float:
    """``1 - |u - R c| / |u|`` for the least-squares rigid fit ``R c`` of the field ``u`` (n, 3) on ``points``."""
    R = rigid_modes(points)
    c, *_ = np.linalg.lstsq(R, u.ravel(), rcond=None)
    return 1.0 - np.linalg.norm(u.ravel() - R @ c) / np.linalg.norm(u)


@lru_cache(maxsize=None)
def fractions(name) -> np.ndarray:
    """Rigid fractions (probes, directions) of the true ROI fields of palpations d0 at the ROI top."""
    exp = scene(name)
    pts = exp.roi.mesh.points
    out = []
    for f in PROBES:
        node = probe_node(pts, exp.probe_surface, f)
        U = exp.palpate([node], exp.d0 * DIRECTIONS[:, None])
        assert np.allclose(U[:, node], exp.d0 * DIRECTIONS), "the probe moves as prescribed"
        out.append([rigid_fraction(pts, U[k]) for k in range(len(DIRECTIONS))])
    return np.array(out)


@pytest.mark.parametrize("name", SLENDER + ("phantom3d",))
def test_the_roi_moves_almost_rigidly_on_the_slender_bodies_only(name):
    frac = fractions(name)
    if name in SLENDER:
        assert frac.min() > 0.8, frac
    else:
        assert frac[:, VERTICAL].max() < 0.7, frac
        assert frac.mean() < 0.8, frac


def test_the_phantoms_non_rigid_remainder_is_several_times_the_columns():
    rest = {name: 1.0 - fractions(name) for name in SLENDER + ("phantom3d",)}
    for name in SLENDER:
        assert (3.0 * rest[name].max(axis=0) < rest["phantom3d"].min(axis=0)).all(), (name, rest)


@pytest.mark.parametrize("name", SLENDER)
def test_the_slender_scenes_are_as_documented(name):
    body = scene(name)
    roi, pts = body.roi, body.roi.mesh.points
    height = {"slender": 0.30, "stalk": 0.16}[body.name]
    assert body.d0 == pytest.approx(0.003 * height)
    assert body.scene.full.n_nodes <= 4000 and 200 <= roi.mesh.n_nodes <= 600
    assert roi.fixed.size == 0, "the ROI is held through its interface alone"
    top = np.isclose(pts[:, 2], height)
    assert np.array_equal(body.probe_surface, np.flatnonzero(top)), "probe surface: the ROI top, all free skin"
    # the interface is where the column / stalk attaches: on the ROI's bottom face only, and the
    # baseline 'bottom' holds (part of) it and nothing else
    z0 = pts[:, 2].min()
    assert np.allclose(pts[roi.interface, 2], z0)
    assert list(body.baselines) == ["bottom"] and not body.baselines["bottom"]["normal"]
    held = body.baselines["bottom"]["fixed"][0]
    assert held.size > 0 and np.isin(held, roi.interface).all()
    if body.name == "slender":
        assert np.array_equal(held, roi.interface) and np.array_equal(roi.interface, np.flatnonzero(pts[:, 2] == z0))
    else:   # the stalk's 20 x 20 mm patch in the middle of the cube's 60 x 60 mm bottom face
        lo, hi = pts[roi.interface].min(axis=0), pts[roi.interface].max(axis=0)
        np.testing.assert_allclose((lo[:2], hi[:2]), ([0.02, 0.02], [0.04, 0.04]), atol=1e-12)
        assert np.isclose(pts[:, 2], z0).sum() > 2 * roi.interface.size, "most of the bottom face is free skin"


@pytest.mark.parametrize("directions, count", [("grid", 5), ("ring", 27)])
def test_a_degenerate_padding_fit_does_not_trap_the_base(directions, count):
    """The shipped slender column, noise-free: the scanner's first five single-direction palpations, and the
    three probes' ring palpations (``forces --directions ring``).  In both the padding fit puts most moduli
    at the floor; a joint fit started only from it stops at a base that answers forces by orders of
    magnitude wrong, so the padding was kept (21-22 % palpation, 56-62 % force error).  Started also from
    the padding fit's own start, the default keeps a base that answers them to a few percent."""
    from cbc_ros.core.cbc.roi import RoiSolver
    from cbc_ros.experiments import forces
    from cbc_ros.experiments.evaluation import fed
    from cbc_ros.experiments.probe_policy import grid_palpations
    exp = scene("slender")
    T = forces.truth(exp, directions)
    obs = [(n, D, U) for n, D, U, _ in T["obs"]]
    if directions == "grid":                    # the scanner's first palpations, one direction each
        obs = [(n, exp.d0 * d[None], exp.palpate([n], exp.d0 * d[None, None])) for n, d in grid_palpations(exp, T, count)]
    comp = fed(exp, "oe_padding", obs).estimate()
    err = forces.errors(exp, T, RoiSolver(exp.roi, comp))
    assert comp.meta["selected"] == "series"
    assert err["palpation_pct"] < 2.0 and err["skin_force_pct"] < 5.0 and err["interior_force_pct"] < 5.0


def test_sideways_palpations_let_the_force_sensor_pin_the_stalks_bending():
    """Issue 20: the block on a stalk, three probes, force-sensed at SNR 20 (four draws).  The grid's
    directions all push along the stalk, whose axial reaction buries the bending one under the sensor's
    noise; the grid and the ring's sideways directions (``both``, the shipped stalk.yaml's) give the sensor
    the bending reactions: the force answers at unobserved sites err <= 5 % on average (the issue's target)
    and several times less than with the grid alone (measured over ten draws: 1.3 against 10.1 %).  From
    displacements alone the same palpations answer within 10 % (six draws; ten: 5.7 %, the grid's 11.2 %)."""
    from cbc_ros.core.cbc.roi import RoiSolver
    from cbc_ros.experiments import forces
    from cbc_ros.experiments.evaluation import fed, noise_rng
    exp = scene("stalk")
    mean = {}
    for directions in ("grid", "both"):
        T = forces.truth(exp, directions)
        errs = []
        for t in range(4):
            comp = fed(exp, "oe_padding", T["obs"], 20.0, noise_rng(0, exp.name, t)).estimate()
            e = forces.errors(exp, T, RoiSolver(exp.roi, comp))
            errs.append([e["palpation_pct"], e["skin_force_pct"], e["interior_force_pct"]])
        mean[directions] = np.mean(errs, axis=0)
    pal, skin, interior = mean["both"]
    assert pal < 2.0 and skin < 5.0 and interior < 5.0, mean
    assert skin < 0.3 * mean["grid"][1] and interior < 0.3 * mean["grid"][2], mean
    plain = [o[:3] for o in T["obs"]]                  # displacements alone, the same palpations (both)
    errs = [forces.errors(exp, T, RoiSolver(exp.roi, fed(exp, "oe_padding", plain, 20.0,
                                                         noise_rng(0, exp.name, t)).estimate()))
            for t in range(6)]
    assert np.mean([e["palpation_pct"] for e in errs]) < 3.0                     # the targets
    assert max(np.mean([e[k] for e in errs]) for k in ("skin_force_pct", "interior_force_pct")) < 10.0, errs
