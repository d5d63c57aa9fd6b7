"""The predictive spread of load cases (core.cbc.cases.answer_std, answer_with_std): every case's sigma equals
``PredictiveStd.std`` of that case alone (its prescribed nodes held), in any chunking, and the contact-only
answer with sigma equals the plain contact answer."""
import numpy as np
import pytest

from cbc_ros.core.cbc.cases import LoadCases, answer, answer_std, answer_with_std
from cbc_ros.core.cbc.responses import Responses
from cbc_ros.core.cbc.roi import RoiSolver
from cbc_ros.core.cbc.uncertainty import PredictiveStd
from cbc_ros.core.scene.config import scene_from_config
from test_cbc_helpers import palpated_default

# 40 mm cube at 10 mm; ROI a 20 mm cube at the top centre (27 nodes), palpated at its top centre
CONFIG = {"box_lengths": [0.04, 0.04, 0.04], "box_divisions": [4, 4, 4],
          "roi_box": [0.01, 0.01, 0.02, 0.03, 0.03, 0.04]}


@pytest.fixture(scope="module")
def model():
    scene = scene_from_config(CONFIG)
    probe = int(np.linalg.norm(scene.full.points - [0.02, 0.02, 0.04], axis=1).argmin())
    est, comp = palpated_default(scene, probe, np.eye(3)[:2] * 4e-4)
    roi_solver = RoiSolver(scene.roi, comp)
    return scene.roi, roi_solver, PredictiveStd.of(roi_solver, est.basis, comp)


def close(a, b, scale=None):
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * (np.abs(b).max() if scale is None else scale))


def cases_of(roi, kind):
    """Four cases on three distinct node sets, interleaved (cases 0 and 2 share theirs)."""
    skin = roi.classes["surface"]
    inner = roi.classes["interior"]
    node = np.array([skin[0], inner[0], skin[0], skin[0], inner[0]])
    case = np.array([0, 1, 1, 2, 3])
    scale = 0.02 if kind == "force" else 2e-4
    return LoadCases(kind, node, np.random.default_rng(6).normal(scale=scale, size=(5, 3)), case, 4)


@pytest.mark.parametrize("kind", ["force", "displacement"])
@pytest.mark.parametrize("max_bytes", [1, 2**26])
def test_every_case_has_the_spread_of_its_own_answer(model, kind, max_bytes):
    roi, solver, spread = model
    cases = cases_of(roi, kind)
    u = answer(solver, None, cases, False).u
    got = answer_std(spread, cases, u, max_bytes=max_bytes)
    for c in range(cases.q):
        held = cases.node[cases.case == c] if kind == "displacement" else None
        close(got[c], spread.std(u[c], held))
    assert got.max() > 0


@pytest.mark.parametrize("kind", ["force", "displacement"])
def test_contact_answers_with_sigma_equal_the_contact_answers(model, kind):
    roi, solver, spread = model
    cases = cases_of(roi, kind)
    responses = Responses(solver, "skin")
    plain = answer(solver, responses, cases, True)
    a, sigma = answer_with_std(solver, responses, spread, cases, True)
    close(a.contact, plain.contact)
    if kind == "displacement":
        close(a.reactions, plain.reactions)
    else:
        assert a.reactions is None and plain.reactions is None
    full = answer_std(spread, cases, answer(solver, None, cases, False).u)
    close(sigma, full[cases.case, cases.node], full.max())      # a palpation's held nodes: 0 to rounding
    if kind == "displacement":
        assert sigma.max() <= 1e-12 * full.max()
    b, s = answer_with_std(solver, responses, spread, cases, False)
    close(b.u, answer(solver, None, cases, False).u)
    close(s, full)
