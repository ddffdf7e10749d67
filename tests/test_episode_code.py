"""episode_code = "demonstration": one code per demonstration (the pooled posterior of its address
windows) for the episodes, the cVAE, MMD and corrective terms, the discriminator's expert codes and
evaluation; "window" (the default) keeps one window's code everywhere."""

import numpy as np
import pytest
import torch

from actors.worker import EpisodeRules, RolloutWorker
from common.config import TrainConfig
from common.expert_arrays import (ADDRESS_WINDOWS, address_windows, build_expert_arrays, code_features,
                                  code_windows)
from common.gaussian import pool_posteriors
from learner.algo.batch import RolloutBatch
from learner.data.task import generate_experts
from learner.data.tasks.traffic import spec as traffic_spec
from tests.learner_helper import Learner


def _setup(episode_code="demonstration", num_envs=4, **over):
    es = generate_experts("traffic", per_mode=4, seed=0)
    cfg = TrainConfig(env="traffic", demos_per_mode=4, actors=1, envs_per_actor=num_envs, horizon=40,
                      minibatch=16, seed=0, episode_code=episode_code, **over)
    arrays = build_expert_arrays(es, window=cfg.window, history=5)
    learner = Learner(cfg, traffic_spec(), arrays)
    w = RolloutWorker(spec=traffic_spec(), expert=arrays, num_envs=num_envs, latent_dim=2, actor_index=0, seed=0,
                      rules=EpisodeRules.from_config(cfg))
    w.set_weights(learner.actor_weights(), 1)
    return learner, w, arrays


def test_pool_posteriors_by_hand_numpy_and_torch():
    mu = np.array([[[1.0, -2.0], [3.0, 0.0]]])             # one set of two windows, d = 2
    logvar = np.array([[[-1.0, 0.5], [-3.0, 1.5]]])
    m, lv = pool_posteriors(mu, logvar)
    np.testing.assert_allclose(m, [[2.0, -1.0]])
    np.testing.assert_allclose(lv, [[-2.0, 1.0]])
    mt, lvt = pool_posteriors(torch.from_numpy(mu), torch.from_numpy(logvar))
    np.testing.assert_allclose(mt.numpy(), m)
    np.testing.assert_allclose(lvt.numpy(), lv)


def test_code_windows_are_the_window_or_its_demonstrations_address_windows():
    _, _, x = _setup()
    idx = np.array([0, 5, x.num_windows - 1, int(x.window_offsets[3]) + 2])
    assert np.array_equal(code_windows(x, idx, 1), idx[:, None])
    sets = code_windows(x, idx, ADDRESS_WINDOWS)
    addr = address_windows(x)
    for i, s in zip(idx, sets):
        traj = int(np.searchsorted(x.window_offsets, i, side="right") - 1)    # brute force: whose window
        assert np.array_equal(s, addr[traj])
        assert np.all((s >= x.window_offsets[traj]) & (s < x.window_offsets[traj + 1]))
    assert np.array_equal(code_features(x, idx, 1), x.window_features(idx))
    f = code_features(x, idx, ADDRESS_WINDOWS)
    assert f.shape == (4, ADDRESS_WINDOWS, x.window_dim)
    np.testing.assert_array_equal(f[1, 3], x.window_features(sets[1, 3:4])[0])
    with pytest.raises(IndexError):
        code_windows(x, np.array([x.num_windows]), ADDRESS_WINDOWS)


def test_encoder_pools_a_set_of_windows_in_torch_and_numpy_alike():
    learner, w, x = _setup()
    idx = np.array([2, 40, 77])
    feats = code_features(x, idx, ADDRESS_WINDOWS)
    with torch.no_grad():
        mu1, lv1 = learner.nets.encoder(torch.from_numpy(feats.reshape(-1, x.window_dim)))
        mu, lv = learner.nets.encoder(torch.from_numpy(feats))
    torch.testing.assert_close(mu, mu1.view(3, ADDRESS_WINDOWS, -1).mean(1))
    torch.testing.assert_close(lv, lv1.view(3, ADDRESS_WINDOWS, -1).mean(1))
    nmu, nlv = w.model.encode(feats)
    np.testing.assert_allclose(nmu, mu.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(nlv, lv.numpy(), rtol=1e-4, atol=1e-5)


def test_episodes_of_one_demonstration_share_its_code_and_the_learner_agrees():
    learner, w, x = _setup(num_envs=6)
    r = w.rollout(120)
    win, eps = r.window_idx.reshape(-1), r.eps.reshape(-1, 2)
    traj = x.window_trajectory(win)
    addr = torch.from_numpy(x.window_features(address_windows(x).reshape(-1)))
    with torch.no_grad():
        mu_w, lv_w = learner.nets.encoder(addr)
    demo_mu = mu_w.view(x.num_trajectories, ADDRESS_WINDOWS, -1).mean(1)[torch.from_numpy(traj)]
    demo_lv = lv_w.view(x.num_trajectories, ADDRESS_WINDOWS, -1).mean(1)[torch.from_numpy(traj)]
    z = demo_mu + (0.5 * demo_lv).exp() * torch.from_numpy(eps)     # by hand, from the demonstration's windows
    with torch.no_grad():
        logp = learner.nets.policy.log_prob(torch.from_numpy(r.obs.reshape(-1, 10)), z,
                                            torch.from_numpy(r.actions.reshape(-1, 2)))
    np.testing.assert_allclose(logp.numpy(), r.logp.reshape(-1), rtol=1e-4, atol=1e-4)
    b = RolloutBatch.stack([r], traffic_spec(), x, learner.sampler.code_per)
    assert b.windows.shape == (len(win), ADDRESS_WINDOWS, x.window_dim)
    with torch.no_grad():
        zl = learner.latent.code(learner.nets.encoder(b.windows), b.eps, b.prior)
    torch.testing.assert_close(zl, z, rtol=1e-5, atol=1e-5)
    m = learner.update([r])
    assert np.isfinite(m["loss/cvae_nll"]) and np.isfinite(m["loss/mmd"])


def test_window_codes_differ_along_a_demonstration_and_demonstration_codes_do_not():
    learner, w, x = _setup()
    a, b = int(x.window_offsets[2]), int(x.window_offsets[3]) - 1    # first and last window of demonstration 2
    for code, same in (("window", False), ("demonstration", True)):
        s = learner.sampler
        s.code_per = 1 if code == "window" else ADDRESS_WINDOWS
        with torch.no_grad():
            mu, _ = learner.nets.encoder(torch.from_numpy(s.code_features(np.array([a, b]))))
        assert torch.equal(mu[0], mu[1]) is same, code


def test_terms_draw_the_demonstration_of_their_rows():
    """The cVAE term's code of each drawn window is its demonstration's, and its NLL rows come from
    that demonstration; the MMD and corrective terms draw window sets too; the contrastive term still
    reads single windows."""
    learner, _, x = _setup(corrective_coef=0.2)
    draws = learner.draw_joint(2, rollout_terms=False)
    d = draws[0]
    cv = d["cvae"]
    assert cv["windows"].shape[1:] == (ADDRESS_WINDOWS, x.window_dim)
    owner = np.searchsorted(x.step_offsets, cv["rows"].numpy(), side="right") - 1      # (W, steps)
    addr = torch.from_numpy(x.window_features(address_windows(x).reshape(-1))).view(x.num_trajectories,
                                                                                    ADDRESS_WINDOWS, -1)
    for k in range(cv["windows"].shape[0]):
        assert len(set(owner[k])) == 1
        assert torch.equal(cv["windows"][k], addr[owner[k][0]])
    assert d["mmd"]["windows"].shape[1:] == (ADDRESS_WINDOWS, x.window_dim)
    assert d["corrective"]["windows"].shape[1:] == (ADDRESS_WINDOWS, x.window_dim)
    assert d["contrastive"]["windows"].dim() == 2
    assert learner.state.code_windows(np.array([3])).shape == (1, ADDRESS_WINDOWS, x.window_dim)  # expert codes
    loss, stats = learner.representation_loss()
    assert torch.isfinite(loss)


def test_evaluation_codes_are_the_demonstrations():
    from learner.eval.evaluate import posterior_codes
    learner, _, x = _setup()
    traj = np.array([0, 0, 0, 5, 5])
    mu, _ = posterior_codes(learner.nets, x, traj, np.random.default_rng(0))
    np.testing.assert_allclose(mu[0], mu[1])
    np.testing.assert_allclose(mu[0], mu[2])
    assert not np.allclose(mu[0], mu[3])
    learner_w, _, _ = _setup("window")
    mu_w, _ = posterior_codes(learner_w.nets, x, traj, np.random.default_rng(0))
    assert not np.allclose(mu_w[0], mu_w[1])       # one random window each: codes differ along the path


def test_unknown_episode_code_is_refused():
    from common.config import ConfigError
    with pytest.raises(ConfigError, match="episode_code"):
        TrainConfig(episode_code="trajectory")
    with pytest.raises(ValueError, match="episode_code"):
        EpisodeRules(episode_code="trajectory")
