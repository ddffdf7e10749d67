"""The rollout record an actor hands to the learner (the in-process form of a trajectory message)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


PRIOR_WINDOW = -1
"""``window_idx`` of an episode whose code was drawn from the prior (``prior_episodes``): z = eps."""


@dataclass(frozen=True)
class Rollout:
    """``horizon`` steps of ``num_envs`` environments from one actor at one policy version.

    ``dones[t, b]`` is true when env b's episode ended with step t; row t+1 then belongs to a new
    episode with a new z. Each step carries the (window index, epsilon) its episode's z came from,
    z = mu(window) + sigma(window) * epsilon, so the learner can recompute z with gradients; an
    episode with window ``PRIOR_WINDOW`` had z = epsilon ~ N(0, I).
    """

    actor: int
    version: int
    obs: np.ndarray          # (T, B, obs_dim) float32
    actions: np.ndarray      # (T, B, act_dim) float32, raw policy samples
    logp: np.ndarray         # (T, B) float32, log pi at the acting version (standardized space)
    dones: np.ndarray        # (T, B) bool
    window_idx: np.ndarray   # (T, B) int64
    eps: np.ndarray          # (T, B, latent_dim) float32
    last_obs: np.ndarray     # (B, obs_dim) float32, state after the last step
    episode_lengths: np.ndarray  # (k,) int64 lengths of the episodes that ended in this rollout

    def __post_init__(self) -> None:
        if self.obs.ndim != 3:
            raise ValueError(f"Rollout.obs must be (T, B, obs_dim), got shape {self.obs.shape}")
        T, B, od = self.obs.shape
        expect = {
            "actions": (T, B, None), "logp": (T, B), "dones": (T, B), "window_idx": (T, B),
            "eps": (T, B, None), "last_obs": (B, od),
        }
        for name, shape in expect.items():
            arr = getattr(self, name)
            if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
                raise ValueError(f"Rollout.{name} has shape {arr.shape}, expected {shape} (None = any)")

    @property
    def num_steps(self) -> int:
        return int(self.obs.shape[0] * self.obs.shape[1])
