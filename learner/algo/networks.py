"""Networks of mmgail (paper appendix B): 3-layer MLPs with 128 hidden units and ReLU.

- :class:`Policy`: diagonal Gaussian pi(a | s, z) with a learned, state-independent log-std (or a
  mixture of such Gaussians, ``policy_components``).
- :class:`ValueNet`: V(s, z), the discriminator's shape without the sigmoid.
- :class:`Discriminator`: D(s, a | z), the probability that (s, a) comes from the EXPERT
  (``logits_expert_is_high``), with a VAIL Gaussian bottleneck or, as a switch, plain GAIL.
- :class:`Encoder`: q(z | window) over a flattened window of expert (s, a) steps; outputs a mean
  and a log-variance.

Inputs are standardized with fixed statistics of the expert data (:class:`Normalizer`), stored
as buffers so they travel with the weights. The policy's Gaussian lives in the standardized
action space: ``log_prob`` and ``entropy`` are taken there, on both actor and learner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from common.gaussian import clamp_logvar, gaussian_kl_standard, pool_posteriors, reparameterize
from common.models import ModelSpec
from learner.algo.losses import gaussian_log_prob


def mlp(inp: int, hidden: int, out: int, layers: int = 3) -> nn.Sequential:
    """``layers`` fully connected layers, ReLU after all but the last."""
    mods: list[nn.Module] = []
    width = inp
    for _ in range(layers - 1):
        mods += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    mods.append(nn.Linear(width, out))
    return nn.Sequential(*mods)


class Normalizer(nn.Module):
    """Fixed per-feature standardization (x - mean) / std with statistics from expert data."""

    def __init__(self, mean: np.ndarray, std: np.ndarray) -> None:
        super().__init__()
        std = np.where(np.asarray(std) < 1e-6, 1.0, std)
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean), dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(np.asarray(std), dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def inverse(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean


@dataclass(frozen=True)
class Dims:
    obs_dim: int
    act_dim: int
    latent_dim: int
    window: int
    hidden: int

    @property
    def window_dim(self) -> int:
        return self.window * (self.obs_dim + self.act_dim)


class Policy(nn.Module):
    """pi(a | s, z) over STANDARDIZED actions: a diagonal Gaussian (``components = 1``, the
    paper's) or a mixture of ``components`` Gaussians with state- and code-dependent weights and one
    shared, state-independent log-std. The head's output (:meth:`head`) is the Gaussian's mean, or
    the K means followed by the K weight logits.

    A mixture can be two-valued at a state: where the demonstrations do either of two things from
    states the policy cannot tell apart (a lane change now or a step later), one Gaussian puts its
    mean between them, a small steer at every step that no demonstration makes."""

    def __init__(self, dims: Dims, obs_norm: Normalizer, act_norm: Normalizer, *,
                 log_std_init: float, log_std_min: float, components: int = 1, pick: str = "sample") -> None:
        super().__init__()
        if components < 1:
            raise ValueError(f"policy components={components}; expected at least 1")
        if pick not in ("sample", "likeliest"):
            raise ValueError(f"policy pick={pick!r}; expected 'sample' or 'likeliest'")
        self.pick = pick
        self.obs_norm, self.act_norm = obs_norm, act_norm
        self.components, self.act_dim = int(components), dims.act_dim
        out = dims.act_dim if components == 1 else components * (dims.act_dim + 1)
        self.net = mlp(dims.obs_dim + dims.latent_dim, dims.hidden, out)
        self.log_std = nn.Parameter(torch.full((dims.act_dim,), float(log_std_init)))
        self.log_std_min = float(log_std_min)

    def clamped_log_std(self) -> torch.Tensor:
        return self.log_std.clamp(min=self.log_std_min, max=2.0)

    def head(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """The head's output at (s, z): the standardized mean, or K means then K logits."""
        return self.net(torch.cat([self.obs_norm(obs), z], dim=-1))

    def split(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A mixture head's output as (means (..., K, act_dim), log-weights (..., K))."""
        k, a = self.components, self.act_dim
        return out[..., : k * a].reshape(*out.shape[:-1], k, a), torch.log_softmax(out[..., k * a:], dim=-1)

    def log_prob_normalized(self, u: torch.Tensor, out: torch.Tensor, log_std: torch.Tensor | None = None
                            ) -> torch.Tensor:
        """log pi(u) of standardized actions ``u`` under the head's output ``out``, summed over
        action dimensions; ``log_std``: :meth:`clamped_log_std`, when the caller has it already."""
        log_std = self.clamped_log_std() if log_std is None else log_std
        if self.components == 1:
            return gaussian_log_prob(u, out, log_std)
        means, log_w = self.split(out)
        return torch.logsumexp(log_w + gaussian_log_prob(u.unsqueeze(-2), means, log_std), dim=-1)

    def mixture_mean(self, out: torch.Tensor) -> torch.Tensor:
        """The policy's expected standardized action under the head's output ``out``."""
        if self.components == 1:
            return out
        means, log_w = self.split(out)
        return (log_w.exp().unsqueeze(-1) * means).sum(-2)

    def distribution(self, obs: torch.Tensor, z: torch.Tensor) -> torch.distributions.Normal:
        """The Gaussian over STANDARDIZED actions (one component only)."""
        if self.components != 1:
            raise ValueError("Policy.distribution is the one-Gaussian policy's; a mixture has no single Normal")
        mean = self.head(obs, z)
        return torch.distributions.Normal(mean, self.clamped_log_std().exp().expand_as(mean), validate_args=False)

    def log_prob(self, obs: torch.Tensor, z: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log pi(a | s, z) of raw actions, summed over action dimensions (standardized space)."""
        return self.log_prob_normalized(self.act_norm(actions), self.head(obs, z))

    def mean_action(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """The raw action of the Gaussian's mean; of a mixture, its likeliest component's mean."""
        out = self.head(obs, z)
        if self.components != 1:
            means, log_w = self.split(out)
            out = means[torch.arange(len(out)), log_w.argmax(-1)]
        return self.act_norm.inverse(out)

    def act(self, obs: torch.Tensor, z: torch.Tensor, *, deterministic: bool, rng: np.random.Generator
            ) -> torch.Tensor:
        """Raw actions for evaluation and generation. One Gaussian: its mean (``deterministic``) or
        a sample. A mixture: a component drawn by its weight from ``rng`` (``pick = "sample"``) or
        the likeliest one (``"likeliest"``), then its mean (``deterministic``) or a sample of it: the
        choice between components is behaviour, the noise within one is not."""
        if self.components == 1:
            if deterministic:
                return self.mean_action(obs, z)
            return self.act_norm.inverse(self.distribution(obs, z).sample())
        means, log_w = self.split(self.head(obs, z))
        if self.pick == "likeliest":
            pick = log_w.argmax(-1)
        else:
            cum = log_w.detach().exp().cumsum(-1).numpy()
            draw = rng.random(len(cum))[:, None] * cum[:, -1:]
            pick = torch.from_numpy(np.minimum((draw >= cum).sum(-1), self.components - 1))
        u = means[torch.arange(len(means)), pick]
        if not deterministic:
            noise = torch.from_numpy(rng.standard_normal(u.shape).astype(np.float32))
            u = u + self.clamped_log_std().exp() * noise
        return self.act_norm.inverse(u)


class ValueNet(nn.Module):
    def __init__(self, dims: Dims, obs_norm: Normalizer) -> None:
        super().__init__()
        self.obs_norm = obs_norm
        self.net = mlp(dims.obs_dim + dims.latent_dim, dims.hidden, 1)

    def forward(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([self.obs_norm(obs), z], dim=-1)).squeeze(-1)


class Discriminator(nn.Module):
    """D(s, a | z) = sigmoid(logit); the logit is high for EXPERT samples.

    kind='vail': a Gaussian bottleneck u ~ N(mu(s,a,z), sigma(s,a,z)) feeds a linear head;
    training samples u, rewards use u = mu. kind='gail': one MLP straight to the logit.
    """

    def __init__(self, dims: Dims, obs_norm: Normalizer, act_norm: Normalizer, *,
                 kind: str, bottleneck: int) -> None:
        super().__init__()
        if kind not in ("vail", "gail"):
            raise ValueError(f"discriminator kind={kind!r}; expected 'vail' or 'gail'")
        self.kind = kind
        self.obs_norm, self.act_norm = obs_norm, act_norm
        inp = dims.obs_dim + dims.act_dim + dims.latent_dim
        if kind == "vail":
            self.body = mlp(inp, dims.hidden, 2 * bottleneck)
            self.head = nn.Linear(bottleneck, 1)
        else:
            self.body = mlp(inp, dims.hidden, 1)
            self.head = None

    def _features(self, obs, actions, z) -> torch.Tensor:
        return torch.cat([self.obs_norm(obs), self.act_norm(actions), z], dim=-1)

    def logits_expert_is_high(self, obs, actions, z, *, sample: bool,
                              generator: torch.Generator | None = None, noise: torch.Tensor | None = None):
        """Returns (logits, kl) where kl is KL(E(u|s,a,z) || N(0,I)) per sample (zeros for gail).
        With ``sample``, u = mu + sigma * noise, the noise given or drawn from ``generator``."""
        return self.logits_from_features(self._features(obs, actions, z), sample=sample, generator=generator,
                                         noise=noise)

    def logits_from_features(self, features: torch.Tensor, *, sample: bool,
                             generator: torch.Generator | None = None, noise: torch.Tensor | None = None):
        """:meth:`logits_expert_is_high` from the normalized input row [obs, action, z] (what the
        gradient penalty differentiates against)."""
        h = self.body(features)
        if self.head is None:
            return h.squeeze(-1), torch.zeros(h.shape[0], device=h.device)
        mu, logvar = h.chunk(2, dim=-1)
        logvar = clamp_logvar(logvar)
        if sample:
            if noise is None:
                noise = torch.randn(mu.shape, generator=generator, device=mu.device)
            u = reparameterize(mu, logvar, noise)
        else:
            u = mu
        kl = gaussian_kl_standard(mu, logvar)
        return self.head(u).squeeze(-1), kl


class Encoder(nn.Module):
    """q(z | window): a window is ``window`` consecutive (s, a) steps, flattened step-major.

    ``hidden_columns``: observation columns the encoder does not see (each reads as its
    normalized mean, 0), kept in the ``obs_mask`` buffer so that a checkpoint carries them; a
    checkpoint from before the mask existed loads as seeing every column, as it was trained."""

    def __init__(self, dims: Dims, obs_norm: Normalizer, act_norm: Normalizer,
                 hidden_columns: tuple[int, ...] = ()) -> None:
        super().__init__()
        self.dims = dims
        self.obs_norm, self.act_norm = obs_norm, act_norm
        self.net = mlp(dims.window_dim, dims.hidden, 2 * dims.latent_dim)
        mask = torch.ones(dims.obs_dim)
        mask[list(hidden_columns)] = 0.0
        self.register_buffer("obs_mask", mask)
        self.hides = bool(hidden_columns)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        key = prefix + "obs_mask"
        if key not in state_dict:       # saved before the mask existed: that encoder saw every column
            state_dict[key] = torch.ones_like(self.obs_mask)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self.hides = not bool(self.obs_mask.all())

    def forward(self, windows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, logvar) of each window (n, window_dim), or of each set of windows (n, k,
        window_dim): the pooled posterior of its k windows (:func:`pool_posteriors`)."""
        if windows.dim() == 3:
            n, k = windows.shape[:2]
            mu, logvar = self.forward(windows.reshape(n * k, -1))
            return pool_posteriors(mu.view(n, k, -1), logvar.view(n, k, -1))
        d = self.dims
        w = windows.view(windows.shape[0], d.window, d.obs_dim + d.act_dim)
        obs = self.obs_norm(w[..., : d.obs_dim])
        if self.hides:
            obs = obs * self.obs_mask
        act = self.act_norm(w[..., d.obs_dim:])
        h = self.net(torch.cat([obs, act], dim=-1).flatten(1))
        mu, logvar = h.chunk(2, dim=-1)
        return mu, clamp_logvar(logvar)


class TrajectoryEncoder(nn.Module):
    """cvae-bc's q(z | whole trajectory): a 2-layer bidirectional GRU over the standardized (s, a)
    steps; the last layer's final forward and backward states -> (mu, logvar)."""

    def __init__(self, dims: Dims, obs_norm: Normalizer, act_norm: Normalizer, hidden: int) -> None:
        super().__init__()
        self.dims = dims
        self.obs_norm, self.act_norm = obs_norm, act_norm
        self.gru = nn.GRU(dims.obs_dim + dims.act_dim, hidden, num_layers=2, bidirectional=True, batch_first=True)
        self.head = nn.Linear(2 * hidden, 2 * dims.latent_dim)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor, lengths: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (n, L, obs_dim), actions (n, L, act_dim) zero-padded after ``lengths`` (n,)."""
        x = torch.cat([self.obs_norm(obs), self.act_norm(actions)], dim=-1)
        packed = nn.utils.rnn.pack_padded_sequence(x, lengths.cpu(), batch_first=True, enforce_sorted=False)
        _, h = self.gru(packed)                     # (layers * 2, n, hidden)
        mu, logvar = self.head(torch.cat([h[-2], h[-1]], dim=-1)).chunk(2, dim=-1)
        return mu, clamp_logvar(logvar)


class Nets(nn.Module):
    """All learner networks of one model, sharing the normalizers.

    Every model has policy, value, discriminator and window encoder (so checkpoints share one
    layout); the model spec's ``extra_nets`` add InfoGAIL's posterior (the encoder's
    architecture) or cVAE-BC's GRU trajectory encoder. :meth:`used_modules` names what the model
    actually trains and uses (its ``trained`` networks).
    """

    def __init__(self, dims: Dims, *, obs_mean, obs_std, act_mean, act_std, log_std_init: float,
                 log_std_min: float, policy_components: int = 1, policy_pick: str = "sample", disc_kind: str, vail_dim: int, model: ModelSpec,
                 gru_hidden: int = 128, encoder_hidden_columns: tuple[int, ...] = (), code_per: int = 1) -> None:
        super().__init__()
        self.dims = dims
        self.spec = model
        self.code_per = code_per    # windows whose pooled posterior makes one code (episode_code)
        obs_norm = Normalizer(obs_mean, obs_std)
        act_norm = Normalizer(act_mean, act_std)
        self.policy = Policy(dims, obs_norm, act_norm, log_std_init=log_std_init, log_std_min=log_std_min,
                             components=policy_components, pick=policy_pick)
        self.value = ValueNet(dims, obs_norm)
        self.disc = Discriminator(dims, obs_norm, act_norm, kind=disc_kind, bottleneck=vail_dim)
        self.encoder = Encoder(dims, obs_norm, act_norm, encoder_hidden_columns)
        extra = {"posterior": lambda: Encoder(dims, obs_norm, act_norm),
                 "traj_encoder": lambda: TrajectoryEncoder(dims, obs_norm, act_norm, gru_hidden)}
        for name in model.extra_nets:
            setattr(self, name, extra[name]())

    @property
    def latent_from_prior(self) -> bool:
        return self.spec.latent_from_prior

    def used_modules(self) -> dict[str, nn.Module]:
        """The networks this model trains (what its model size counts)."""
        return {name: getattr(self, name) for name in self.spec.trained}

    def actor_weights(self) -> dict[str, np.ndarray]:
        """What an actor needs to act: policy and encoder, as float32 numpy arrays. For models
        with z from the prior a ``latent.prior`` flag makes the actor's encoder give mu = 0,
        logvar = 0, so z = mu + sigma * eps = eps ~ N(0, I)."""
        out = {}
        for prefix, mod in (("policy", self.policy), ("encoder", self.encoder)):
            for k, v in mod.state_dict().items():
                out[f"{prefix}.{k}"] = v.detach().cpu().numpy().astype(np.float32, copy=True)
        out["policy.log_std"] = self.policy.clamped_log_std().detach().cpu().numpy().astype(np.float32)
        if self.latent_from_prior:
            out["latent.prior"] = np.ones(1, dtype=np.float32)
        return out
