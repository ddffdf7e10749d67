"""Every user error is one line on stderr and exit code 2, and leaves the run directory and the
demonstration files exactly as they were (table-driven over the bad inputs users have hit)."""

from __future__ import annotations

import shutil
import zipfile

import numpy as np
import pytest
import torch

from conftest import pendulum_demos
from learner.tools.cli import main

TINY = ["--runtime", "inline", "--metrics-port", "-1", "--set", "demos_per_mode=4", "--set", "actors=2",
        "--set", "horizon=8", "--set", "minibatch=8", "--set", "disc_minibatch=8", "--set", "eval_trajectories=3",
        "--set", "eval_samples=2"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A trained circle run, a traffic run, a run on a user's demo file, and the files the cases use."""
    root = tmp_path_factory.mktemp("bad")
    for env, name in (("circle", "circle"), ("traffic", "traffic")):
        assert main(["train", "--env", env, "--out", str(root / name), "--iterations", "2", *TINY]) == 0
    assert main(["demos", "--env", "circle", "--per-mode", "4", "--out", str(root / "mine.npz")]) == 0
    assert main(["train", "--env", str(root / "mine.npz"), "--out", str(root / "mine-run"), "--iterations", "1",
                 *TINY]) == 0
    # files for the cases
    pos = np.zeros((20, 2))
    pos[7] = [1e308, -1e308]
    np.savez(root / "huge.npz", positions=pos, lengths=np.array([10, 10]))
    (root / "notzip.npz").write_bytes(b"\x93NUMPY this is a .npy header, not a zip")
    with zipfile.ZipFile(root / "bomb.npz", "w", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("positions.npy", "w") as fh:
            np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (40_000_000, 1)})
            chunk = np.zeros(1_000_000).tobytes()
            for _ in range(40):
                fh.write(chunk)
    assert (root / "bomb.npz").stat().st_size < 2_000_000
    (root / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition\n")
    np.savez(root / "broken_amass.npz", trans=np.zeros((5, 3)))
    deep = "[" + ".".join(f"t{i}" for i in range(3000)) + "]\nclip = 0.1\n"
    (root / "deep.toml").write_text(deep)
    (root / "a_file").write_text("not a directory")
    # a checkpoint with its learner state missing, under a higher iteration than the real ones
    broken_run = root / "broken-run"
    shutil.copytree(root / "circle", broken_run)
    good = torch.load(sorted((broken_run / "checkpoints").glob("ckpt_*.pt"))[-1], weights_only=True)
    torch.save({k: v for k, v in good.items() if k != "learner"}, broken_run / "checkpoints" / "ckpt_00000009.pt")
    # a circle run whose newest checkpoint came from the traffic run
    mixed = root / "mixed-run"
    shutil.copytree(root / "circle", mixed)
    shutil.copy(sorted((root / "traffic" / "checkpoints").glob("ckpt_*.pt"))[-1],
                mixed / "checkpoints" / "ckpt_00000009.pt")
    # runs whose every checkpoint is truncated, or a pickle that holds code
    for name in ("truncated-run", "code-run"):
        shutil.copytree(root / "circle", root / name)
        ckpts = sorted((root / name / "checkpoints").glob("ckpt_*.pt"))
        for c in ckpts:
            if name == "truncated-run":
                c.write_bytes(c.read_bytes()[:2000])
            else:
                torch.save({"format": "mmgail-checkpoint-v1", "iteration": 1, "code": zipfile.ZipInfo("x")}, c)
    # the user's demo file changed after training
    changed = root / "changed-run"
    shutil.copytree(root / "mine-run", changed)
    return root


def _cases(r):
    c = str(r / "circle")
    return {
        "seed 1e20": ["train", "--out", str(r / "new1"), *TINY, "--set", "seed=1e20"],
        "seed 2**40": ["train", "--out", str(r / "new1"), *TINY, "--set", f"seed={2**40}"],
        "window 1000": ["train", "--out", str(r / "new2"), *TINY, "--set", "window=1000"],
        "start_from_code on circle": ["train", "--out", str(r / "new2"), *TINY, "--set", "start_from_code=true"],
        "window longer than the demos": ["train", "--out", str(r / "new2"), *TINY, "--set", "window=600"],
        "horizon 1e8": ["train", "--out", str(r / "new3"), *TINY, "--set", "horizon=100000000"],
        "batch beyond memory": ["train", "--out", str(r / "new3"), *TINY, "--set", "horizon=100000",
                                "--set", "actors=1000"],
        "TOML nested 3000 deep": ["train", "--out", str(r / "new4"), "--config", str(r / "deep.toml"), *TINY],
        "positions +-1e308": ["train", "--env", str(r / "huge.npz"), "--out", str(r / "new5"), *TINY],
        "non-zip .npz": ["train", "--env", str(r / "notzip.npz"), "--out", str(r / "new6"), *TINY],
        "decompression bomb": ["train", "--env", str(r / "bomb.npz"), "--out", str(r / "new7"), *TINY],
        "broken BVH": ["train", "--env", "motion", "--out", str(r / "new8"), *TINY,
                       "--set", f"motion_source={r / 'broken.bvh'}"],
        "broken AMASS": ["train", "--env", "motion", "--out", str(r / "new9"), *TINY,
                         "--set", f"motion_source={r / 'broken_amass.npz'}"],
        "--out is a file": ["train", "--out", str(r / "a_file"), *TINY],
        "--out under a file": ["train", "--out", str(r / "a_file" / "run"), *TINY],
        "--out holds a run": ["train", "--out", c, *TINY],
        "--resume with --env": ["train", "--resume", c, "--env", "traffic"],
        "--until an unknown metric": ["train", "--out", str(r / "new10"), *TINY, "--until", "accuracy=0.9",
                                      "--set", "eval_every=5"],
        "--until precision 1.5": ["train", "--out", str(r / "new10"), *TINY, "--until", "precision=1.5",
                                  "--set", "eval_every=5"],
        "--until without eval_every": ["train", "--out", str(r / "new10"), *TINY, "--until", "precision=0.9",
                                       "--set", "eval_every=0"],
        "--z nan": ["generate", c, "--z", "nan,0"],
        "--z inf": ["generate", c, "--z", "inf,0"],
        "--z 1e999": ["generate", c, "--z", "1e999,0"],
        "--z 1,,2": ["generate", c, "--z", "1,,2"],
        "--z wrong size": ["generate", c, "--z", "1,2,3"],
        "--length 1e11": ["generate", c, "--z", "0,0", "--length", "100000000000"],
        "--steps 1": ["generate", c, "--interpolate", "0,0", "1,1", "--steps", "1"],
        "generate over a demo file": ["generate", c, "--z", "0,0", "--out", str(r / "mine")],
        "generate --samples 0": ["generate", c, "--samples", "0"],
        "generate --z with --from-demos": ["generate", c, "--z", "0,0", "--from-demos"],
        "generate --start outside the region": ["generate", c, "--start", "1e6,0"],
        "generate --start wrong size": ["generate", c, "--start", "0,0,0"],
        "generate --start nan": ["generate", c, "--start", "nan,0"],
        "generate --start-demo out of range": ["generate", c, "--start-demo", "100000"],
        "generate --start and --start-demo": ["generate", c, "--start", "0,0", "--start-demo", "0"],
        "eval --trajectories -3": ["eval", c, "--trajectories", "-3"],
        "eval --samples 0": ["eval", c, "--samples", "0"],
        "eval: checkpoint missing fields": ["eval", str(r / "broken-run")],
        "eval: newest checkpoint from another task": ["eval", str(r / "mixed-run")],
        "eval: demo file changed": ["eval", str(r / "changed-run")],
        "eval: not a run": ["eval", str(r / "nowhere")],
        "eval: every checkpoint truncated": ["eval", str(r / "truncated-run")],
        "eval: a checkpoint that holds code": ["eval", str(r / "code-run")],
        "generate: every checkpoint truncated": ["generate", str(r / "truncated-run")],
    }


CASE_NAMES = list(_cases(__import__("pathlib").Path("/x")))
ABOUT = {  # a word of each case's message, so that the one line is about the case
    'seed 1e20': 'seed=',
    'seed 2**40': 'seed=',
    'window 1000': 'window=1000',
    'window longer than the demos': 'window=600',
    'horizon 1e8': 'horizon=',
    'batch beyond memory': 'steps per iteration',
    'TOML nested 3000 deep': 'nested',
    'positions +-1e308': "'positions'",
    'non-zip .npz': 'not an .npz',
    'decompression bomb': 'inflate',
    'broken BVH': 'broken.bvh',
    'broken AMASS': "'poses'",
    '--out is a file': 'is a file',
    '--out under a file': 'cannot be made',
    '--out holds a run': 'already holds a run',
    '--resume with --env': '--env',
    '--until an unknown metric': "'accuracy=0.9'",
    '--until precision 1.5': 'can never be met',
    '--until without eval_every': 'eval_every',
    '--z nan': "--z 'nan",
    '--z inf': "--z 'inf",
    '--z 1e999': "--z '1e999",
    '--z 1,,2': 'empty value',
    '--z wrong size': 'latent dimension',
    '--length 1e11': '--length',
    '--steps 1': '--steps 1',
    'generate over a demo file': '--force',
    'generate --samples 0': '--samples 0',
    'generate --z with --from-demos': '--from-demos',
    'generate --start outside the region': 'valid region',
    'generate --start wrong size': '--start has 3',
    'generate --start nan': "--start 'nan",
    'generate --start-demo out of range': '--start-demo 100000',
    'generate --start and --start-demo': 'not both',
    'start_from_code on circle': "start_from_code: circle's episodes",
    'eval --trajectories -3': '--trajectories -3',
    'eval --samples 0': '--samples 0',
    'eval: checkpoint missing fields': 'malformed field',
    'eval: newest checkpoint from another task': 'does not belong',
    'eval: demo file changed': 'training demonstrations',
    'eval: not a run': 'no such run',
    'eval: every checkpoint truncated': 'truncated',
    'eval: a checkpoint that holds code': 'not a plain weights file',
    'generate: every checkpoint truncated': 'truncated',
}


def test_every_case_says_what_its_message_is_about():
    assert set(ABOUT) == set(CASE_NAMES)


def _snapshot(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("case", CASE_NAMES)
def test_bad_input_is_one_line_exit_2_and_changes_nothing(world, case, capsys):
    argv = _cases(world)[case]
    if case == "eval: demo file changed":
        mine = world / "mine.npz"
        original = mine.read_bytes()
        data = dict(np.load(mine))
        data["positions"] = data["positions"] + 0.01
        np.savez(mine, **data)
    try:
        before = _snapshot(world)
        capsys.readouterr()
        rc = main(argv)
        out, err = capsys.readouterr()
        lines = [line for line in err.splitlines() if line.strip() and not line.startswith(("evaluating ", "warning"))]
        assert rc == 2, (case, err[-2000:])
        assert len(lines) == 1 and lines[0].startswith(f"mmgail {argv[0]}: error: "), (case, err[-2000:])
        assert ABOUT[case] in lines[0], (case, lines[0])
        assert "Traceback" not in err
        assert _snapshot(world) == before, case
    finally:
        if case == "eval: demo file changed":
            mine.write_bytes(original)


# ---------------------------------------------------------------------------------------------
# Gymnasium tasks and their demonstrations
# ---------------------------------------------------------------------------------------------

GYM_TINY = ["--runtime", "inline", "--metrics-port", "-1", "--set", "horizon=16", "--set", "compile=off",
            "--set", "actors=2", "--set", "minibatch=16", "--set", "disc_minibatch=16", "--set", "sia_pairs=4",
            "--set", "vae_windows=4", "--set", "mmd_windows=8"]
NAN_ID = "MmgailBadInputNaN-v0"


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.mark.parametrize("case", ["missing", "nan", "short", "empty", "spaces", "corrective", "discrete",
                                  "unknown_id", "no_demos"])
def test_bad_gym_inputs_end_with_one_line_and_write_nothing(case, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    demos = pendulum_demos(tmp_path / "ok.npz", episodes=4, steps=10)
    d = dict(np.load(demos))
    env, extra = "gym:Pendulum-v1", []
    if case == "missing":
        path, want = "no-such-dataset-v0", "not found"
    elif case == "nan":
        d["observations"] = d["observations"].copy()
        d["observations"][13, 1] = np.nan
        path, want = tmp_path / "nan.npz", "non-finite"
    elif case == "short":
        d["lengths"] = np.array([2, 20, 11, 11])
        path, want = tmp_path / "short.npz", "fewer than min_length"
    elif case == "empty":
        d = {"observations": np.zeros((0, 3)), "actions": np.zeros((0, 1)), "lengths": np.zeros(0, int)}
        path, want = tmp_path / "empty.npz", "lengths"
    elif case == "spaces":
        env, path, want = "gym:MountainCarContinuous-v0", demos, "the environment"
    elif case == "corrective":
        path, extra, want = demos, ["--set", "corrective_coef=0.2"], "corrective_coef"
    elif case == "discrete":
        env, path, want = "gym:CartPole-v1", demos, "Discrete"
    elif case == "unknown_id":
        env, path, want = "gym:NoSuchEnvAtAll-v3", demos, "no such Gymnasium environment"
    else:
        path, want = None, "needs demonstrations"
    if case in ("nan", "short", "empty"):
        np.savez(path, **d)
    run = tmp_path / "run"
    argv = ["train", "--env", env, "--iterations", "1", "--out", str(run), *GYM_TINY, *extra]
    if path is not None:
        argv += ["--demos", str(path)]
    assert main(argv) == 2
    assert want in _one_line(capsys)
    assert not run.exists()


def test_an_environment_that_returns_nan_stops_training_with_one_line(tmp_path, capsys):
    import gymnasium as gym

    class NanAfterThree(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return np.zeros(3, np.float32), {}

        def step(self, action):
            self.t += 1
            obs = np.full(3, np.nan if self.t >= 3 else 0.1, np.float32)
            return obs, 0.0, False, False, {}
    if NAN_ID not in gym.registry:
        gym.register(NAN_ID, entry_point=NanAfterThree, max_episode_steps=20)
    demos = pendulum_demos(tmp_path / "p.npz", episodes=4, steps=10)
    run = tmp_path / "nan"
    assert main(["train", "--env", f"gym:{NAN_ID}", "--demos", str(demos), "--iterations", "2", "--out", str(run),
                 *GYM_TINY]) == 2
    line = _one_line(capsys)
    assert "non-finite observation" in line and NAN_ID in line
    assert not list(run.glob("checkpoints/*.pt"))


def test_a_fresh_process_prints_one_line_for_a_missing_dataset(tmp_path):
    """In a new process the simulator packages are imported for the first time (gymnasium_robotics
    prints a note on import): the error is still the only line on stderr."""
    import os
    import subprocess
    import sys
    env = {**os.environ, "MINARI_DATASETS_PATH": str(tmp_path / "none")}
    p = subprocess.run([sys.executable, "-m", "learner.tools.cli", "train", "--env", "maze3", "--demos", "nope-v0",
                        "--out", str(tmp_path / "run"), "--metrics-port", "-1"],
                       capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [p.stderr.strip()] and "'nope-v0' not found" in p.stderr
    assert not (tmp_path / "run").exists()
