"""Policy and encoder forward passes in numpy, from the weights :meth:`learner.algo.networks.Nets.actor_weights`
publishes. Rollout actors use this so they never import torch (~275 MiB per process saved)."""

from __future__ import annotations

import math

import numpy as np

from common.gaussian import clamp_logvar, pool_posteriors


def _layers(weights: dict[str, np.ndarray], prefix: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (transposed weight, bias) of each linear layer under ``prefix``, in order."""
    idx = sorted({int(k[len(prefix):].split(".")[0]) for k in weights
                  if k.startswith(prefix) and k.endswith(".weight")})
    return [(weights[f"{prefix}{i}.weight"].T, weights[f"{prefix}{i}.bias"]) for i in idx]


def _np_mlp(layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray) -> np.ndarray:
    for j, (wt, b) in enumerate(layers):
        x = x @ wt + b
        if j < len(layers) - 1:
            np.maximum(x, 0.0, out=x)
    return x


class NumpyActorModel:
    """Policy and encoder forward passes in numpy from :meth:`Nets.actor_weights`."""

    def __init__(self, weights: dict[str, np.ndarray], *, obs_dim: int, act_dim: int,
                 latent_dim: int, window: int) -> None:
        self.w = weights
        self.obs_dim, self.act_dim, self.latent_dim, self.window = obs_dim, act_dim, latent_dim, window
        self.obs_mean, self.obs_std = weights["policy.obs_norm.mean"], weights["policy.obs_norm.std"]
        self.act_mean, self.act_std = weights["policy.act_norm.mean"], weights["policy.act_norm.std"]
        self.log_std = weights["policy.log_std"]
        self.std = np.exp(self.log_std)
        self._policy = _layers(weights, "policy.net.")     # looked up once, not at every step
        out = self._policy[-1][1].shape[0]     # the head: act_dim means, or K * (act_dim + 1) for K components
        if out != act_dim and out % (act_dim + 1):
            raise ValueError(f"policy head of {out} outputs fits neither one Gaussian nor a mixture over "
                             f"{act_dim} action dimensions")
        self.components = 1 if out == act_dim else out // (act_dim + 1)
        self._encoder = _layers(weights, "encoder.net.")
        mask = weights.get("encoder.obs_mask")      # columns the encoder does not see (0); absent: none
        self.enc_mask = None if mask is None or np.all(mask == 1.0) else np.asarray(mask, dtype=np.float32)

    def encode(self, windows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mu, logvar) of each window (n, window_dim), or the pooled posterior of each set of
        windows (n, k, window_dim), as the learner's encoder gives them."""
        if windows.ndim == 3:
            n, k = windows.shape[:2]
            mu, logvar = self.encode(windows.reshape(n * k, -1))
            return pool_posteriors(mu.reshape(n, k, -1), logvar.reshape(n, k, -1))
        n = windows.shape[0]
        if "latent.prior" in self.w:     # z comes from N(0, I): mu = 0, logvar = 0
            z = np.zeros((n, self.latent_dim), dtype=np.float32)
            return z, z.copy()
        w = windows.reshape(n, self.window, self.obs_dim + self.act_dim)
        obs = (w[..., : self.obs_dim] - self.obs_mean) / self.obs_std
        if self.enc_mask is not None:
            obs = obs * self.enc_mask
        act = (w[..., self.obs_dim:] - self.act_mean) / self.act_std
        h = _np_mlp(self._encoder, np.concatenate([obs, act], -1).reshape(n, -1).astype(np.float32))
        mu, logvar = h[:, : self.latent_dim], clamp_logvar(h[:, self.latent_dim:])
        return mu, logvar

    def act(self, obs: np.ndarray, z: np.ndarray, rng: np.random.Generator | None,
            deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Returns (raw actions, log-probs in the standardized space)."""
        x = np.concatenate([(obs - self.obs_mean) / self.obs_std, z], -1).astype(np.float32)
        mean = _np_mlp(self._policy, x)
        if self.components > 1:
            return self._act_mixture(mean, rng, deterministic)
        if deterministic or rng is None:
            u = mean
        else:
            u = mean + self.std * rng.standard_normal(mean.shape).astype(np.float32)
        logp = (-0.5 * ((u - mean) / self.std) ** 2 - self.log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        return u * self.act_std + self.act_mean, logp.astype(np.float32)

    def _act_mixture(self, out: np.ndarray, rng: np.random.Generator | None, deterministic: bool
                     ) -> tuple[np.ndarray, np.ndarray]:
        """A mixture head's action: a component drawn by its weight (the likeliest one without
        ``rng``), its mean plus noise unless ``deterministic``; the log-prob is the mixture's."""
        k, a, n = self.components, self.act_dim, out.shape[0]
        means = out[:, : k * a].reshape(n, k, a)
        logits = out[:, k * a:].astype(np.float64)
        log_w = logits - logits.max(-1, keepdims=True)
        log_w -= np.log(np.exp(log_w).sum(-1, keepdims=True))
        if rng is None:
            pick = log_w.argmax(-1)
        else:
            cum = np.exp(log_w).cumsum(-1)
            pick = np.minimum((rng.random(n)[:, None] * cum[:, -1:] >= cum).sum(-1), k - 1)
        u = means[np.arange(n), pick]
        if not deterministic and rng is not None:
            u = u + self.std * rng.standard_normal(u.shape).astype(np.float32)
        comp = (-0.5 * ((u[:, None, :] - means) / self.std) ** 2 - self.log_std
                - 0.5 * math.log(2 * math.pi)).sum(-1) + log_w
        top = comp.max(-1)
        logp = top + np.log(np.exp(comp - top[:, None]).sum(-1))
        return u * self.act_std + self.act_mean, logp.astype(np.float32)
