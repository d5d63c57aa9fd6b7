"""The scan's gate (core.cbc.series_fit, SCAN_GATE) lets the joint fit run where the base helps.

The shipped 2D phantom, noise-free, three palpations (two at one skin node, one beside it: a sequence the
suggested policy chose).  The padding fit puts most moduli at the floor, and the first scan point's loss is
1.045 times the padding's: a gate at 1.02 kept the padding (2 % palpation, 10-13 % force error) although
the joint fit from that point lowers the loss 60-fold, and with one palpation fewer or more the base was
kept (0.2-0.5 %, 0.5-1.6 %).  The compact 3D scenes' first scan point is 1.56-4.2x their padding's loss, so
the gate (now 1.2) stays closed there (tests in test/cbc/test_cbc_series.py).  Where the observed points
leave no component to measure the noise on (the pelvis seen at its surface under noise), both losses hold
the noise, the first scan point is only 1.1x the padding's, and the gate stays at 1.02 (SCAN_GATE_BLIND): a
joint fit there would be refused and only double the fit's time.
"""
import numpy as np

from cbc_ros.core.cbc import series_fit
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.cbc.fit_quality import noise_components
from cbc_ros.core.cbc.registry import make_estimator
from cbc_ros.core.observations.layout import tracker_layout
from cbc_ros.core.scene.interactions import add_noise
from cbc_ros.experiments import forces, scenes
from cbc_ros.experiments.evaluation import observations
from cbc_ros.experiments.probe_policy import Sequence

PICKS = [(32, (0.5, np.sqrt(3) / 2)), (32, (-1.0, 0.0)), (35, (-0.5, np.sqrt(3) / 2))]


def test_the_gate_opens_where_the_joint_fit_lowers_the_loss_many_fold():
    exp = scenes.phantom2d()
    assert all(n in set(exp.probe_surface.tolist()) for n, _ in PICKS)
    T = forces.truth(exp)
    seq = Sequence(exp, None, ())
    for node, direction in PICKS:
        seq.add(node, direction)
    est = seq.fed(0)
    comp = est.estimate()
    meta = comp.meta
    assert noise_components(est) > 0                           # full fields: the floor is measurable (0 here)
    assert not meta["scan_gate_closed"] and meta["selected"] == "series"
    assert meta["loss_series"] < 0.05 * meta["loss_padding"]
    scan = est._scan(est._fit_padding()[0], np.inf)              # the gate's margin on this case
    assert 1.0 < min(c[0] for c in scan) / meta["loss_padding"] < series_fit.SCAN_GATE
    err = forces.errors(exp, T, RoiSolver(exp.roi, comp))
    plain = forces.errors(exp, T, RoiSolver(exp.roi, _padding(seq)))
    assert err["palpation_pct"] < 0.3 * plain["palpation_pct"]
    assert err["skin_force_pct"] < 0.2 * plain["skin_force_pct"] and err["interior_force_pct"] < 0.2 * plain["interior_force_pct"]


def _padding(seq):
    """The same observations fitted by the padding alone."""
    est = seq.fed(0)
    est.base = False
    return est.estimate()


def test_the_gate_stays_tight_where_the_noise_floor_cannot_be_measured():
    exp = scenes.pelvis()
    est = make_estimator("oe_padding", exp.roi)
    rng = np.random.default_rng(3)
    for node, _, U in observations(exp):
        lay = tracker_layout(exp.roi, "surface", [node])
        for u in U:
            est.update(add_noise(lay.W @ u, np.flatnonzero(lay.node == node), 20.0, rng), [node], lay)
    meta = est.estimate().meta
    assert noise_components(est) == 0 and meta["noise_floor"] == 0.0
    assert meta["scan_gate_closed"] and meta["selected"] == "padding"
    first = min(c[0] for c in est._scan(est._fit_padding()[0], np.inf)) / meta["loss_padding"]
    assert series_fit.SCAN_GATE_BLIND < first < series_fit.SCAN_GATE      # the tight gate is what closes it
