"""The rollout record an actor hands to the learner (the in-process form of a trajectory message)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


PRIOR_WINDOW = -1
"""``window_idx`` of an episode whose code was drawn from the prior (``prior_episodes``): z = eps."""

BETWEEN_WINDOW = -2
"""``window_idx`` of an episode whose code lies between two demonstrations' (``between_episodes``):
z = eps, as for a prior-coded one; the learner tells them apart only to reward them differently
(``between_info_coef``)."""


@dataclass(frozen=True)
class Rollout:
    """``horizon`` steps of ``num_envs`` environments from one actor at one policy version.

    ``dones[t, b]`` is true when env b's episode ended with step t; row t+1 then belongs to a new
    episode with a new z. Each step carries the (window index, epsilon) its episode's z came from,
    z = mu(window) + sigma(window) * epsilon, so the learner can recompute z with gradients; an
    episode with window ``PRIOR_WINDOW`` had z = epsilon ~ N(0, I), one with ``BETWEEN_WINDOW``
    z = epsilon, a point between two demonstrations' codes.

    ``truncated[t, b]`` marks an episode end to bootstrap through: a time limit (a Gymnasium
    ``truncated``), or any end with ``bootstrap_terminations``; by default never on the kinematic
    tasks, whose ends are all terminal. The learner bootstraps through it with the
    value of the episode's final observation, the matching row of ``final_obs`` (rows in (t, b)
    order of the true ``truncated`` entries). Left out, none is truncated.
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
    truncated: np.ndarray | None = field(default=None)   # (T, B) bool, a subset of dones
    final_obs: np.ndarray | None = field(default=None)   # (j, obs_dim) float32, j = truncated.sum()

    def __post_init__(self) -> None:
        if self.obs.ndim != 3:
            raise ValueError(f"Rollout.obs must be (T, B, obs_dim), got shape {self.obs.shape}")
        T, B, od = self.obs.shape
        if self.truncated is None:
            object.__setattr__(self, "truncated", np.zeros((T, B), dtype=bool))
        if self.final_obs is None:
            object.__setattr__(self, "final_obs", np.zeros((0, od), dtype=np.float32))
        expect = {
            "actions": (T, B, None), "logp": (T, B), "dones": (T, B), "window_idx": (T, B),
            "eps": (T, B, None), "last_obs": (B, od), "truncated": (T, B), "final_obs": (None, od),
        }
        for name, shape in expect.items():
            arr = getattr(self, name)
            if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
                raise ValueError(f"Rollout.{name} has shape {arr.shape}, expected {shape} (None = any)")
        if len(self.final_obs) != int(np.count_nonzero(self.truncated)):
            raise ValueError(f"Rollout.final_obs has {len(self.final_obs)} rows, truncated marks "
                             f"{int(np.count_nonzero(self.truncated))} steps")

    @property
    def num_steps(self) -> int:
        return int(self.obs.shape[0] * self.obs.shape[1])
