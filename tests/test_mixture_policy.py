"""The mixture policy (``policy_components`` > 1): its log-density against a naive reference, the
rollout actors' numpy twin, how evaluation picks a component, and that it can be two-valued
where one Gaussian cannot."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from common.config import ConfigError, TrainConfig
from common.models import model_spec
from common.numpy_policy import NumpyActorModel
from learner.algo.networks import Dims, Nets, Normalizer, Policy

DIMS = Dims(obs_dim=3, act_dim=2, latent_dim=2, window=2, hidden=16)


def _policy(k: int, pick: str = "sample", seed: int = 0) -> Policy:
    torch.manual_seed(seed)
    return Policy(DIMS, Normalizer(np.array([0.5, 1.0, -1.0]), np.array([2.0, 0.5, 1.5])),
                  Normalizer(np.array([0.1, -0.3]), np.array([0.7, 1.3])),
                  log_std_init=-0.4, log_std_min=-5.0, components=k, pick=pick)


def _naive_log_prob(u: np.ndarray, out: np.ndarray, log_std: np.ndarray, k: int) -> np.ndarray:
    """log sum_k w_k N(u; m_k, diag(sigma^2)), written out one row and one component at a time."""
    a = u.shape[1]
    res = []
    for row in range(len(u)):
        logits = out[row, k * a:]
        w = np.exp(logits - logits.max())
        w = w / w.sum()
        dens = 0.0
        for j in range(k):
            m = out[row, j * a:(j + 1) * a]
            p = 1.0
            for d in range(a):
                s = math.exp(log_std[d])
                p *= math.exp(-0.5 * ((u[row, d] - m[d]) / s) ** 2) / (s * math.sqrt(2 * math.pi))
            dens += w[j] * p
        res.append(math.log(dens))
    return np.array(res)


def test_mixture_log_prob_matches_a_naive_reference():
    p = _policy(3)
    obs, z = torch.randn(6, 3), torch.randn(6, 2)
    out = p.head(obs, z)
    assert out.shape == (6, 3 * (2 + 1))
    u = torch.randn(6, 2)
    got = p.log_prob_normalized(u, out).detach().numpy()
    want = _naive_log_prob(u.numpy().astype(np.float64), out.detach().numpy().astype(np.float64),
                           p.clamped_log_std().detach().numpy().astype(np.float64), 3)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_one_component_is_the_plain_gaussian():
    p = _policy(1)
    obs, z, a = torch.randn(5, 3), torch.randn(5, 2), torch.randn(5, 2)
    out = p.head(obs, z)
    assert out.shape == (5, 2)
    ref = torch.distributions.Normal(out, p.clamped_log_std().exp()).log_prob(p.act_norm(a)).sum(-1)
    torch.testing.assert_close(p.log_prob(obs, z, a), ref)
    assert torch.equal(p.mixture_mean(out), out)


def test_equal_components_collapse_to_one_gaussian():
    """K identical means under any weights are one Gaussian: the mixture's density is its density."""
    p = _policy(4)
    m = torch.randn(5, 2)
    out = torch.cat([m.repeat(1, 4), torch.randn(5, 4) * 3.0], dim=-1)
    u = torch.randn(5, 2)
    ref = torch.distributions.Normal(m, p.clamped_log_std().exp()).log_prob(u).sum(-1)
    torch.testing.assert_close(p.log_prob_normalized(u, out), ref, rtol=1e-5, atol=1e-5)


def test_mixture_mean_is_the_weighted_mean_of_components():
    p = _policy(2)
    out = torch.tensor([[1.0, 2.0, -3.0, 4.0, 0.0, math.log(3.0)]])    # means (1, 2), (-3, 4); weights 1/4, 3/4
    torch.testing.assert_close(p.mixture_mean(out), torch.tensor([[0.25 * 1 - 0.75 * 3, 0.25 * 2 + 0.75 * 4]]))


def test_the_actors_numpy_mixture_agrees_with_the_learner():
    p = _policy(3)
    weights = {f"policy.{k}": v.detach().numpy().astype(np.float32) for k, v in p.state_dict().items()}
    weights["policy.log_std"] = p.clamped_log_std().detach().numpy()
    weights.update({"encoder.net.0.weight": np.zeros((4, 10), np.float32), "encoder.net.0.bias": np.zeros(4, np.float32)})
    model = NumpyActorModel(weights, obs_dim=3, act_dim=2, latent_dim=2, window=2)
    assert model.components == 3
    rng = np.random.default_rng(0)
    obs, z = rng.standard_normal((64, 3)).astype(np.float32), rng.standard_normal((64, 2)).astype(np.float32)
    a, logp = model.act(obs, z, rng)
    ref = p.log_prob(torch.from_numpy(obs), torch.from_numpy(z), torch.from_numpy(a)).detach().numpy()
    np.testing.assert_allclose(logp, ref, rtol=1e-4, atol=1e-4)


def test_a_head_of_the_wrong_width_is_refused_by_the_actor():
    p = _policy(1)
    weights = {f"policy.{k}": v.detach().numpy() for k, v in p.state_dict().items()}
    weights["policy.net.4.weight"] = np.zeros((4, 16), np.float32)     # 4 outputs: not 2, not K * 3
    weights["policy.net.4.bias"] = np.zeros(4, np.float32)
    with pytest.raises(ValueError, match="fits neither"):
        NumpyActorModel(weights, obs_dim=3, act_dim=2, latent_dim=2, window=2)


def _fixed_head(p: Policy, out: torch.Tensor) -> None:
    """Make the policy's head give ``out`` (one row) at every input: zero weights, that bias."""
    last = p.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(out)


def test_evaluation_draws_components_by_weight_and_acts_with_their_means():
    p = _policy(2)
    # means (2, 0) and (-2, 0) standardized; weights 0.2 and 0.8
    _fixed_head(p, torch.tensor([2.0, 0.0, -2.0, 0.0, 0.0, math.log(4.0)]))
    obs, z = torch.randn(4000, 3), torch.randn(4000, 2)
    a = p.act(obs, z, deterministic=True, rng=np.random.default_rng(1))
    u = p.act_norm(a)
    first = torch.isclose(u[:, 0], torch.tensor(2.0))
    assert bool((first | torch.isclose(u[:, 0], torch.tensor(-2.0))).all())     # exactly a component's mean
    assert abs(first.float().mean().item() - 0.2) < 0.025                        # 4 sd of a binomial share
    # the same seed, the same actions
    torch.testing.assert_close(p.act(obs, z, deterministic=True, rng=np.random.default_rng(1)), a)
    # with noise: around the drawn means, at the policy's sd
    noisy = p.act_norm(p.act(obs, z, deterministic=False, rng=np.random.default_rng(2)))
    dev = torch.where(noisy[:, :1] > 0, noisy - torch.tensor([2.0, 0.0]), noisy - torch.tensor([-2.0, 0.0]))
    sd = float(p.clamped_log_std()[0].detach().exp())
    assert abs(dev[:, 0].std().item() - sd) < 0.1 * sd


def test_likeliest_pick_always_takes_the_heavier_component():
    p = _policy(2, pick="likeliest")
    _fixed_head(p, torch.tensor([2.0, 0.0, -2.0, 0.0, 0.0, math.log(4.0)]))
    u = p.act_norm(p.act(torch.randn(50, 3), torch.randn(50, 2), deterministic=True, rng=np.random.default_rng(0)))
    torch.testing.assert_close(u, torch.tensor([-2.0, 0.0]).expand(50, 2))
    torch.testing.assert_close(p.act_norm(p.mean_action(torch.randn(3, 3), torch.randn(3, 2))),
                               torch.tensor([-2.0, 0.0]).expand(3, 2))


def test_a_mixture_fits_a_two_valued_expert_that_one_gaussian_averages():
    """At one state the expert steers -1 or +1, half the time each. Maximum likelihood gives one
    Gaussian a mean near 0 (an action the expert never takes); two components find both."""
    gen = torch.Generator().manual_seed(0)
    obs, z = torch.zeros(256, 3), torch.zeros(256, 2)
    sign = torch.where(torch.rand(256, generator=gen) < 0.5, -1.0, 1.0)
    acts = torch.stack([1.3 * sign, torch.zeros(256)], dim=-1)      # raw actions
    fits = {}
    for k in (1, 2):
        p = _policy(k, seed=3)
        opt = torch.optim.Adam(p.parameters(), lr=1e-2)
        for _ in range(400):
            nll = -p.log_prob(obs, z, acts).mean()
            opt.zero_grad()
            nll.backward()
            opt.step()
        fits[k] = (float(nll), p)
    one, two = fits[1][1], fits[2][1]
    assert abs(float(one.mean_action(obs[:1], z[:1])[0, 0])) < 0.3            # between the two
    means, log_w = two.split(two.head(obs[:1], z[:1]))
    raw = two.act_norm.inverse(means[0])[:, 0].sort().values
    torch.testing.assert_close(raw, torch.tensor([-1.3, 1.3]), atol=0.1, rtol=0)
    assert abs(float(log_w.exp()[0, 0]) - 0.5) < 0.1
    assert fits[2][0] < fits[1][0] - 1.0                                       # a far better likelihood


def test_nets_build_the_mixture_and_checkpoint_shapes_follow_the_config():
    dims = Dims(obs_dim=3, act_dim=1, latent_dim=2, window=2, hidden=8)
    kw = dict(obs_mean=np.zeros(3), obs_std=np.ones(3), act_mean=np.zeros(1), act_std=np.ones(1),
              log_std_init=-0.5, log_std_min=-5.0, disc_kind="vail", vail_dim=4, model=model_spec("ours"))
    assert Nets(dims, **kw).policy.net[-1].out_features == 1
    mix = Nets(dims, policy_components=3, **kw)
    assert mix.policy.net[-1].out_features == 3 * 2
    with pytest.raises(RuntimeError):       # a one-Gaussian checkpoint does not load into a mixture
        mix.load_state_dict(Nets(dims, **kw).state_dict())


def test_config_refuses_bad_component_settings():
    with pytest.raises(ConfigError, match="policy_components"):
        TrainConfig(policy_components=0)
    with pytest.raises(ConfigError, match="eval_component"):
        TrainConfig(eval_component="mean")
    assert TrainConfig(policy_components=2).policy_components == 2
