"""between_info_coef: the encoder judges between-coded episodes (an idea for the behaviour between
modes). The reward against a naive row-by-row reference, the batch's marks, and the config."""

import math

import numpy as np
import pytest
import torch

from actors.worker import EpisodeRules, RolloutWorker
from common.config import ConfigError, TrainConfig
from common.expert_arrays import build_expert_arrays
from common.trajectory import BETWEEN_WINDOW, PRIOR_WINDOW
from learner.algo.adversarial import RewardInputs, gail_reward, running_episode_mean
from learner.algo.batch import RolloutBatch
from learner.data.task import generate_experts
from learner.data.tasks.traffic import spec as traffic_spec
from tests.learner_helper import Learner


def _batch(coef: float, scale: float = 0.3):
    es = generate_experts("traffic", per_mode=6, seed=0)
    cfg = TrainConfig(env="traffic", demos_per_mode=6, actors=1, envs_per_actor=6, horizon=60, minibatch=8,
                      seed=0, prior_episodes=0.2, between_episodes=0.4, between_info_coef=coef,
                      between_info_scale=scale)
    arrays = build_expert_arrays(es, window=cfg.window, history=5)
    learner = Learner(cfg, traffic_spec(), arrays)
    w = RolloutWorker(spec=traffic_spec(), expert=arrays, num_envs=6, latent_dim=2, actor_index=0, seed=1,
                      rules=EpisodeRules(prior_episodes=0.2, between_episodes=0.4))
    w.set_weights(learner.actor_weights(), 0)
    r = w.rollout(160)
    return learner, RolloutBatch.stack([r], traffic_spec(), arrays), r


def test_between_rows_earn_the_encoder_kernel_on_top_of_the_discriminator_reward():
    """At each step of a between-coded episode the reward is the discriminator's plus coef *
    exp(-|z - m|^2 / (2 s^2)), m the mean of the encoder's means of the policy's own windows over
    the episode's steps so far in the rollout, computed here one row at a time; every other row
    earns the discriminator's alone."""
    coef, scale = 2.5, 0.3
    learner, b, r = _batch(coef, scale)
    win = r.window_idx.reshape(-1)
    assert (win == BETWEEN_WINDOW).any() and (win == PRIOR_WINDOW).any() and (win >= 0).any()
    assert torch.equal(b.between, torch.from_numpy(win == BETWEEN_WINDOW))
    assert torch.equal(b.prior, torch.from_numpy(win < 0))      # between rows are coded z = eps too
    nets = learner.nets
    with torch.no_grad():
        z = learner.joint.latent.code(nets.encoder(b.windows), b.eps, b.prior)
        x = RewardInputs(obs=b.obs, actions=b.eff_actions, z=z, disc_z=learner.joint.latent.disc_code(z),
                         policy_windows=lambda: b.policy_windows, between=b.between, dones=b.dones)
        got, stats = learner.reward(nets, x)
        disc, _ = gail_reward(nets, x)
        pw = b.policy_windows
        want = disc.clone()
        B = b.B
        for i in np.flatnonzero(win == BETWEEN_WINDOW):
            t, e = divmod(int(i), B)
            first = t
            while first > 0 and not r.dones[first - 1, e]:
                first -= 1
            mus = [nets.encoder(pw[s * B + e:s * B + e + 1])[0][0] for s in range(first, t + 1)]
            m = [sum(float(u[k]) for u in mus) / len(mus) for k in range(z.shape[1])]
            d2 = sum((float(z[i, k]) - m[k]) ** 2 for k in range(z.shape[1]))
            want[i] += coef * math.exp(-d2 / (2 * scale ** 2))
    torch.testing.assert_close(got, want)
    assert torch.allclose(z[b.between], b.eps[b.between])
    assert 0 < stats["reward/between_info_mean"] <= coef
    # the policy's window ending at step t of env e: the episode's last steps, its first repeated
    T, B = r.dones.shape
    t, e = 37, 2
    begin = 0
    for k in range(t):
        if r.dones[k, e]:
            begin = k + 1
    eff = traffic_spec().effective_action(r.actions.reshape(T * B, -1)).reshape(T, B, -1)
    steps = [max(begin, t - j) for j in range(learner.cfg.window - 1, -1, -1)]
    naive = np.concatenate([np.concatenate([r.obs[s, e], eff[s, e]]) for s in steps])
    np.testing.assert_allclose(pw[t * B + e].numpy(), naive, rtol=0, atol=1e-6)


def test_without_between_info_the_reward_is_the_discriminators_and_updates_run():
    learner, b, _ = _batch(0.0)
    with torch.no_grad():
        z = learner.joint.latent.code(learner.nets.encoder(b.windows), b.eps, b.prior)
        x = RewardInputs(obs=b.obs, actions=b.eff_actions, z=z, disc_z=learner.joint.latent.disc_code(z),
                         policy_windows=lambda: b.policy_windows, between=b.between, dones=b.dones)
        torch.testing.assert_close(learner.reward(learner.nets, x)[0], gail_reward(learner.nets, x)[0])
    learner2, _, r = _batch(1.0)
    m = learner2.update([r])
    assert math.isfinite(m["reward/between_info_mean"]) and m["reward/between_info_mean"] > 0


def test_between_info_needs_between_episodes():
    with pytest.raises(ConfigError, match="between_episodes"):
        TrainConfig(between_info_coef=1.0)
    TrainConfig(between_info_coef=1.0, between_episodes=0.25)


def test_running_episode_mean_restarts_after_each_done():
    x = torch.tensor([[1.0, 10.0], [3.0, 20.0], [5.0, 30.0], [7.0, 40.0]]).unsqueeze(-1)    # (T=4, B=2, 1)
    dones = torch.tensor([[False, False], [True, False], [False, True], [False, False]])
    got = running_episode_mean(x, dones).squeeze(-1)
    # env 0: episode [1, 3] then [5, 7]; env 1: [10, 20, 30] then [40]
    assert got.tolist() == [[1.0, 10.0], [2.0, 15.0], [5.0, 20.0], [6.0, 40.0]]
