"""``mmgail compare``: the rule for changes that round differently, against values by hand."""

import json
import math

import pytest

from learner.eval.compare import CompareError, compare, judge_metric, load_evaluations
from learner.tools.cli import main

PRECISION = [0.90, 0.92, 0.94, 0.96, 0.98, 1.00]   # mean 0.95, sd sqrt(0.007 / 5), range 0.10


def test_bands_by_hand():
    j = judge_metric("precision", PRECISION, [0.93, 0.95, 0.97])
    sd = math.sqrt(0.007 / 5)
    assert j["defaults"]["mean"] == pytest.approx(0.95) and j["defaults"]["sd"] == pytest.approx(sd)
    assert j["mean_band"] == pytest.approx([0.95 - 2 * sd, 0.95 + 2 * sd])
    assert j["seed_band"] == pytest.approx([0.89, 1.01])
    assert j["passes"] and not j["better"]


def test_a_seed_past_the_widened_range_fails_though_the_mean_is_inside():
    assert judge_metric("precision", PRECISION, [0.895, 0.95, 0.97])["passes"]
    j = judge_metric("precision", PRECISION, [0.885, 0.95, 0.97])
    assert j["mean_within"] and j["seeds_outside"] == [0.885] and not j["passes"]


def test_a_mean_below_two_sd_fails():
    j = judge_metric("precision", PRECISION, [0.86, 0.87, 0.88])   # mean 0.87 < 0.95 - 2 * 0.0374
    assert not j["mean_within"] and not j["passes"]


def test_lower_is_better_for_the_errors_and_better_by_any_margin_passes():
    smse = [1e-5, 2e-5, 3e-5, 4e-5, 5e-5, 6e-5]                  # upper seed band 6e-5 + 0.5e-5
    assert not judge_metric("s_mse", smse, [6.6e-5, 1e-5, 1e-5])["passes"]
    assert judge_metric("s_mse", smse, [6.4e-5, 1e-5, 1e-5])["passes"]
    assert not judge_metric("s_mse", smse, [1e-7, 1e-7, 1e-7])["better"]   # 3.5e-5 - 2 sd is below 0
    tight = [3.0e-5, 3.1e-5, 3.2e-5, 3.3e-5, 3.4e-5, 3.5e-5]      # mean 3.25e-5, sd 0.187e-5
    j = judge_metric("s_mse", tight, [1e-5, 1e-5, 2e-5])
    assert j["passes"] and j["better"]
    j = judge_metric("precision", PRECISION, [1.0, 1.0, 1.0])
    assert j["passes"] and not j["better"]                        # 1.0 lies inside 0.95 + 2 sd


def test_needs_a_spread_and_one_task(tmp_path):
    with pytest.raises(CompareError, match="at least 2 seeds"):
        judge_metric("precision", [0.9], [0.9])
    with pytest.raises(CompareError, match="unknown metric"):
        judge_metric("accuracy", [0.9, 0.8], [0.9])
    a = _set(tmp_path / "a.json", [{"env": "circle", "precision": 0.9}, {"env": "circle", "precision": 0.8}])
    b = _set(tmp_path / "b.json", [{"env": "traffic", "precision": 0.9}])
    with pytest.raises(CompareError, match="different tasks"):
        compare(a, b)


def _set(path, items):
    path.write_text(json.dumps({"evaluations": items}))
    return load_evaluations(path)


def _eval(path, env="circle", **metrics):
    path.mkdir(parents=True, exist_ok=True)
    (path / "eval.json").write_text(json.dumps({"env": env, "model": "ours", "r_mse": None, **metrics}))
    return str(path)


def test_cli_exit_codes_and_only_common_metrics(tmp_path, capsys):
    defaults = tmp_path / "defaults.json"
    defaults.write_text(json.dumps({"evaluations": [{"env": "circle", "precision": p, "s_mse": 5e-5, "r_mse": None}
                                                    for p in PRECISION]}))
    good = [_eval(tmp_path / f"g{i}", precision=p, s_mse=5e-5) for i, p in enumerate((0.93, 0.95, 0.97))]
    assert main(["compare", "--defaults", str(defaults), "--change", *good]) == 0
    res = json.loads(capsys.readouterr().out)
    assert [m["metric"] for m in res["metrics"]] == ["precision", "s_mse"] and res["passes"]   # r_mse is None
    bad = [_eval(tmp_path / f"b{i}", precision=p, s_mse=5e-5) for i, p in enumerate((0.86, 0.87, 0.88))]
    assert main(["compare", "--defaults", str(defaults), "--change", *bad]) == 1
    captured = capsys.readouterr()
    assert not json.loads(captured.out)["passes"] and "precision" in captured.err and "FAILS" in captured.err
    (tmp_path / "torn.json").write_text("{")
    assert main(["compare", "--defaults", str(tmp_path / "torn.json"), "--change", *good]) == 2
    assert main(["compare", "--defaults", str(tmp_path / "nowhere"), "--change", *good]) == 2
    nan = _eval(tmp_path / "nan", precision=float("nan"))
    assert main(["compare", "--defaults", str(defaults), "--change", nan]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("mmgail compare: error:") for line in err)
