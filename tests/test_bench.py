"""Bench helpers that decide what a number means (the timings themselves are never asserted)."""

from __future__ import annotations

import queue

import numpy as np

from learner.tools.bench import _env_alone_worker


class _Recorder:
    def __init__(self):
        self.actions = []

    def step(self, a):
        self.actions.append(np.array(a))
        return None, np.zeros(len(a), dtype=bool)

    def reset(self, mask=None):
        pass


class _Spec:
    act_low, act_high = (-1.0, -2.0), (1.0, 2.0)

    def __init__(self):
        self.env = _Recorder()

    def make_vec_env(self, n, rng):
        return self.env


def test_env_alone_steps_random_actions_in_the_bounds_or_zeros_as_the_task_asks():
    for mode in ("random", "zeros"):
        spec, q = _Spec(), queue.Queue()
        _env_alone_worker(spec, 3, 0.05, 0, q, mode)
        acts = np.concatenate(spec.env.actions)
        rate, steps, episodes = q.get()
        assert rate > 0 and steps == len(acts) and episodes == 0
        assert acts.shape[1] == 2 and len(acts) >= 3
        if mode == "zeros":
            assert np.all(acts == 0)
        else:
            assert np.all(np.abs(acts[:, 0]) <= 1) and np.all(np.abs(acts[:, 1]) <= 2)
            assert acts[:, 1].std() > 0.5          # spread over the wider axis's bounds


class _Episodes(_Recorder):
    """Observations of ``obs_dim`` columns that move with the step count; every env's episode ends
    at every third step."""
    def __init__(self, obs_dim):
        super().__init__()
        self.obs_dim, self.t, self.resets = obs_dim, 0, 0

    def _obs(self, n):
        return np.full((n, self.obs_dim), 0.1 * (self.t % 3), dtype=np.float32)

    def step(self, a):
        self.actions.append(np.array(a))
        self.t += 1
        return self._obs(len(a)), np.full(len(a), self.t % 3 == 0)

    def reset(self, mask=None):
        self.resets += 1
        return self._obs(2)


def test_env_alone_policy_mode_drives_with_the_untrained_policy_one_z_per_episode():
    import pytest

    from common.config import TrainConfig
    from common.numpy_policy import NumpyActorModel
    from learner.data.task import load_task
    from learner.tools.bench import untrained_policy
    cfg = TrainConfig.load(None, ["demos_per_mode=4"], env="circle")
    policy = untrained_policy(cfg, load_task(cfg, log=lambda m: None))
    spec, q = _Spec(), queue.Queue()
    spec.env = _Episodes(policy["obs_dim"])
    _env_alone_worker(spec, 2, 0.05, 3, q, "policy", policy=policy)
    rate, steps, episodes = q.get()
    got = np.concatenate(spec.env.actions)
    n_steps = len(spec.env.actions)
    assert n_steps >= 3
    assert steps == 2 * n_steps and episodes == 2 * (n_steps // 3) and spec.env.resets == 1 + n_steps // 3
    # by hand: the same model and draws, a new z for each env whose episode ended
    model, rng, env = NumpyActorModel(**policy), np.random.default_rng(3), _Episodes(policy["obs_dim"])
    obs = env.reset()
    z = rng.standard_normal((2, model.latent_dim)).astype(np.float32)
    want = []
    for _ in range(n_steps):
        a = model.act(obs, z, rng)[0]
        want.append(a)
        obs, done = env.step(a)
        if done.any():
            obs = env.reset(mask=done)
            z[done] = rng.standard_normal((int(done.sum()), model.latent_dim))
    np.testing.assert_array_equal(got, np.concatenate(want))
    assert np.abs(got[0] - got[1]).max() > 0          # two envs, two codes: two actions
    with pytest.raises(ValueError, match="needs the policy"):
        _env_alone_worker(_Spec(), 1, 0.01, 0, queue.Queue(), "policy")


def test_shares_of_the_environment_alone_on_all_cores_and_on_the_actors_cores():
    from learner.tools.bench import cores_by_role, env_alone_shares
    runs = {"a": {"env_steps_per_s": 800.0, "cores": {"learner": 0.4, "actors": 1.5, "ray_runtime": 0.1}},
            "b": {"env_steps_per_s": 900.0, "env_alone_before": 1000.0, "env_alone_after": 1400.0}}
    whole, on_actors = env_alone_shares(runs, 1000.0, 2)
    assert whole == {"a": 0.8, "b": 900.0 / 1200.0}        # b: against the mean of its bracket
    # a's actors got 2 - 0.4 = 1.6 cores, where the environment alone steps 1000 / 2 * 1.6 = 800
    assert on_actors == {"a": 1.0}
    before = {1: (10.0, "learner"), 2: (5.0, "actors"), 3: (1.0, "ray_runtime")}
    after = {1: (11.0, "learner"), 2: (8.0, "actors"), 3: (1.5, "ray_runtime"), 4: (1.0, "actors")}
    assert cores_by_role(before, after, 2.0) == {"learner": 0.5, "actors": 2.0, "ray_runtime": 0.25}


def test_the_driver_is_the_learner_and_ray_workers_are_actors():
    from learner.tools.bench import cpu_role
    assert cpu_role(7, 7, "python -m learner.tools.cli bench") == "learner"
    assert cpu_role(8, 7, "ray::RolloutActor.rollout") == "actors"
    assert cpu_role(9, 7, "/x/ray/raylet --raylet_socket_name=...") == "ray_runtime"


def test_rounds_on_a_task_without_a_simulator_is_a_one_line_error(tmp_path):
    import pytest

    from common.config import ConfigError, TrainConfig
    from learner.tools.bench import run_bench
    cfg = TrainConfig.load(None, ["demos_per_mode=16"], env="circle")
    with pytest.raises(ConfigError, match="--rounds 2: .*circle is not one"):
        run_bench(["e2e"], cfg, seconds=0.1, actor_counts=[1], iterations=3, run_root=tmp_path, rounds=2)


def test_machine_cores_split_busy_idle_and_steal_from_proc_stat():
    from learner.tools.bench import machine_cores, machine_ticks
    a = machine_ticks("cpu  100 10 20 500 5 1 2 7 0 0\n")
    b = machine_ticks("cpu  250 90 40 540 15 2 3 27 0 0\n")
    assert a == {"user": 100, "nice": 10, "system": 20, "idle": 500, "iowait": 5, "irq": 1, "softirq": 2, "steal": 7}
    got = machine_cores(a, b, 2.0, tick=100)
    # over 2 s at 100 ticks/s: busy (150 + 80 + 20 + 1 + 1) / 200, idle (40 + 10) / 200, steal 20 / 200
    import pytest
    assert got == pytest.approx({"busy": 252 / 200, "nice": 80 / 200, "idle": 50 / 200, "steal": 20 / 200}, rel=1e-12)
    assert machine_ticks("intr 1 2 3\n") is None and machine_cores(None, b, 2.0) is None
