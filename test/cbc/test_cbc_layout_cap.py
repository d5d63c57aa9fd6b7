"""Distinct observation layouts per probe set are capped (issue 24 item 8: 1,000 marker layouts took a batch
fit to 57 s and the estimator to 4.6 GiB): memory and groups are counted, and a layout beyond the cap is
refused naming the probe set and the cap, the statistics unchanged."""
import numpy as np
import pytest

from cbc_ros.core.cbc.output_error import OutputErrorEstimator
from cbc_ros.core.observations.layout import ObservationError, check_observation, make_layout
from cbc_ros.core.observations.stats import MAX_LAYOUTS, ObservationStats
from test_cbc_helpers import palpations, spring_roi, top_nodes


@pytest.fixture(scope="module")
def setting():
    roi, truth, solver, rng = spring_roi(2, "bottom", "diag")
    probes = top_nodes(roi)[[1, 3]]
    obs = palpations(rng, solver, probes, 1)
    return roi, obs


def _all_but(roi, obs, i):
    """The observation ``obs`` seen at every node but node ``i``: one distinct layout per ``i``."""
    u, m = obs
    node = np.delete(np.arange(roi.mesh.n_nodes), i)
    return check_observation(roi, u[node], m, make_layout(roi.mesh, node))


def test_distinct_layouts_beyond_the_cap_are_refused_and_hold_no_memory(setting):
    roi, obs = setting
    cap = 8
    stats = ObservationStats(roi, max_layouts=cap)
    free = np.setdiff1d(np.arange(roi.mesh.n_nodes), obs[0][1])
    refused, offered = 0, free.size
    assert offered > 4 * cap
    for k, i in enumerate(free):
        try:
            stats.add(_all_but(roi, obs[0], i))
        except ObservationError as exc:
            assert f"max_layouts {cap}" in str(exc) and str(obs[0][1].tolist()) in str(exc)
            refused += 1
        if k == cap - 1:
            held = stats.nbytes()
    assert refused == offered - cap and stats.n_observations == cap
    assert [len(g) for g in stats.by_probe().values()] == [cap]
    assert stats.nbytes() == held                                  # refused layouts hold nothing
    one = next(iter(stats.groups.values()))
    assert held <= cap * stats.group_bytes_bound(one.layout.k, one.manipulated.size)
    stats.add(_all_but(roi, obs[0], free[0]))                       # a layout already held: taken in
    stats.add(_all_but(roi, obs[1], free[0]))                       # another probe set: its own cap
    assert stats.n_observations == cap + 2 and len(stats.groups) == cap + 1


def test_the_estimator_refuses_a_layout_beyond_the_cap_in_admit(setting):
    """``admit`` (the node calls it before journaling) refuses, so the journal never holds what the fit
    would refuse; the default cap is MAX_LAYOUTS."""
    roi, obs = setting
    est = OutputErrorEstimator(roi, "diag")
    assert est.stats.max_layouts == MAX_LAYOUTS
    est.stats.max_layouts = 2
    free = np.setdiff1d(np.arange(roi.mesh.n_nodes), obs[0][1])
    for i in free[:2]:
        est.update(_all_but(roi, obs[0], i))
    before = est.stats.nbytes()
    with pytest.raises(ObservationError, match="max_layouts 2"):
        est.admit(_all_but(roi, obs[0], free[2]))
    with pytest.raises(ObservationError, match="max_layouts 2"):
        est.update(_all_but(roi, obs[0], free[2]))
    assert est.stats.nbytes() == before and est.n_observations == 2
