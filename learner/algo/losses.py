"""Pure loss functions and GAE. Every function is side-effect free and tested against hand
computed values (tests/test_losses.py).

Sign convention: the discriminator's logit is high for EXPERT samples; D = sigmoid(logit) is
the probability that (s, a) came from the expert. The policy reward is -log(1 - D) = softplus(logit).
"""

from __future__ import annotations

import math

import torch
from torch.nn import functional as F

from common.gaussian import gaussian_kl_standard, reparameterize  # noqa: F401  (the shared formulas)

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def gaussian_log_prob(u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log N(u; mean, exp(log_std)^2) summed over the last dimension (diagonal Gaussian)."""
    return (-0.5 * ((u - mean) / log_std.exp()).pow(2) - log_std - _HALF_LOG_2PI).sum(-1)


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """Entropy of a diagonal Gaussian with state-independent log-std."""
    return (log_std + 0.5 + _HALF_LOG_2PI).sum()


def gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, last_values: torch.Tensor,
        gamma: float, lam: float, truncated_values: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalized advantage estimation over a (T, B) rollout.

    ``dones[t]`` is true when the episode ENDED with step t (the next row starts a new episode;
    the advantage does not run on through it). ``last_values`` (B,) is V of the state after the
    last step, used where the rollout was cut off mid-episode. ``truncated_values`` (T, B), where
    given, is V of the final observation at the steps a time limit ended (0 elsewhere): such a
    step's TD error is ``r + gamma * V(final) - V(s)`` instead of ``r - V(s)``. Returns
    (advantages, returns), both (T, B).
    """
    if rewards.shape != values.shape or rewards.shape != dones.shape:
        raise ValueError(f"shape mismatch: rewards {tuple(rewards.shape)}, values {tuple(values.shape)}, "
                         f"dones {tuple(dones.shape)}")
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    notdone = 1.0 - dones.to(rewards.dtype)
    next_value = last_values
    running = torch.zeros_like(last_values)
    for t in range(T - 1, -1, -1):
        delta = rewards[t] + gamma * next_value * notdone[t] - values[t]
        if truncated_values is not None:
            delta = delta + gamma * truncated_values[t]
        running = delta + gamma * lam * notdone[t] * running
        adv[t] = running
        next_value = values[t]
    return adv, adv + values


def ppo_clip_loss(logp_new: torch.Tensor, logp_old: torch.Tensor, advantages: torch.Tensor,
                  clip: float) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The clipped surrogate, negated to be minimized: -mean(min(r A, clip(r, 1-e, 1+e) A))."""
    ratio = (logp_new - logp_old).exp()
    surr = torch.minimum(ratio * advantages, ratio.clamp(1.0 - clip, 1.0 + clip) * advantages)
    with torch.no_grad():
        stats = {
            "clip_fraction": ((ratio - 1.0).abs() > clip).float().mean(),
            "approx_kl": ((ratio - 1.0) - (logp_new - logp_old)).mean(),
        }
    return -surr.mean(), stats


def value_loss(values: torch.Tensor, returns: torch.Tensor) -> torch.Tensor:
    """0.5 * mean((V - R)^2)."""
    return 0.5 * (values - returns).pow(2).mean()


def reward_from_logits(logits_expert_is_high: torch.Tensor) -> torch.Tensor:
    """GAIL reward r = -log(1 - D), D = sigmoid(logit), computed as softplus(logit).

    This is the paper's -log(1 - D + 1e-8) without the guard, larger by about 1e-8 / (1 - D)
    (2e-8 at D = 0.5), and, unlike it, finite and still increasing for large logits: the guarded
    form saturates at -log(1e-8) ~ 18.4 once D rounds to 1.
    """
    return F.softplus(logits_expert_is_high)


def discriminator_bce(logits_expert: torch.Tensor, logits_policy: torch.Tensor
                      ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Binary cross entropy, expert label 1 and policy label 0, each side averaged then summed/2."""
    le = F.binary_cross_entropy_with_logits(logits_expert, torch.ones_like(logits_expert))
    lp = F.binary_cross_entropy_with_logits(logits_policy, torch.zeros_like(logits_policy))
    with torch.no_grad():
        stats = {"acc_expert": (logits_expert > 0).float().mean(),
                 "acc_policy": (logits_policy < 0).float().mean()}
    return 0.5 * (le + lp), stats


def gradient_penalty(logits_of, features_expert: torch.Tensor, features_policy: torch.Tensor,
                     mix: torch.Tensor) -> torch.Tensor:
    """Zero-centred gradient penalty: mean over rows of ||d logit / d x||^2 at
    x = mix * expert + (1 - mix) * policy (``mix`` (B, 1) in [0, 1]); ``logits_of`` maps (B, F)
    inputs to (B,) logits. Differentiable in the discriminator's weights (a double backward)."""
    x = (mix * features_expert + (1.0 - mix) * features_policy).requires_grad_(True)
    grad, = torch.autograd.grad(logits_of(x).sum(), x, create_graph=True)
    return grad.pow(2).sum(dim=-1).mean()


def vail_loss(bce: torch.Tensor, kl_mean: torch.Tensor, beta: float, info_constraint: float) -> torch.Tensor:
    """VAIL discriminator objective: BCE + beta * (mean KL - I_c)."""
    return bce + beta * (kl_mean - info_constraint)


def vail_beta_update(beta, kl_mean, info_constraint: float, step: float):
    """Dual ascent on beta: max(0, beta + step * (KL - I_c)) (floats, or tensors kept on the device)."""
    new = beta + step * (kl_mean - info_constraint)
    return new.clamp(min=0.0) if isinstance(new, torch.Tensor) else max(0.0, new)


def cvae_loss(logp_traj: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor, kl_coef: float
              ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The negated cVAE objective: NLL + beta_kl * KL.

    ``logp_traj`` (n, k) are log pi(a_t | s_t, z_i) for k steps of the trajectory window i was
    cut from, with z_i ~ q(z | window_i) reparameterized; NLL is their negated mean.
    ``mu``/``logvar`` (n, latent) are q's outputs; KL is averaged over windows.
    """
    nll = -logp_traj.mean()
    kl = gaussian_kl_standard(mu, logvar).mean()
    return nll + kl_coef * kl, {"nll": nll.detach(), "kl": kl.detach()}


def contrastive_loss(mu1: torch.Tensor, mu2: torch.Tensor, different: torch.Tensor, margin: float
                     ) -> torch.Tensor:
    """Siamese loss mean((1 - Y) d^2 + Y max(0, c - d)^2), d = ||mu1 - mu2||, Y = 1 for windows
    of DIFFERENT trajectories."""
    y = different.to(mu1.dtype)
    sq = (mu1 - mu2).pow(2).sum(-1)
    d = torch.sqrt(sq + 1e-12)
    return ((1.0 - y) * sq + y * F.relu(margin - d).pow(2)).mean()
