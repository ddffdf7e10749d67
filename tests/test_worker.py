import numpy as np
import pytest
import torch

from actors.worker import EpisodeRules, RolloutWorker
from common.config import TrainConfig
from learner.data.task import generate_experts
from learner.data.tasks.traffic import spec as traffic_spec
from common.expert_arrays import build_expert_arrays
from tests.learner_helper import Learner


def _setup(num_envs=3):
    es = generate_experts("traffic", per_mode=6, seed=0)
    cfg = TrainConfig(env="traffic", demos_per_mode=6, actors=1, envs_per_actor=num_envs, horizon=40,
                      minibatch=8, seed=0)
    arrays = build_expert_arrays(es, window=cfg.window, history=5)
    learner = Learner(cfg, traffic_spec(), arrays)
    w = RolloutWorker(spec=traffic_spec(), expert=arrays, num_envs=num_envs, latent_dim=2, actor_index=5, seed=0)
    w.set_weights(learner.actor_weights(), 3)
    return learner, w, arrays


def test_rollout_shapes_version_and_one_latent_per_episode():
    learner, w, arrays = _setup()
    r = w.rollout(200)   # traffic episodes last <= 80 steps, so several end
    assert r.actor == 5 and r.version == 3
    assert r.obs.shape == (200, 3, 10) and r.actions.shape == (200, 3, 2) and r.eps.shape == (200, 3, 2)
    assert r.dones.any()
    for b in range(3):
        ends = np.flatnonzero(r.dones[:, b])
        bounds = [0] + (ends + 1).tolist() + [200]
        for s, e in zip(bounds[:-1], bounds[1:]):
            if e > s:
                assert np.all(r.window_idx[s:e, b] == r.window_idx[s, b])
                assert np.all(r.eps[s:e, b] == r.eps[s, b])
        # a new episode draws a new latent
        for t in ends[ends < 199]:
            assert not np.array_equal(r.eps[t, b], r.eps[t + 1, b])
    assert len(r.episode_lengths) == int(r.dones.sum())


def test_numpy_actor_matches_torch_policy_log_prob_and_latent():
    learner, w, arrays = _setup()
    r = w.rollout(30)
    obs = torch.from_numpy(r.obs.reshape(-1, 10))
    act = torch.from_numpy(r.actions.reshape(-1, 2))
    feats = torch.from_numpy(arrays.window_features(r.window_idx.reshape(-1)))
    with torch.no_grad():
        mu, logvar = learner.nets.encoder(feats)
        z = mu + (0.5 * logvar).exp() * torch.from_numpy(r.eps.reshape(-1, 2))
        logp = learner.nets.policy.log_prob(obs, z, act)
    np.testing.assert_allclose(logp.numpy(), r.logp.reshape(-1), rtol=1e-4, atol=1e-4)


def test_split_rollout_matches_parts():
    learner, w, _ = _setup(num_envs=4)
    parts = w.rollout_split(50, 2)
    assert [p.actor for p in parts] == [5, 6]
    assert all(p.obs.shape == (50, 2, 10) for p in parts)
    assert sum(len(p.episode_lengths) for p in parts) == sum(int(p.dones.sum()) for p in parts)


def test_actor_modules_do_not_import_torch():
    import subprocess
    import sys
    code = ("import sys, actors.ray_actor, actors.worker, common.wire, common.numpy_policy; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_prior_episodes_code_a_share_of_episodes_from_the_prior():
    """prior_episodes=p: an episode's window is PRIOR_WINDOW with probability p, its z is then
    eps (the policy acts on it: log-probabilities match the torch policy at z = eps); p = 0 draws
    no extra random numbers, so the rollout equals a worker without the option."""
    from common.trajectory import PRIOR_WINDOW
    learner, w0, arrays = _setup(num_envs=8)
    ref = w0.rollout(120)
    same = RolloutWorker(spec=traffic_spec(), expert=arrays, num_envs=8, latent_dim=2, actor_index=5, seed=0,
                         rules=EpisodeRules(prior_episodes=0.0))
    same.set_weights(learner.actor_weights(), 3)
    r0 = same.rollout(120)
    assert np.array_equal(r0.actions, ref.actions) and np.array_equal(r0.window_idx, ref.window_idx)

    w = RolloutWorker(spec=traffic_spec(), expert=arrays, num_envs=8, latent_dim=2, actor_index=5, seed=0,
                      rules=EpisodeRules(prior_episodes=0.5))
    w.set_weights(learner.actor_weights(), 3)
    r = w.rollout(400)
    starts = np.concatenate([np.ones((1, 8), bool), r.dones[:-1]])      # first step of each episode
    first = r.window_idx[starts]
    share = float(np.mean(first == PRIOR_WINDOW))
    assert 0.3 < share < 0.7, share
    prior = r.window_idx.reshape(-1) == PRIOR_WINDOW
    obs = torch.from_numpy(r.obs.reshape(-1, 10))
    act = torch.from_numpy(r.actions.reshape(-1, 2))
    eps = torch.from_numpy(r.eps.reshape(-1, 2))
    with torch.no_grad():
        mu, logvar = learner.nets.encoder(torch.from_numpy(arrays.window_features(np.maximum(r.window_idx, 0)
                                                                                  .reshape(-1))))
        z = torch.where(torch.from_numpy(prior)[:, None], eps, mu + (0.5 * logvar).exp() * eps)
        logp = learner.nets.policy.log_prob(obs, z, act)
    np.testing.assert_allclose(logp.numpy(), r.logp.reshape(-1), rtol=1e-4, atol=1e-4)

    # the learner recomputes the same codes: z = eps on prior rows, and counts them
    from learner.algo.batch import RolloutBatch
    b = RolloutBatch.stack([r], traffic_spec(), arrays)
    assert torch.equal(b.prior, torch.from_numpy(prior))
    with torch.no_grad():
        zl = learner.latent.code(learner.nets.encoder(b.windows), b.eps, b.prior)
    torch.testing.assert_close(zl, z)
    m = learner.update([r])
    assert m["rollout/prior_coded_share"] == pytest.approx(prior.mean())
    with pytest.raises(ValueError, match="prior_episodes"):
        RolloutWorker(spec=traffic_spec(), expert=arrays, num_envs=1, latent_dim=2, actor_index=0, seed=0,
                      rules=EpisodeRules(prior_episodes=1.5))


def test_trajectory_weighting_draws_each_demonstration_alike():
    """Episode codes from window_weighting='trajectories': the trajectory of each episode's window
    is uniform over demonstrations even when their lengths differ."""
    from common.demos import ExpertSet
    from common.expert_arrays import build_expert_arrays
    from common.envs import custom_spec_from_demos
    long_, short = np.cumsum(np.full((81, 2), 0.01), 0), np.cumsum(np.full((9, 2), 0.01), 0)
    es = ExpertSet(positions=(long_, short), actions=None, modes=None, mode_names=None, env="custom", source="t")
    x = build_expert_arrays(es, window=4, history=5)
    spec = custom_spec_from_demos(es)
    shares = {}
    for weighting in ("windows", "trajectories"):
        w = RolloutWorker(spec=spec, expert=x, num_envs=4000, latent_dim=2, actor_index=0, seed=3,
                          rules=EpisodeRules(window_weighting=weighting))
        w.model = type("M", (), {"encode": staticmethod(lambda f: (np.zeros((len(f), 2)), np.zeros((len(f), 2))))})()
        w._new_latents(np.ones(4000, dtype=bool))
        shares[weighting] = float(np.mean(x.window_trajectory(w._win) == 1))
    assert abs(shares["windows"] - 5 / 82) < 0.02 and abs(shares["trajectories"] - 0.5) < 0.03


def test_between_episodes_code_episodes_between_two_demonstrations():
    """between_episodes=p: that share of the episodes is marked BETWEEN_WINDOW and carried as z =
    eps, with eps a point between the mean codes of two expert windows; p = 0 changes nothing."""
    from common.trajectory import BETWEEN_WINDOW
    learner, w0, arrays = _setup(num_envs=8)
    ref = w0.rollout(120)
    same = RolloutWorker(spec=traffic_spec(), expert=arrays, num_envs=8, latent_dim=2, actor_index=5, seed=0,
                         rules=EpisodeRules(between_episodes=0.0))
    same.set_weights(learner.actor_weights(), 3)
    r0 = same.rollout(120)
    assert np.array_equal(r0.actions, ref.actions) and np.array_equal(r0.eps, ref.eps)

    w = RolloutWorker(spec=traffic_spec(), expert=arrays, num_envs=8, latent_dim=2, actor_index=5, seed=0,
                      rules=EpisodeRules(between_episodes=1.0))
    w.set_weights(learner.actor_weights(), 3)
    r = w.rollout(200)
    assert np.all(r.window_idx == BETWEEN_WINDOW)
    assert np.allclose(w._z, w._eps)                  # z = eps, as for a prior code
    with torch.no_grad():
        mu = learner.nets.encoder(torch.from_numpy(arrays.window_features(np.arange(arrays.num_windows))))[0].numpy()
    lo, hi = mu.min(0) - 1e-5, mu.max(0) + 1e-5       # a convex combination of two means lies in their box
    e = r.eps.reshape(-1, 2)
    assert np.all((e >= lo) & (e <= hi)), (e.min(0), e.max(0), lo, hi)
    assert len(np.unique(e[:, 0])) > 4                 # several episodes, each its own blend
    with pytest.raises(ValueError, match="between_episodes"):
        RolloutWorker(spec=traffic_spec(), expert=arrays, num_envs=1, latent_dim=2, actor_index=0, seed=0,
                      rules=EpisodeRules(prior_episodes=0.5, between_episodes=0.6))


def _segment_residual(e: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """For each point of e (n, d), its distance to the nearest segment between two rows of ends
    (m, d), by brute force over every pair."""
    a, b = ends[:, None, None, :], ends[None, :, None, :]             # (m, 1, 1, d), (1, m, 1, d)
    d = b - a
    t = np.clip(((e[None, None] - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0, 1)
    return np.linalg.norm(e[None, None] - (a + t[..., None] * d), axis=-1).min(axis=(0, 1))


def test_between_ends_demonstrations_codes_lie_between_two_address_codes():
    """between_ends='demonstrations': every between-coded episode's z lies on the segment between
    two demonstrations' address codes (demonstration_codes with the worker's weights); with
    'windows' (the default) the codes are blends of single windows' and almost none lies there."""
    from common.expert_arrays import demonstration_codes
    from common.trajectory import BETWEEN_WINDOW
    learner, _, arrays = _setup(num_envs=8)
    with torch.no_grad():
        codes = demonstration_codes(lambda i: learner.nets.encoder(
            torch.from_numpy(arrays.window_features(i)))[0].numpy(), arrays)
    resid = {}
    for ends in ("windows", "demonstrations"):
        w = RolloutWorker(spec=traffic_spec(), expert=arrays, num_envs=8, latent_dim=2, actor_index=5, seed=0,
                          rules=EpisodeRules(between_episodes=1.0, between_ends=ends))
        w.set_weights(learner.actor_weights(), 3)
        r = w.rollout(200)
        assert np.all(r.window_idx == BETWEEN_WINDOW)
        e = np.unique(r.eps.reshape(-1, 2), axis=0)
        assert len(e) > 8                                  # several episodes, each its own blend
        resid[ends] = _segment_residual(e.astype(np.float64), codes)
    assert resid["demonstrations"].max() < 1e-5, resid["demonstrations"].max()
    assert np.mean(resid["windows"] > 1e-4) > 0.5, resid["windows"]
    with pytest.raises(ValueError, match="between_ends"):
        EpisodeRules(between_episodes=0.5, between_ends="modes")


def test_address_windows_are_evenly_spaced_and_codes_average_them():
    """A demonstration's address: per windows from its first to its last, by hand on two ragged
    demonstrations (10 and 3 windows), and the code the mean of the encoder's means over them."""
    from common.expert_arrays import ExpertArrays, address_windows, demonstration_codes
    states = np.arange(15 * 2, dtype=np.float32).reshape(15, 2)
    arrays = ExpertArrays(states=states, actions=np.zeros((15, 1), np.float32),
                          step_offsets=np.array([0, 11, 15]), window_offsets=np.array([0, 10, 13]), window=2)
    assert address_windows(arrays, 4).tolist() == [[0, 3, 6, 9], [10, 11, 11, 12]]
    first_state = lambda i: arrays.window_features(i)[:, :2] * np.array([1.0, -1.0])   # stand-in: the window's first state
    codes = demonstration_codes(first_state, arrays, 4)
    rows = np.array([[0, 3, 6, 9], [11, 12, 12, 13]])              # window w of demo 1 starts at row 11 + (w - 10)
    assert np.allclose(codes, (states[rows] * np.array([1.0, -1.0])).mean(axis=1))


def test_start_from_code_starts_each_episode_where_its_code_comes_from():
    """start_from_code on a user-style task whose modes start apart: an episode coded from a window
    starts at that window's demonstration's first point; a prior-coded one at the first point of
    the demonstration whose address code (the mean code of 8 evenly spaced windows) is nearest. Off: a random
    demonstration's first point, whatever the code. A task without demonstration starts refuses."""
    from common.envs import custom_spec_from_demos
    from learner.data import suite
    es = suite.generate("slow", 3, seed=0)            # three modes that start in different places
    spec = custom_spec_from_demos(es)
    cfg = TrainConfig(window=4)
    arrays = build_expert_arrays(es, window=cfg.window, history=5)
    learner = Learner(cfg, spec, arrays)
    starts = np.stack([p[0] for p in es.positions])

    def first_positions(rules):
        w = RolloutWorker(spec=spec, expert=arrays, num_envs=64, latent_dim=2, actor_index=0, seed=1, rules=rules)
        w.set_weights(learner.actor_weights(), 0)
        r = w.rollout(1)
        return r.obs[0, :, -2:].astype(np.float64), r.window_idx[0], r.eps[0], w

    pos, win, _, _ = first_positions(EpisodeRules(start_from_code=True))
    own = starts[arrays.window_trajectory(win)]
    assert np.allclose(pos, own, atol=1e-6)
    pos, win, eps, w = first_positions(EpisodeRules(start_from_code=True, prior_episodes=1.0))
    codes = []                                         # naive: each demo's 8 evenly spaced windows, averaged
    for i in range(arrays.num_trajectories):
        lo, hi = int(arrays.window_offsets[i]), int(arrays.window_offsets[i + 1]) - 1
        idx = [round(lo + k * (hi - lo) / 7) for k in range(8)]
        with torch.no_grad():
            codes.append(learner.nets.encoder(torch.from_numpy(arrays.window_features(np.array(idx))))[0]
                         .numpy().astype(np.float64).mean(0))
    codes = np.stack(codes)
    nearest = ((eps[:, None, :] - codes[None]) ** 2).sum(-1).argmin(1)
    assert np.allclose(pos, starts[nearest], atol=1e-5)
    pos, win, _, _ = first_positions(EpisodeRules())
    mismatched = ~np.all(np.isclose(pos, starts[arrays.window_trajectory(win)], atol=1e-6), axis=1)
    assert mismatched.mean() > 0.3                     # off: the start ignores the code
    with pytest.raises(ValueError, match="start_from_code"):
        RolloutWorker(spec=traffic_spec(), expert=arrays, num_envs=2, latent_dim=2, actor_index=0, seed=0,
                      rules=EpisodeRules(start_from_code=True))
