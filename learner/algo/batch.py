"""The rollouts of one update, stacked: what the adversarial trainer reads."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Sequence

import numpy as np
import torch

from common.envs import KinematicSpec
from common.expert_arrays import ExpertArrays, code_features
from common.trajectory import BETWEEN_WINDOW, Rollout
from learner.algo.adversarial import policy_windows


@dataclass
class RolloutBatch:
    """The rollouts of one update, stacked (T, B) in actor order and flattened to N = T*B rows."""
    T: int
    B: int
    obs: torch.Tensor            # (N, obs_dim)
    actions: torch.Tensor        # (N, act_dim), as sampled
    eff_actions: torch.Tensor    # (N, act_dim), as the environment applied them
    logp_old: torch.Tensor       # (N,) behaviour policy's log-probabilities
    dones: torch.Tensor          # (T, B)
    windows: torch.Tensor        # (N, window_dim) expert window of each step's episode code, or its set
    eps: torch.Tensor            # (N, latent)
    prior: torch.Tensor | None   # (N,) bool: rows of prior- and between-coded episodes (z = eps); None when none
    last_obs: torch.Tensor       # (B, obs_dim)
    truncated: torch.Tensor | None   # (T, B) bool: ends by a time limit; None when there are none
    final_obs: torch.Tensor | None   # (j, obs_dim) their final observations, in (t, b) order
    episode_lengths: np.ndarray
    window: int
    _obs_np: np.ndarray
    _eff_np: np.ndarray
    _dones_np: np.ndarray
    between: torch.Tensor | None = None   # (N,) bool: rows of between-coded episodes; None when there are none

    @property
    def N(self) -> int:
        return self.T * self.B

    @cached_property
    def policy_windows(self) -> torch.Tensor:
        """The policy's own window ending at each step (InfoGAIL's posterior reads these)."""
        T, B = self.T, self.B
        return torch.from_numpy(policy_windows(self._obs_np, self._eff_np.reshape(T, B, -1), self._dones_np,
                                               self.window))

    @classmethod
    def stack(cls, rollouts: Sequence[Rollout], spec: KinematicSpec, expert: ExpertArrays, code_per: int = 1
              ) -> "RolloutBatch":
        """``code_per`` windows make one code (see :data:`common.expert_arrays.CODE_WINDOWS`):
        with more than 1, ``windows`` holds each row's set of them, (N, code_per, window_dim)."""
        rollouts = sorted(rollouts, key=lambda r: r.actor)
        cat = lambda name: np.concatenate([getattr(r, name) for r in rollouts], axis=1)  # noqa: E731
        obs_np, act_np, dones_np = cat("obs"), cat("actions"), cat("dones")
        T, B = obs_np.shape[:2]
        N = T * B
        eff_np = spec.effective_action(act_np.reshape(N, -1)).astype(np.float32)
        win = cat("window_idx").reshape(N)
        prior, between = win < 0, win == BETWEEN_WINDOW
        trunc_np = cat("truncated")
        final = None
        if trunc_np.any():   # each actor's rows are in its own (t, b) order: put them in the batch's
            rows, col0 = [], 0
            for r in rollouts:
                t, b_local = np.nonzero(r.truncated)
                rows.append(t * B + col0 + b_local)
                col0 += r.truncated.shape[1]
            order = np.argsort(np.concatenate(rows), kind="stable")
            final = torch.from_numpy(np.concatenate([r.final_obs for r in rollouts])[order])
        return cls(T=T, B=B, obs=torch.from_numpy(obs_np.reshape(N, -1)),
                   actions=torch.from_numpy(act_np.reshape(N, -1)), eff_actions=torch.from_numpy(eff_np),
                   logp_old=torch.from_numpy(cat("logp").reshape(N)), dones=torch.from_numpy(dones_np),
                   windows=torch.from_numpy(code_features(expert, np.maximum(win, 0), code_per)),
                   eps=torch.from_numpy(cat("eps").reshape(N, -1)),
                   prior=torch.from_numpy(prior) if prior.any() else None,
                   last_obs=torch.from_numpy(np.concatenate([r.last_obs for r in rollouts], axis=0)),
                   truncated=torch.from_numpy(trunc_np) if final is not None else None, final_obs=final,
                   episode_lengths=np.concatenate([r.episode_lengths for r in rollouts]), window=expert.window,
                   _obs_np=obs_np, _eff_np=eff_np, _dones_np=dones_np,
                   between=torch.from_numpy(between) if between.any() else None)

