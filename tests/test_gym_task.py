"""The Gymnasium path end to end on tiny budgets: tasks gym:ID and maze3, Minari and .npz
demonstrations, time-limit ends bootstrapped, evaluation and generation in the simulator, and
the bad inputs that must end with one line and exit 2 before anything is written."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import pendulum_demos
from learner.tools.cli import main
from learner.eval import gym_eval

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("minari")

TINY = ["--runtime", "inline", "--metrics-port", "-1", "--set", "horizon=16", "--set", "compile=off",
        "--set", "actors=2", "--set", "minibatch=16", "--set", "disc_minibatch=16", "--set", "sia_pairs=4",
        "--set", "vae_windows=4", "--set", "mmd_windows=8"]


@pytest.fixture(autouse=True)
def _datasets(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))


def _pendulum_npz(path: Path, episodes: int = 6, steps: int = 20, seed: int = 0) -> Path:
    return pendulum_demos(path, episodes=episodes, steps=steps, seed=seed)


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_gym_env_from_an_npz_trains_evaluates_and_generates(tmp_path, capsys):
    demos = _pendulum_npz(tmp_path / "pend.npz")
    run = tmp_path / "run"
    assert main(["train", "--env", "gym:Pendulum-v1", "--demos", str(demos), "--iterations", "2", "--out", str(run),
                 "--set", "max_steps=12", "--set", "heldout_fraction=0.34", *TINY]) == 0
    capsys.readouterr()
    assert main(["eval", str(run), "--samples", "4", "--no-figures"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["environment"] == "Pendulum-v1" and res["samples"] == 4
    assert res["r_mse"] >= 0 and res["s_mse"] >= 0 and 0 <= res["precision"] <= 1
    assert set(res["mode_coverage"]) == {"a", "b", "none"}      # labelled by the nearest held-out demo
    assert res["mode_rule"] == "nearest held-out demonstration"
    assert main(["generate", str(run), "--samples", "3"]) == 0
    info = json.loads(capsys.readouterr().out)
    g = np.load(info["npz"])
    assert g["observations"].shape[0] == 3 and g["observations"].shape[2] == 3 and g["actions"].shape[2] == 1
    assert g["positions"].shape == g["observations"].shape      # no position defined: the whole observation
    assert list(g["lengths"]) == [12, 12, 12]                   # Pendulum only ends by its time limit


def test_maze3_trains_and_reports_routes_success_and_positions(tmp_path, capsys, monkeypatch):
    run = tmp_path / "maze"
    assert main(["train", "--env", "maze3", "--iterations", "2", "--out", str(run), "--set", "demos_per_mode=2",
                 "--set", "eval_trajectories=3", *TINY]) == 0
    capsys.readouterr()
    calls = []
    real = gym_eval.rollout_gym

    def spy(nets, spec, z, **kw):
        calls.append((np.array(z), kw.get("seeds")))
        return real(nets, spec, z, **kw)
    monkeypatch.setattr(gym_eval, "rollout_gym", spy)
    assert main(["eval", str(run), "--samples", "5"]) == 0
    res = json.loads(capsys.readouterr().out)
    # code transfer: the reconstructions' first code of each held-out trajectory, from fresh resets
    rec = [c for c in calls if c[1] is not None and len(c[0]) == 3 * gym_eval.RECONSTRUCTIONS]
    tra = [c for c in calls if c[1] is None and len(c[0]) == 3]
    assert len(rec) == 1 and len(tra) == 1
    np.testing.assert_array_equal(tra[0][0], rec[0][0][::gym_eval.RECONSTRUCTIONS])
    ct = res["code_transfer"]
    assert ct["rollouts"] == 3 and ct["starts"] == "fresh resets"
    assert ct["mode_agreement"] * 3 == pytest.approx(round(ct["mode_agreement"] * 3))
    assert set(res["mode_coverage"]) == {"top", "middle", "bottom", "none"}
    assert sum(res["mode_coverage"].values()) == pytest.approx(1.0)
    assert res["heldout_label_agreement"] == 1.0        # the route labeller agrees with the recorded routes
    assert res["precision_rule"] == "path distance <= 0.25" and 0 <= res["success"] <= 1
    assert res["reconstruction_starts"] == "recorded reset seeds"
    # a held-out window's code rolled out: the share that keeps its recorded route (12 rollouts)
    assert res["reconstruction_mode_agreement"] * 12 == pytest.approx(round(res["reconstruction_mode_agreement"] * 12))
    assert {"fig_prior_samples.png", "fig_heldout.png"} <= {Path(f).name for f in res["figures"]}
    pairs = res["interpolation_pairs"]      # every pair of routes, on progress (no task feature)
    assert [(p["from"], p["to"]) for p in pairs] == [("top", "middle"), ("top", "bottom"), ("middle", "bottom")]
    for p in pairs:
        assert len(p["progress"]) == len(p["modes"]) == len(p["success"]) == 11
        assert p["progress"][0] == 0.0 and p["progress"][-1] == 1.0 and (run / p["figure"]).is_file()
    assert res["interpolation_summary"]["measured_on"] == ["progress"] * 3
    assert main(["generate", str(run), "--samples", "4", "--length", "40"]) == 0
    info = json.loads(capsys.readouterr().out)
    g = np.load(info["npz"])
    assert g["positions"].shape[0] == 4 and g["positions"].shape[2] == 2 and g["observations"].shape[2] == 8
    for p, n in zip(g["positions"], g["lengths"]):
        assert np.all(np.isfinite(p[: n + 1])) and np.all(np.isnan(p[n + 1:]))
    # positions are the point's x, y: columns 4, 5 of the flattened observation
    np.testing.assert_array_equal(g["positions"][0, :5], g["observations"][0, :5, 4:6])


def test_minari_dataset_alone_rebuilds_its_environment(tmp_path, capsys):
    assert main(["demos", "--env", "maze3", "--per-mode", "2", "--out", "maze3-t-v0"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes"] == 6
    from learner.data.minari_io import read_minari
    rec = read_minari("maze3-t-v0")
    assert list(rec.modes) == [0, 0, 1, 1, 2, 2] and rec.mode_names == ("top", "middle", "bottom")
    run = tmp_path / "fromdata"
    assert main(["train", "--demos", "maze3-t-v0", "--iterations", "1", "--out", str(run), *TINY]) == 0
    cfg = (run / "config.toml").read_text()
    assert 'env = "gym"' in cfg and 'demos = "maze3-t-v0"' in cfg
    # the same id again is refused before anything is recorded, and the dataset is untouched
    before = sorted(p.stat().st_mtime_ns for p in (tmp_path / "datasets").rglob("*") if p.is_file())
    assert main(["demos", "--env", "maze3", "--per-mode", "2", "--out", "maze3-t-v0"]) == 2
    assert "already exists" in _err(capsys)
    assert sorted(p.stat().st_mtime_ns for p in (tmp_path / "datasets").rglob("*") if p.is_file()) == before


def test_truncated_ends_carry_their_final_observation_and_are_bootstrapped(tmp_path):
    from actors.worker import EpisodeRules, RolloutWorker
    from common.config import TrainConfig
    from common.expert_arrays import build_expert_arrays
    from tests.learner_helper import Learner
    from learner.algo.batch import RolloutBatch
    from learner.data.task import load_task
    demos = _pendulum_npz(tmp_path / "p.npz")
    cfg = TrainConfig.load(None, ["env=gym:Pendulum-v1", f"demos={demos}", "max_steps=5", "actors=3", "horizon=12",
                                  "minibatch=12", "disc_minibatch=12", "sia_pairs=4", "vae_windows=4",
                                  "mmd_windows=8", "metrics_port=-1", "compile=off"])
    task = load_task(cfg, log=lambda m: None)
    expert = build_expert_arrays(task.train, window=cfg.window, history=1)
    learner = Learner(cfg, task.spec, expert)
    worker = RolloutWorker(spec=task.spec, expert=expert, num_envs=3, latent_dim=cfg.latent_dim, actor_index=0,
                           seed=1)
    worker.set_weights(learner.actor_weights(), 0)
    parts = worker.rollout_split(12, 3)
    for r in parts:            # every 5th step ends by the time limit: rows 4 and 9
        assert r.truncated[:, 0].tolist() == [t in (4, 9) for t in range(12)]
        assert r.final_obs.shape == (2, 3) and (r.dones == r.truncated).all()
    # the final observation is the one the environment returned, not the next episode's first
    assert not np.allclose(parts[0].final_obs[0], parts[0].obs[5, 0])
    b = RolloutBatch.stack(parts[::-1], task.spec, expert)        # actor order restored, rows in (t, b) order
    assert b.truncated is not None and int(b.truncated.sum()) == 6
    want = np.concatenate([parts[a].final_obs[k:k + 1] for k in range(2) for a in range(3)])
    np.testing.assert_array_equal(b.final_obs.numpy(), want)
    # GAE sees V(final) at exactly those steps
    seen = {}

    def spy(module, inputs, output):
        if len(inputs[0]) == 6:
            seen["final"] = inputs[0].clone()
    handle = learner.nets.value.register_forward_hook(spy)
    learner.update(parts)
    handle.remove()
    torch.testing.assert_close(seen["final"], torch.from_numpy(want))


def test_reproduce_runs_the_comparison_models_on_maze3(tmp_path):
    from learner.tools import reproduce as rp
    sets = list(TINY[5::2]) + [   # the --set values of TINY
        "demos_per_mode=2", "eval_trajectories=3", "eval_samples=3", "iterations=1", "bc_iterations=3",
        "cvae_bc_iterations=2", "cvae_bc_trajectories=2", "metrics_port=-1"]
    res = rp.reproduce(env="maze3", seeds=1, out=tmp_path / "rep", sets=sets, runtime="inline", address=None,
                       models=("bc", "cvae-bc", "gail", "infogail"), log=lambda m: None)
    for model in ("bc", "cvae-bc", "gail", "infogail"):
        s = res["summary"][model]
        assert 0 <= s["precision"] <= 1 and 0 <= s["success"] <= 1 and s["s_mse_x1e3"] > 0, model
    assert res["summary"]["bc"]["r_mse_x1e3"] is None and res["summary"]["cvae-bc"]["r_mse_x1e3"] > 0
    assert "prior samples in the environment" in (tmp_path / "rep" / "tables.md").read_text()


def test_bootstrap_terminations_reports_every_end_for_bootstrapping():
    """An environment that terminates every 3 steps: by default its ends are terminal (no final
    observations sent); with bootstrap_terminations every end carries its final observation."""
    import gymnasium as gym

    from actors.worker import EpisodeRules, RolloutWorker
    from common.expert_arrays import build_expert_arrays
    from common.gym_env import probe_gym_spec
    from common.demos import ExpertSet

    class EndsEveryThree(gym.Env):
        observation_space = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return np.zeros(2, np.float32), {}

        def step(self, action):
            self.t += 1
            return np.full(2, self.t, np.float32), 0.0, self.t == 3, False, {}
    env_id = "MmgailEndsEveryThree-v0"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=EndsEveryThree, max_episode_steps=50)
    spec = probe_gym_spec(name=f"gym:{env_id}", env_id=env_id)
    obs = tuple(np.arange(8, dtype=float)[:, None].repeat(2, 1) for _ in range(3))
    es = ExpertSet(positions=obs, actions=tuple(np.zeros((7, 1)) for _ in range(3)), modes=None, mode_names=None,
                   env=spec.name, source="t", observations=obs)
    x = build_expert_arrays(es, window=2, history=1)
    from common.config import TrainConfig
    from learner.algo.state import build_nets
    nets = build_nets(TrainConfig(window=2, metrics_port=-1), spec, x)
    weights = {k: v.detach().numpy() for k, v in nets.state_dict().items()}
    for boot, want in ((False, 0), (True, 3)):
        w = RolloutWorker(spec=spec, expert=x, num_envs=1, latent_dim=2, actor_index=0, seed=0,
                          rules=EpisodeRules(bootstrap_terminations=boot))
        w.set_weights(weights, 0)
        r = w.rollout(9)
        assert int(r.dones.sum()) == 3 and int(r.truncated.sum()) == want
        if boot:
            np.testing.assert_array_equal(r.final_obs, np.full((3, 2), 3.0))   # the last observation, not a reset
