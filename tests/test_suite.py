"""The user-style dataset suite: what each family promises (dimension, modes and their sizes,
ragged or long lengths, closed or open paths, a shared segment), and that a file of it trains."""
import json

import numpy as np
import pytest

from learner.data import suite


def _closure(p):
    return np.linalg.norm(p[-1] - p[0]) / np.linalg.norm(np.diff(p, axis=0), axis=1).sum()


@pytest.mark.parametrize("family", list(suite.FAMILIES))
def test_each_family_is_what_it_says(family):
    es = suite.generate(family, 8, seed=3)
    make, names, weights = suite.FAMILIES[family]
    assert es.mode_names == names and np.bincount(es.modes).tolist() == [8 * w for w in weights]
    assert es.env == "custom" and es.actions is None
    dims = {p.shape[1] for p in es.positions}
    assert dims == {3 if family in ("helices", "mixed") else 2}
    assert es.digest() == suite.generate(family, 8, seed=3).digest() != suite.generate(family, 8, seed=4).digest()
    lengths = np.array([len(p) for p in es.positions])
    if family in ("helices", "mixed"):
        assert lengths.min() <= 0.65 * lengths.max()        # ragged: 0.5x .. 1x
    if family == "slow":
        assert lengths.min() >= 400
    closure = {m: np.mean([_closure(p) for p, k in zip(es.positions, es.modes) if k == m]) for m in range(len(names))}
    if family == "petals":
        assert all(c < 0.05 for c in closure.values())      # closed loops ...
        assert all(np.min(np.linalg.norm(p, axis=1)) < 0.03 for p in es.positions)   # ... through the origin
    if family == "lanes":
        assert all(c > 0.8 for c in closure.values())       # open paths ...
        firsts = [p[: len(p) // 3] for p in es.positions]   # ... that share their first part
        assert max(np.abs(f[:, 1]).max() for f in firsts) < 0.05
    if family == "mixed":
        assert all(closure[m] < 0.05 for m in (0, 1, 2)) and all(closure[m] > 0.3 for m in (3, 4, 5))
    assert all(np.all(np.isfinite(p)) for p in es.positions)


def test_unknown_family_and_bad_size():
    with pytest.raises(ValueError, match="unknown dataset family"):
        suite.generate("figure8", 4)
    with pytest.raises(ValueError, match="per_mode"):
        suite.generate("lanes", 0)


def test_demos_writes_a_suite_file_that_trains(tmp_path, capsys):
    from learner.tools.cli import main
    from tests.test_cli import TINY
    out = tmp_path / "lanes.npz"
    assert main(["demos", "--suite", "lanes", "--per-mode", "4", "--out", str(out)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["trajectories"] == 16 and info["dim"] == 2 and set(info["per_mode"].values()) == {4}
    assert main(["train", "--env", str(out), "--out", str(tmp_path / "run"), "--iterations", "1", *TINY]) == 0
    assert main(["demos", "--suite", "nope", "--out", str(out)]) == 2


def test_eval_scores_a_fresh_draw_of_the_generator_as_the_noise_floor(tmp_path, capsys):
    """``eval --reference``: the generator's own fresh draws, scored as the run's samples are;
    a file of the wrong dimension or too few trajectories ends in one line before the work."""
    from learner.tools.cli import main
    from tests.test_cli import TINY
    data, fresh, small = tmp_path / "lanes.npz", tmp_path / "fresh.npz", tmp_path / "small.npz"
    assert main(["demos", "--suite", "lanes", "--per-mode", "6", "--out", str(data)]) == 0
    assert main(["demos", "--suite", "lanes", "--per-mode", "3", "--seed", "7", "--out", str(fresh)]) == 0
    assert main(["demos", "--suite", "helices", "--per-mode", "6", "--out", str(small)]) == 0
    run = tmp_path / "run"
    assert main(["train", "--env", str(data), "--out", str(run), "--iterations", "1", *TINY,
                 "--set", "heldout_fraction=0.25"]) == 0
    capsys.readouterr()
    assert main(["eval", str(run), "--samples", "8", "--no-figures", "--reference", str(fresh)]) == 0
    res = json.loads(capsys.readouterr().out)
    ref = res["reference"]
    assert ref["samples"] == 8 and set(ref["mode_coverage"]) == set(suite.FAMILIES["lanes"][1])
    # the true generator is far more precise than a 1-iteration policy
    assert ref["precision"] > res["precision"] and ref["s_mse_x1e3"] < 0.5 * res["s_mse_x1e3"]
    own = res["heldout_self_precision"]
    assert 0.0 <= own["share"] <= 1.0 and own["median_mse"] > 0.0
    before = (run / "eval.json").read_bytes()
    for bad, what in ((small, "3 dimensions"), (fresh, "fewer than the 64 samples")):
        assert main(["eval", str(run), "--samples", "64", "--reference", str(bad)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and what in err[0], err
    assert (run / "eval.json").read_bytes() == before


def test_a_start_from_code_run_generates_and_evaluates_from_each_codes_start(tmp_path, capsys):
    """With start_from_code (a .npz's default), generate starts each code where the training
    demonstration with the nearest mean code starts (not all at one point), and eval's precision
    samples do the same."""
    from learner.eval.evaluate import code_starts, load_run
    from learner.tools.cli import main
    from tests.test_cli import TINY
    data = tmp_path / "slow.npz"
    assert main(["demos", "--suite", "slow", "--per-mode", "4", "--out", str(data)]) == 0
    run = tmp_path / "run"
    assert main(["train", "--env", str(data), "--out", str(run), "--iterations", "2", *TINY,
                 "--set", "window=4"]) == 0
    capsys.readouterr()
    assert main(["generate", str(run), "--samples", "12", "--length", "20", "--out", str(tmp_path / "g")]) == 0
    info = json.loads(capsys.readouterr().out)
    loaded = load_run(run)
    assert loaded.cfg.start_from_code is True
    z = np.asarray(info["z"])
    assert np.allclose(info["start"], code_starts(loaded, z))
    firsts = np.stack([p[0] for p in loaded.task.train.positions])
    assert all(np.isclose(firsts, s).all(axis=1).any() for s in np.asarray(info["start"]))
    assert len({tuple(s) for s in np.asarray(info["start"]).round(9)}) > 1      # not one point for all
    assert np.allclose(np.load(tmp_path / "g.npz")["positions"][:, 0], info["start"])
    assert main(["eval", str(run), "--samples", "6", "--no-figures"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert 0.0 <= res["precision"] <= 1.0 and res["mode_coverage"] is not None


def test_eval_precision_samples_run_for_the_longest_heldout_length_on_ragged_data(tmp_path, capsys, monkeypatch):
    """On a file of ragged trajectories (helices), eval's precision samples are run for the longest
    held-out length and compared with each held-out trajectory over that one's length, not cut to
    the length of the trajectory whose start they use; the held-out set scored against itself is
    unchanged."""
    from learner.eval import scores
    from learner.tools.cli import main
    from tests.test_cli import TINY
    data = tmp_path / "helices.npz"
    assert main(["demos", "--suite", "helices", "--per-mode", "8", "--out", str(data)]) == 0
    run = tmp_path / "run"
    assert main(["train", "--env", str(data), "--out", str(run), "--iterations", "1", *TINY,
                 "--set", "heldout_fraction=0.25"]) == 0
    seen = []
    real = scores.nearest_reference

    def spy(samples, refs):
        seen.append(([len(s) for s in samples], [len(r) for r in refs]))
        return real(samples, refs)
    monkeypatch.setattr(scores, "nearest_reference", spy)
    capsys.readouterr()
    assert main(["eval", str(run), "--samples", "6", "--no-figures"]) == 0
    json.loads(capsys.readouterr().out)
    samples, refs = seen[0]          # the first call: the prior samples against the held-out set
    assert len(set(refs)) > 1 and samples == [max(refs)] * len(samples)
    assert scores.ragged([np.zeros((3, 2)), np.zeros((4, 2))])
    assert not scores.ragged([np.zeros((3, 2)), np.zeros((3, 2))])
