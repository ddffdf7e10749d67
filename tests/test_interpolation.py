"""Interpolation between modes: the smoothness measures by hand, the task features on known
shapes, and `mmgail eval`'s per-pair report on a tiny run."""
import json

import numpy as np
import pytest

from learner.data.tasks import circle, traffic
from learner.eval import interpolation as itp


def test_smoothness_by_hand():
    step = itp.smoothness([0.0, 0.0, 0.0, 1.0, 1.0])
    assert step == {"change": 1.0, "largest_step_share": 1.0, "monotone": True}
    even = itp.smoothness([0.0, 0.25, 0.5, 0.75, 1.0])
    assert even["largest_step_share"] == pytest.approx(0.25) and even["monotone"]
    back = itp.smoothness([0.0, 0.6, 0.4, 1.0])          # a step of 0.2 against the change
    assert back["largest_step_share"] == pytest.approx(0.6) and not back["monotone"]
    wobble = itp.smoothness([0.0, 0.51, 0.5, 1.0])        # 0.01 back: inside the 2 % slack
    assert wobble["monotone"]
    down = itp.smoothness([2.0, 1.0, 0.0])
    assert down == {"change": -2.0, "largest_step_share": 0.5, "monotone": True}
    assert itp.smoothness([1.0, np.nan, 2.0])["monotone"] is False
    flat = itp.smoothness([3.0, 3.0, 3.0])
    assert flat["largest_step_share"] is None and flat["monotone"]


def test_relative_progress_by_hand():
    x = np.array([np.zeros((4, 1)), np.full((4, 1), 0.25), np.ones((4, 1))])
    # middle: d0 = 0.0625, d1 = 0.5625 -> 0.0625 / 0.625 = 0.1
    assert itp.relative_progress(x) == pytest.approx([0.0, 0.1, 1.0])


def test_segment_includes_both_ends():
    alpha, z = itp.segment(np.array([-1.0, 0.0]), np.array([1.0, 2.0]), 5)
    assert alpha.tolist() == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert z[0].tolist() == [-1.0, 0.0] and z[-1].tolist() == [1.0, 2.0] and z[2].tolist() == [0.0, 1.0]
    with pytest.raises(ValueError):
        itp.segment(np.zeros(2), np.ones(2), 1)


def test_circle_features_recover_a_drawn_circle():
    t = np.linspace(0, 2 * np.pi, 100)
    ccw = np.column_stack([0.3 + 0.2 * np.cos(t), -0.1 + 0.2 * np.sin(t)])
    f = circle.interpolation_features(ccw)
    assert f["radius"] == pytest.approx(0.2) and f["centre_x"] == pytest.approx(0.3)
    assert f["centre_y"] == pytest.approx(-0.1) and f["curvature"] == pytest.approx(5.0)
    assert circle.interpolation_features(ccw[::-1])["curvature"] == pytest.approx(-5.0)   # clockwise
    line = np.column_stack([np.linspace(0, 1, 50), np.linspace(0, 0.5, 50) + 1e-6 * np.sin(np.arange(50))])
    assert abs(circle.interpolation_features(line)["curvature"]) < 0.05
    same = {"curvature": [5.0, 4.0, 2.5]}
    assert circle.interpolation_primary(same) == "radius"
    assert circle.interpolation_primary({"curvature": [5.0, 0.1, -3.0]}) == "curvature"


def test_traffic_exit_heading():
    left = np.column_stack([np.linspace(0, 1, 20), np.linspace(0, 1, 20)])
    assert traffic.interpolation_features(left)["exit_heading"] == pytest.approx(np.pi / 4)
    padded = np.vstack([left, np.repeat(left[-1:], 5, axis=0)])       # an episode that ended early
    assert traffic.interpolation_features(padded)["exit_heading"] == pytest.approx(np.pi / 4)


def test_summary_uses_the_primary_feature_and_falls_back_to_progress():
    pairs = [{"features": {"r": [0, 1]}, "feature_smoothness": {"r": itp.smoothness([0, 0, 1])},
              "progress_smoothness": itp.smoothness([0, 0.5, 1])},
             {"features": {"r": [1, 1]}, "feature_smoothness": {"r": itp.smoothness([1, 1, 1])},
              "progress_smoothness": itp.smoothness([0, 0.3, 1])}]
    s = itp.summary(pairs, "r")
    assert s["measured_on"] == ["r", "progress"] and s["largest_step_share"] == 1.0 and s["monotone"]
    assert itp.summary(pairs, lambda f: "r")["measured_on"] == ["r", "progress"]
    assert itp.summary(pairs, None)["largest_step_share"] == pytest.approx(0.7)


def test_eval_reports_every_pair_of_modes(tmp_path, capsys):
    from learner.tools.cli import main
    from tests.test_cli import TINY
    out = tmp_path / "run"
    assert main(["train", "--out", str(out), "--iterations", "2", *TINY, "--set", "eval_interpolation_codes=4"]) == 0
    capsys.readouterr()
    assert main(["eval", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    pairs = res["interpolation_pairs"]
    assert [(p["from"], p["to"]) for p in pairs] == [("small_ccw", "large_ccw"), ("small_ccw", "lower_cw"),
                                                     ("large_ccw", "lower_cw")]
    for p in pairs:
        assert len(p["alpha"]) == len(p["z"]) == len(p["progress"]) == 4
        assert p["progress"][0] == 0.0 and p["progress"][-1] == 1.0
        assert set(p["features"]) == {"radius", "centre_x", "centre_y", "curvature"}
        assert (out / p["figure"]).is_file()
    assert res["interpolation_summary"]["pairs"] == 3
    assert len(res["interpolation_summary"]["measured_on"]) == 3
    # codes with negative components on the command line, in both positions
    assert main(["generate", str(out), "--interpolate", "-0.97,-0.17", "-0.25,0.89", "--steps", "3",
                 "--length", "10"]) == 0
    z = np.load(json.loads(capsys.readouterr().out)["npz"])["z"]
    np.testing.assert_allclose(z, [[-0.97, -0.17], [-0.61, 0.36], [-0.25, 0.89]])
