"""The tracking experiment's pieces that need no fit: the changed bodies keep the ROI, their ground
truth differs from the original body's; the targets and the table read a stream's record as documented
(the full experiment: ``python -m cbc_ros.experiments tracking``, docs/results.md)."""
import numpy as np
import pytest

from cbc_ros.experiments import scenes
from cbc_ros.experiments.bodies import CHANGES, changed, held_nodes
from cbc_ros.experiments.tracking import markdown, probe_plan, targets


@pytest.fixture(scope="module")
def phantom():
    return scenes.phantom3d(divisions=(7, 7, 8), roi_box=((0.04, 0.04, 0.08), (0.10, 0.10, 0.16)))


@pytest.mark.parametrize("change", sorted(CHANGES))
def test_changed_body_keeps_the_roi_and_moves_its_response(phantom, change):
    new = changed(phantom, change)
    assert np.array_equal(new.scene.sub.node_map, phantom.scene.sub.node_map)
    assert abs(new.roi.K - phantom.roi.K).max() <= 1e-12 * abs(phantom.roi.K).max()
    probes, _ = probe_plan(phantom)
    D = phantom.d0 * np.array([[0.0, 0.0, -1.0]])
    a, b = phantom.palpate([probes[0]], D[:, None]), new.palpate([probes[0]], D[:, None])
    assert np.abs(a - b).max() > 1e-3 * np.abs(a).max()
    if change == "held region":
        assert held_nodes(phantom.scene).size > 0


def test_targets_and_markdown():
    doc = {"change_at": 3, "runs": [
        {"scene": "3D", "change": None, "errors": [3.0, 2.0, 1.0, 1.0, 1.02], "today": 1.0, "detections": [],
         "r": [], "counts": {}},
        {"scene": "3D", "change": "stiffer x3", "errors": [3.0, 2.0, 1.0, 9.0, 3.0, 1.1] + [1.1] * 8, "today": 5.0,
         "fresh": 1.0, "detections": [4], "r": [], "counts": {}}]}
    rows = targets(doc)
    assert rows[0]["met"] and rows[0]["value"] == pytest.approx(1.02)
    assert rows[1]["met"] and rows[1]["recovered_after"] == 3
    doc["targets"] = rows
    text = markdown(doc)
    assert "stiffer x3" in text and "[4]" in text
