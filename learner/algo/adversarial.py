"""The adversarial parts a model is assembled from: where the policy's code comes from (and what
the discriminator is conditioned on), the discriminator's objective, and the policy reward.

Sign convention everywhere: the discriminator's logit is high for EXPERT samples
(``logits_expert_is_high``); D = sigmoid(logit) is the probability that (s, a) is the expert's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from common.config import TrainConfig
from common.gaussian import reparameterize
from common.models import ModelSpec
from learner.algo import losses
from learner.algo.networks import Nets


# -- latent sources -------------------------------------------------------------------------------
class EncoderLatent:
    """z = mu(window) + sigma(window) * eps through the window encoder; D(s, a | z) sees the code,
    and an expert (s, a) is conditioned on the mean code of a window of its own trajectory."""

    encodes_windows = True

    def __init__(self, sampled_expert_codes: bool = False) -> None:
        self.sampled_expert_codes = sampled_expert_codes

    def code(self, enc: tuple[torch.Tensor, torch.Tensor] | None, eps: torch.Tensor,
             prior: torch.Tensor | None = None) -> torch.Tensor:
        """``prior`` (rows,) bool marks rows of prior-coded episodes (``prior_episodes``): z = eps."""
        z = reparameterize(enc[0], enc[1], eps)
        return z if prior is None else torch.where(prior[:, None], eps, z)

    def disc_code(self, z: torch.Tensor) -> torch.Tensor:
        return z

    def expert_disc_code(self, nets: Nets, windows: Callable[[], torch.Tensor], n: int, dim: int,
                         gen: torch.Generator | None = None) -> torch.Tensor:
        """The mean code of each expert step's window, or (``disc_codes = "sampled"``) a code
        drawn from q(z | window) as the policy's episodes get theirs."""
        mu, logvar = nets.encoder(windows())
        if not self.sampled_expert_codes:
            return mu
        return reparameterize(mu, logvar, torch.randn(mu.shape, generator=gen))


class PriorLatent:
    """z = eps ~ N(0, I), no encoder; the discriminator sees no code (its z input is zero)."""

    encodes_windows = False

    def code(self, enc, eps: torch.Tensor, prior: torch.Tensor | None = None) -> torch.Tensor:
        return eps

    def disc_code(self, z: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(z)

    def expert_disc_code(self, nets: Nets, windows, n: int, dim: int, gen=None) -> torch.Tensor:
        return torch.zeros(n, dim)


LATENTS = {"encoder": EncoderLatent, "prior": PriorLatent}


def make_latent(spec: ModelSpec, cfg: TrainConfig | None = None):
    if spec.latent not in LATENTS:
        raise ValueError(f"model {spec.name!r}: latent {spec.latent!r} has no adversarial trainer")
    if spec.latent == "encoder":
        return EncoderLatent(sampled_expert_codes=cfg is not None and cfg.disc_codes == "sampled")
    return LATENTS[spec.latent]()


# -- discriminator objectives ---------------------------------------------------------------------
class _Beta:
    """The VAIL multiplier beta as a 0-dim float64 tensor (kept on the device during an update)."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.set_beta(cfg.vail_beta_init)

    @property
    def beta_value(self) -> float:
        return float(self.beta)

    def set_beta(self, value: float) -> None:
        self.beta = torch.tensor(float(value), dtype=torch.float64)


class VailObjective(_Beta):
    """VAIL: BCE + beta * (mean KL of the bottleneck - I_c), then the dual step on beta. beta is
    kept as a 0-dim tensor during an update (no host round trip per step); ``beta_value`` reads it."""

    def __init__(self, cfg: TrainConfig) -> None:
        super().__init__(cfg)
        self.ic, self.beta_lr = cfg.vail_ic, cfg.vail_beta_lr

    def loss(self, bce: torch.Tensor, kl_expert: torch.Tensor, kl_policy: torch.Tensor, beta: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor]:
        kl_mean = 0.5 * (kl_expert.mean() + kl_policy.mean())
        return losses.vail_loss(bce, kl_mean, beta.to(bce.dtype), self.ic), kl_mean

    def after_step(self, kl_mean: torch.Tensor) -> None:
        self.beta = losses.vail_beta_update(self.beta, kl_mean.detach().double(), self.ic, self.beta_lr)


class BceObjective(_Beta):
    """Plain GAIL: the binary cross entropy alone (beta stays at its initial value, unused)."""

    def loss(self, bce, kl_expert, kl_policy, beta):
        return bce, torch.zeros((), dtype=bce.dtype)

    def after_step(self, kl_mean) -> None:
        pass


DISC_OBJECTIVES = {"vail": VailObjective, "gail": BceObjective}


def make_disc_objective(cfg: TrainConfig):
    return DISC_OBJECTIVES[cfg.discriminator](cfg)


# -- rewards --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RewardInputs:
    """One rollout batch as the reward parts see it (flat rows)."""
    obs: torch.Tensor
    actions: torch.Tensor          # effective actions (what the environment applied)
    z: torch.Tensor                # the episode codes
    disc_z: torch.Tensor           # what the discriminator is conditioned on
    policy_windows: Callable[[], torch.Tensor]   # the policy's own windows (computed on demand)
    between: torch.Tensor | None = None   # rows of between-coded episodes (BETWEEN_WINDOW); None when none
    dones: torch.Tensor | None = None     # (T, B) episode ends, rows being t * B + b


def gail_reward(nets: Nets, x: RewardInputs) -> tuple[torch.Tensor, dict[str, float]]:
    """r = -log(1 - D(s, a | z)) from the bottleneck mean (no sampling)."""
    logits, _ = nets.disc.logits_expert_is_high(x.obs, x.actions, x.disc_z, sample=False)
    return losses.reward_from_logits(logits), {}


class InfoReward:
    """InfoGAIL's mutual-information term: info_coef * log q(z | window of the policy's last steps)."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.coef = cfg.info_coef

    def __call__(self, nets: Nets, x: RewardInputs) -> tuple[torch.Tensor, dict[str, float]]:
        pmu, plv = nets.posterior(x.policy_windows())
        info = losses.gaussian_log_prob(x.z, pmu, 0.5 * plv)
        return self.coef * info, {"reward/info_mean": float(info.mean())}


def running_episode_mean(x: torch.Tensor, dones: torch.Tensor) -> torch.Tensor:
    """(T, B, d): at each step the mean of ``x`` over its episode's steps so far in this rollout
    (episodes as :func:`episode_starts` finds them; ``dones`` (T, B))."""
    starts = torch.from_numpy(episode_starts(dones.numpy()))
    out = torch.empty_like(x)
    total = torch.zeros_like(x[0])
    count = torch.zeros(x.shape[1], 1, dtype=x.dtype)
    for t in range(x.shape[0]):
        if t:
            fresh = (starts[t] == t).unsqueeze(-1)
            total = torch.where(fresh, torch.zeros_like(total), total)
            count = torch.where(fresh, torch.zeros_like(count), count)
        total = total + x[t]
        count = count + 1
        out[t] = total / count
    return out


class BetweenInfoReward:
    """``between_info_coef`` * exp(-|z - m_t|^2 / (2 s^2)) at every step t of a between-coded
    episode (0 elsewhere), s = ``between_info_scale`` and m_t the mean, over the episode's steps
    so far in this rollout, of the cVAE encoder's mean code of the policy's own window ending at
    each step.

    The discriminator has seen no expert behaviour at a code between two modes' and rewards the
    nearest mode's, so between-coded episodes learned to switch. The encoder is a judge that does
    see in between: on circle (seed 0) the mean code of circles of radii never demonstrated, 0.1
    to 0.4, moved on a smooth monotone path from the small circle's code to the large one's. One
    window's code is not such a judge: along one circle it varies with the phase (sd 0.37-0.54
    per axis on circle), so no behaviour brings every window near one code, and a reward per window
    left the slider switching (docs/interpolation_2026-12-21.md, 2026-12-25). A kernel keeps the
    reward bounded and positive, as the GAIL reward is, so no episode gains by ending early."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.coef, self.scale = cfg.between_info_coef, cfg.between_info_scale

    def __call__(self, nets: Nets, x: RewardInputs) -> tuple[torch.Tensor, dict[str, float]]:
        r = torch.zeros(x.z.shape[0], dtype=x.z.dtype)
        if x.between is None:
            return r, {}
        if x.dones is None:
            raise ValueError("BetweenInfoReward needs the rollout's dones to follow its episodes")
        T, B = x.dones.shape
        mu = nets.encoder(x.policy_windows())[0]
        m = running_episode_mean(mu.view(T, B, -1), x.dones).reshape(T * B, -1)
        d2 = (x.z[x.between] - m[x.between]).pow(2).sum(-1)
        r[x.between] = self.coef * torch.exp(-d2 / (2.0 * self.scale ** 2))
        return r, {"reward/between_info_mean": float(r[x.between].mean()),
                   "reward/between_code_distance": float(d2.sqrt().median())}


REWARDS = {"gail": lambda cfg: gail_reward, "info": InfoReward}


def make_reward(spec: ModelSpec, cfg: TrainConfig):
    """The model's reward: its parts summed (parts with weight 0 left out), with their stats; with
    ``between_info_coef`` the encoder's judgement of between-coded episodes is one more part."""
    parts = [REWARDS[name](cfg) for name in spec.reward]
    if cfg.between_info_coef > 0:
        if spec.latent != "encoder":
            raise ValueError(f"between_info_coef: model {spec.name!r} has no window encoder to judge with")
        parts.append(BetweenInfoReward(cfg))
    parts = [p for p in parts if getattr(p, "coef", 1.0) > 0]

    def reward(nets: Nets, x: RewardInputs) -> tuple[torch.Tensor, dict[str, float]]:
        total, stats = None, {}
        for part in parts:
            r, st = part(nets, x)
            total = r if total is None else total + r
            stats.update(st)
        return total, stats
    return reward


def episode_starts(dones: np.ndarray) -> np.ndarray:
    """(T, B) int64: the row at which each step's episode began in this rollout (row 0, or the
    row after a done)."""
    T, B = dones.shape
    start = np.zeros((T, B), dtype=np.int64)
    for t in range(1, T):
        start[t] = np.where(dones[t - 1], t, start[t - 1])
    return start


def policy_windows(obs: np.ndarray, actions: np.ndarray, dones: np.ndarray, window: int) -> np.ndarray:
    """The window ending at each rollout step: (T*B, window*(obs_dim+act_dim)), steps in time
    order, each [s, a] (the expert windows' layout). Steps before the episode's first step in
    this rollout repeat that first step (an episode begins at row 0 or after a done)."""
    T, B = dones.shape
    start = episode_starts(dones)
    t_idx = np.arange(T)[:, None, None] - (window - 1 - np.arange(window))[None, None, :]   # (T, 1, w)
    t_idx = np.maximum(t_idx, start[:, :, None])                                          # (T, B, w)
    b_idx = np.broadcast_to(np.arange(B)[None, :, None], t_idx.shape)
    feats = np.concatenate([obs[t_idx, b_idx], actions[t_idx, b_idx]], axis=-1)            # (T, B, w, od+ad)
    return np.ascontiguousarray(feats.reshape(T * B, -1), dtype=np.float32)
