"""End-to-end through the command line, inline runtime, tiny settings."""
import json

import numpy as np
import pytest

import torch

from learner.eval.evaluate import draw_codes, load_run
from learner.tools.cli import main

TINY = ["--runtime", "inline", "--set", "demos_per_mode=8", "--set", "actors=2", "--set", "horizon=16", "--set", "minibatch=16",
        "--set", "disc_minibatch=16", "--set", "eval_trajectories=6", "--set", "eval_samples=4",
        "--set", "checkpoint_every=2", "--set", "log_every=1"]


def _train(tmp_path, *extra, name="run"):
    out = tmp_path / name
    rc = main(["train", "--out", str(out), "--iterations", "3", *TINY, *extra])
    return rc, out


def test_train_eval_generate(tmp_path, capsys):
    rc, out = _train(tmp_path, "--env", "traffic")
    assert rc == 0
    for f in ("config.toml", "expert.json", "metrics.jsonl"):
        assert (out / f).is_file(), f
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["iteration"] for m in lines] == [1, 2, 3]
    assert all("loss/ppo" in m and "disc/acc_expert" in m for m in lines)
    assert len(list((out / "checkpoints").glob("ckpt_*.pt"))) == 2   # iterations 2 and 3 (final)
    capsys.readouterr()

    assert main(["eval", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    for k in ("r_mse", "s_mse", "mode_coverage", "silhouette"):
        assert k in res
    assert res["r_mse"] >= 0 and res["s_mse"] >= 0
    assert set(res["mode_coverage"]) == {"forward", "left", "right"}
    assert abs(sum(res["mode_coverage"].values()) - 1) < 1e-9
    for f in ("fig5_reconstruction.png", "fig6_latent.png", "fig7_interpolation.png", "eval.json"):
        assert (out / f).is_file(), f

    assert main(["generate", str(out), "--z", "0.3,-1.2;0,0", "--steps", "12"]) == 0
    info = json.loads(capsys.readouterr().out)
    data = np.load(info["npz"])
    assert data["positions"].shape == (2, 13, 2)
    assert (out / "generated.png").is_file()
    assert info["start"] == pytest.approx(list(data["positions"][0, 0]))

    # no codes given: 8 from the prior; --from-demos: from the demonstrations' codes; --start-demo
    assert main(["generate", str(out), "--steps", "5", "--out", str(tmp_path / "prior")]) == 0
    prior = json.loads(capsys.readouterr().out)
    assert np.asarray(prior["z"]).shape == (8, 2)
    assert main(["generate", str(out), "--from-demos", "--samples", "300", "--steps", "5", "--start-demo", "7",
                 "--out", str(tmp_path / "demos")]) == 0
    demos = json.loads(capsys.readouterr().out)
    run = load_run(out)
    assert np.asarray(demos["z"]).shape == (300, 2)
    # --from-demos draws z ~ q(z | a training window): with the encoder's output fixed at mean
    # (5, -3) and sigma e^-2, the codes are there, and the prior's are not
    last = run.nets.encoder.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([5.0, -3.0, -4.0, -4.0]))
    z = draw_codes(run, 400, from_demos=True, rng=np.random.default_rng(0))
    assert np.abs(z.mean(0) - [5, -3]).max() < 0.05 and np.abs(z.std(0) - np.exp(-2)).max() < 0.03
    zp = draw_codes(run, 400, from_demos=False, rng=np.random.default_rng(0))
    assert np.abs(zp.mean(0)).max() < 0.2 and np.abs(zp.std(0) - 1).max() < 0.15
    assert demos["start"] == pytest.approx(list(run.task.train.positions[7][0]))
    pos = np.load(demos["npz"])["positions"]
    assert np.allclose(pos[:, 0], run.task.train.positions[7][0])
    assert main(["generate", str(out), "--samples", "2", "--start", "0.1,0.2", "--out", str(tmp_path / "at")]) == 0
    assert np.allclose(np.load(json.loads(capsys.readouterr().out)["npz"])["positions"][:, 0], [0.1, 0.2])


def test_resume_continues_iteration_count(tmp_path, capsys):
    rc, out = _train(tmp_path)
    assert rc == 0
    assert main(["train", "--resume", str(out), "--iterations", "5"]) == 0
    its = [json.loads(x)["iteration"] for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert its == [1, 2, 3, 4, 5]
    # a second plain train into the same directory is refused rather than overwriting it
    rc, _ = _train(tmp_path)
    assert rc == 2
    assert "--resume" in capsys.readouterr().err


@pytest.mark.parametrize("args, needle", [
    (["--set", "no_such_key=1"], "no_such_key"),
    (["--set", "clip=0"], "clip"),
    (["--set", "discriminator=foo"], "discriminator"),
    (["--env", "nowhere.npz"], "nowhere.npz"),
    (["--env", "maze"], "maze"),
])
def test_user_errors_exit_2_with_message(tmp_path, capsys, args, needle):
    rc, out = _train(tmp_path, *args)
    assert rc == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not (out / "checkpoints").exists()


def test_broken_demo_file_is_named(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    np.savez(bad, positions=np.zeros((10, 2)), lengths=np.array([4, 4]))   # lengths sum to 8, not 10
    rc, _ = _train(tmp_path, "--env", str(bad))
    assert rc == 2
    err = capsys.readouterr().err
    assert "bad.npz" in err and "lengths" in err


def test_custom_demos_train_and_eval_without_labels(tmp_path, capsys):
    rng = np.random.default_rng(0)
    trajs = [np.cumsum(rng.normal(0, 0.1, size=(int(rng.integers(12, 20)), 3)), axis=0) for _ in range(12)]
    path = tmp_path / "mine.npz"
    np.savez(path, positions=np.concatenate(trajs), lengths=np.array([len(t) for t in trajs]))
    rc, out = _train(tmp_path, "--env", str(path))
    assert rc == 0
    capsys.readouterr()
    assert main(["eval", str(out), "--no-figures"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["mode_coverage"] is None and res["silhouette"] is None
    assert np.isfinite(res["r_mse"]) and np.isfinite(res["s_mse"])


def test_demos_command_writes_loadable_file(tmp_path, capsys):
    from common.demos import load_demos
    out = tmp_path / "d.npz"
    assert main(["demos", "--env", "circle", "--out", str(out), "--per-mode", "3"]) == 0
    es = load_demos(out, min_length=5)
    assert es.num_trajectories == 9 and list(np.bincount(es.modes)) == [3, 3, 3]


def test_quick_evaluation_during_training_is_logged(tmp_path):
    rc, out = _train(tmp_path, "--set", "eval_every=3", "--set", "eval_quick=3")
    assert rc == 0
    last = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()][-1]
    assert last["iteration"] == 3 and last["eval/r_mse"] >= 0 and 0 <= last["eval/min_mode_share"] <= 1


def test_quick_evaluation_scores_as_eval_does(tmp_path):
    """The quick evaluation's precision and mode shares are eval's (eval_samples prior samples
    against eval_trajectories held-out ones, the same codes for a seed); its S-MSE and R-MSE take
    eval_quick held-out trajectories: all of them give eval's values exactly, fewer a mean over a
    subset that changes with the seed."""
    import dataclasses
    from learner.eval.evaluate import evaluate_run, quick_evaluation
    rc, out = _train(tmp_path, "--set", "eval_trajectories=12", "--set", "eval_samples=12")
    assert rc == 0
    run = load_run(out)
    full = evaluate_run(run, seed=5, log=lambda m: None)
    whole = quick_evaluation(dataclasses.replace(run, cfg=dataclasses.replace(run.cfg, eval_quick=12)), seed=5)
    for key in ("s_mse", "r_mse", "precision", "mode_coverage", "min_mode_share"):
        assert whole[key] == full[key], key
    assert whole["scored_trajectories"] == 12 and "clusters" not in whole and "interpolation" not in whole
    small = dataclasses.replace(run, cfg=dataclasses.replace(run.cfg, eval_quick=3))
    a, b = quick_evaluation(small, seed=5), quick_evaluation(small, seed=6)
    assert a["scored_trajectories"] == 3 and a["precision"] == full["precision"]
    assert a["mode_coverage"] == full["mode_coverage"]
    assert a["s_mse"] != b["s_mse"]       # another subset (and other codes) at another seed


def test_quick_evaluations_change_no_weight_and_report_their_cost(tmp_path, capsys):
    """The in-training evaluation reads the networks and draws from its own generator: a run with
    it ends with the same weights, bit for bit, as one without; the run logs what it cost."""
    import torch
    rc, plain = _train(tmp_path, name="plain")
    assert rc == 0
    capsys.readouterr()
    rc, evald = _train(tmp_path, "--set", "eval_every=1", "--set", "eval_quick=3", name="evald")
    assert rc == 0
    out = capsys.readouterr().out
    assert "quick evaluations: 3," in out and "% of this session" in out
    a = torch.load(plain / "checkpoints" / "ckpt_00000003.pt", weights_only=True)["learner"]
    b = torch.load(evald / "checkpoints" / "ckpt_00000003.pt", weights_only=True)["learner"]
    fa, fb = _flat(a), _flat(b)          # networks, optimizers, beta, version and every RNG state
    assert fa.keys() == fb.keys() and len(fa) > 20
    for k in fa:
        assert (torch.equal(fa[k], fb[k]) if isinstance(fa[k], torch.Tensor) else fa[k] == fb[k]), k
    logged = [json.loads(x) for x in (evald / "metrics.jsonl").read_text().splitlines()]
    assert all(m["eval/seconds"] > 0 for m in logged)


def _flat(tree, prefix=""):
    if isinstance(tree, dict):
        items = tree.items()
    elif isinstance(tree, (list, tuple)):
        items = enumerate(tree)
    else:
        return {prefix: tree}              # a tensor or a plain value
    out = {}
    for k, v in items:
        out.update(_flat(v, f"{prefix}.{k}"))
    return out


def _snapshot(d):
    return {p.relative_to(d): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_a_run_dir_with_only_a_config_is_a_run(tmp_path, capsys):
    """A crash before the first checkpoint leaves config.toml, expert.json, a partial metrics log
    and maybe a temp file: a new ``train`` into it is refused and changes nothing; ``--resume``
    removes the temp file and starts at iteration 0 with the saved config, the log not doubled."""
    rc, out = _train(tmp_path)
    assert rc == 0
    import shutil
    shutil.rmtree(out / "checkpoints")
    (out / "checkpoints").mkdir()
    (out / "checkpoints" / ".tmp_ckpt_00000002.pt.12345").write_bytes(b"half a file")
    before = _snapshot(out)
    capsys.readouterr()
    rc, _ = _train(tmp_path)
    err = capsys.readouterr().err
    assert rc == 2 and "already holds a run" in err and len(err.strip().splitlines()) == 1
    assert _snapshot(out) == before
    assert main(["train", "--resume", str(out), "--iterations", "3"]) == 0
    assert not (out / "checkpoints" / ".tmp_ckpt_00000002.pt.12345").exists()
    its = [json.loads(x)["iteration"] for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert its == [1, 2, 3]


@pytest.mark.parametrize("flag", [["--env", "traffic"], ["--seed", "4"], ["--model", "gail"], ["--out", "x"],
                                  ["--config", "c.toml"], ["--no-manifold"]])
def test_resume_with_a_conflicting_flag_is_an_error_naming_it(tmp_path, capsys, flag):
    rc, out = _train(tmp_path)
    assert rc == 0
    before = _snapshot(out)
    capsys.readouterr()
    assert main(["train", "--resume", str(out), *flag]) == 2
    err = capsys.readouterr().err
    assert flag[0] in err and len(err.strip().splitlines()) == 1
    assert _snapshot(out) == before


def test_generate_refuses_to_overwrite_without_force(tmp_path, capsys):
    rc, out = _train(tmp_path)
    assert rc == 0
    demo = tmp_path / "mine"
    demo.with_suffix(".npz").write_bytes(b"my precious demonstrations")
    assert main(["generate", str(out), "--z", "0,0", "--out", str(demo)]) == 2
    assert demo.with_suffix(".npz").read_bytes() == b"my precious demonstrations"
    assert "--force" in capsys.readouterr().err
    assert main(["generate", str(out), "--z", "0,0", "--out", str(demo), "--force"]) == 0
    assert np.load(demo.with_suffix(".npz"))["positions"].shape[0] == 1


def test_a_second_sigterm_stops_a_long_iteration_at_once(tmp_path):
    """The first SIGTERM asks for a stop after the iteration; during a very long iteration a
    second one ends the run at once (nothing half-done is saved)."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "long"
    proc = subprocess.Popen([sys.executable, "-m", "learner.tools.cli", "train", "--runtime", "inline", "--out", str(out),
                             "--iterations", "2", "--set", "demos_per_mode=8", "--set", "actors=8",
                             "--set", "horizon=100000", "--metrics-port", "-1"],
                            cwd=root, env=dict(os.environ, PYTHONUNBUFFERED="1"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        for line in proc.stdout:               # wait until the first (very long) iteration runs
            if line.startswith("task circle"):
                break
        time.sleep(2.0)
        proc.send_signal(signal.SIGTERM)
        time.sleep(1.0)
        assert proc.poll() is None             # the first one only asks
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=20)
        assert time.monotonic() - t0 < 10
        assert proc.returncode == 0 and "interrupted" in rest
        assert not (out / "checkpoints").exists() or not any((out / "checkpoints").glob("ckpt_*.pt"))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_run_on_a_relative_npz_works_from_any_directory(tmp_path, capsys, monkeypatch):
    data = tmp_path / "data"
    data.mkdir()
    monkeypatch.chdir(tmp_path)
    assert main(["demos", "--env", "circle", "--per-mode", "4", "--out", "data/train.npz"]) == 0
    assert main(["train", "--env", "data/train.npz", "--out", "runs/mine", "--iterations", "2", *TINY]) == 0
    saved = (tmp_path / "runs" / "mine" / "config.toml").read_text()
    assert f'env = "{data / "train.npz"}"' in saved          # stored resolved, not as typed
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    capsys.readouterr()
    assert main(["eval", str(tmp_path / "runs" / "mine"), "--no-figures"]) == 0
    assert json.loads(capsys.readouterr().out)["iteration"] == 2
    assert main(["generate", str(tmp_path / "runs" / "mine"), "--samples", "2", "--length", "5"]) == 0
    assert main(["train", "--resume", str(tmp_path / "runs" / "mine"), "--iterations", "3"]) == 0
    # a moved file: one clear line naming it
    (data / "train.npz").rename(data / "moved.npz")
    capsys.readouterr()
    assert main(["eval", str(tmp_path / "runs" / "mine"), "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert str(data / "train.npz") in err and len(err.strip().splitlines()) == 1


def test_eval_on_unlabeled_data_reports_clusters(tmp_path, capsys):
    from learner.data.task import generate_experts
    es = generate_experts("circle", 8, 3)
    pos = np.concatenate(es.positions)
    np.savez(tmp_path / "mine.npz", positions=pos, lengths=np.array([len(p) for p in es.positions]))
    out = tmp_path / "run"
    assert main(["train", "--env", str(tmp_path / "mine.npz"), "--out", str(out), "--iterations", "2", *TINY,
                 "--set", "heldout_fraction=0.5", "--set", "eval_trajectories=12"]) == 0
    capsys.readouterr()
    assert main(["eval", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["mode_coverage"] is None
    c = res["clusters"]
    from learner.data.task import heldout_split
    _, held = heldout_split(24, load_run(out).cfg, "x")
    truth = np.bincount(es.modes[held], minlength=3)          # the labels eval never saw
    assert c["k"] == 3 and sorted(c["heldout_per_cluster"]) == sorted(truth.tolist())
    groups = {}
    for mode, cl in zip(es.modes[held], c["heldout_cluster"]):
        groups.setdefault(int(mode), set()).add(cl)
    assert all(len(v) == 1 for v in groups.values()) and len({min(v) for v in groups.values()}) == 3
    assert sum(c["share"]) == pytest.approx(1.0) and len(c["precision_by_cluster"]) == 3
    assert (out / "fig_clusters.png").is_file()


def test_every_metric_is_also_a_tensorboard_event(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    rc, out = _train(tmp_path, "--env", "traffic")
    assert rc == 0
    logged = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    acc = EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"loss/ppo", "disc/acc_expert", "reward/mean", "throughput/steps_per_s"} <= tags
    ev = acc.Scalars("loss/ppo")
    assert [e.step for e in ev] == [1, 2, 3]
    np.testing.assert_allclose([e.value for e in ev], [m["loss/ppo"] for m in logged], rtol=1e-6)
    # a resumed run continues the curve without duplicating the steps it redoes
    assert main(["train", "--resume", str(out), "--iterations", "4"]) == 0
    acc = EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    assert [e.step for e in acc.Scalars("loss/ppo")] == [1, 2, 3, 4]


def test_tensorboard_off(tmp_path):
    rc, out = _train(tmp_path, "--env", "traffic", "--set", "tensorboard=false")
    assert rc == 0 and not (out / "tensorboard").exists()


def test_until_stops_once_the_bars_hold_twice(tmp_path, capsys):
    rc, out = _train(tmp_path, "--env", "circle", "--until", "precision=0,s_mse=1", "--set", "eval_every=1",
                     "--set", "eval_quick=4", "--iterations", "6")
    assert rc == 0
    its = [json.loads(x)["iteration"] for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert its == [1, 2]                       # met at 1 and at 2: stopped, checkpointed
    assert (out / "checkpoints" / "ckpt_00000002.pt").is_file()
    assert "met at two evaluations in a row" in capsys.readouterr().out
    # a bar that is not met: every iteration runs
    rc, out2 = _train(tmp_path, "--env", "circle", "--until", "s_mse=1e-12", "--set", "eval_every=1",
                      "--set", "eval_quick=4", name="run2")
    assert rc == 0 and len((out2 / "metrics.jsonl").read_text().splitlines()) == 3


def test_the_quality_curve_figure_comes_from_the_in_training_evaluations(tmp_path, capsys):
    rc, out = _train(tmp_path, "--set", "eval_every=1", "--set", "eval_quick=3")
    assert rc == 0
    from learner.eval.evaluate import quality_curve
    rows = quality_curve(out)
    assert [r["iteration"] for r in rows] == [1, 2, 3] and all(0 <= r["precision"] <= 1 for r in rows)
    capsys.readouterr()
    assert main(["eval", str(out), "--samples", "3", "--trajectories", "3"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert "fig_quality_curve.png" in res["figures"] and (out / "fig_quality_curve.png").stat().st_size > 1000
    rc, plain = _train(tmp_path, "--set", "eval_every=0", name="plain")
    assert quality_curve(plain) == []


def test_a_change_in_one_evaluation_part_moves_no_number_of_another(tmp_path, capsys, monkeypatch):
    """Each part of eval draws from its own stream: making the reconstructions draw more random
    numbers leaves the prior samples' scores (S-MSE, precision, mode shares) as they were."""
    rc, out = _train(tmp_path)
    assert rc == 0
    from learner.eval import evaluate as ev
    run = ev.load_run(out)
    before = ev.evaluate_run(run, trajectories=6, samples=6, log=lambda m: None)
    real = ev.posterior_codes

    def greedy(nets, arrays, traj, rng):
        rng.standard_normal(1000)                  # a part that now draws more
        return real(nets, arrays, traj, rng)
    monkeypatch.setattr(ev, "posterior_codes", greedy)
    after = ev.evaluate_run(run, trajectories=6, samples=6, log=lambda m: None)
    for key in ("s_mse", "precision", "mode_coverage"):
        assert after[key] == before[key], key
    assert after["r_mse"] != before["r_mse"]        # the reconstructions' own numbers did move


_GAP_SCRIPT = """
import os, signal, sys, time
import learner.tools.reproduce as rp
real = rp.train
def train(*a, **k):
    out = real(*a, **k)
    os.kill(os.getpid(), getattr(signal, sys.argv[1]))   # between the training and its evaluation
    time.sleep(60)                                       # only the signal ends this wait early
    return out
rp.train = train
from learner.tools.cli import main
sys.exit(main(sys.argv[2:]))
"""


@pytest.mark.parametrize("sig,runtime", [("SIGINT", "inline"), ("SIGTERM", "ray")])
def test_reproduce_stops_on_a_signal_between_two_runs(tmp_path, sig, runtime):
    """A reproduce started in the background by a script inherits SIGINT ignored, and a local Ray
    start leaves Ray's SIGTERM handler (sys.exit) behind it: either signal, sent between a
    training and the next step, must still end reproduce as an interruption it can resume from."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "repro"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("RAY_ADDRESS", None)
    args = ["reproduce", "--env", "circle", "--seeds", "1", "--models", "gail", "--runtime", runtime,
            "--out", str(out), "--set", "iterations=2", "--set", "demos_per_mode=8", "--set", "actors=2",
            "--set", "horizon=16", "--set", "minibatch=16", "--set", "disc_minibatch=16",
            "--set", "eval_trajectories=6", "--set", "eval_samples=4", "--set", "metrics_port=-1"]
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", _GAP_SCRIPT, sig, *args], cwd=root, env=env, capture_output=True,
                          text=True, timeout=240, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    assert proc.returncode == 130, (proc.returncode, proc.stderr[-2000:])
    assert "reproduce interrupted; rerun the same command to continue" in proc.stderr
    assert time.monotonic() - t0 < 55                     # the 60 s wait was cut short
    assert list((out / "gail-seed0" / "checkpoints").glob("ckpt_*.pt"))   # the training is kept
    assert not (out / "gail-seed0" / "eval.json").exists()


def test_stop_signals_restores_the_handlers_it_replaced():
    import signal
    from learner.tools.cli import stop_signals
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with stop_signals():
        assert signal.getsignal(signal.SIGINT) is signal.getsignal(signal.SIGTERM) is not signal.default_int_handler
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGTERM)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
