"""Behaviour-cloning objectives (models with ``trainer = "bc"``), chosen by ``bc_objective``.

Each is a function ``(state) -> (loss, nll, stats)`` of a :class:`~learner.algo.state.LearnerState`
on fresh expert draws; :class:`BCTrainer` takes the optimizer step.
"""

from __future__ import annotations

import time

import torch

from common.gaussian import gaussian_kl_standard, reparameterize
from learner.algo.steps import _clip_step, _max_norm


def prior_nll(state) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """``bc_batch`` expert (s, a) pairs, z ~ N(0, I): -mean log pi(a | s, z)."""
    cfg, policy = state.cfg, state.nets.policy
    es, ea, _ = state.sampler.expert_steps(cfg.bc_batch)
    obs, act = torch.from_numpy(es), torch.from_numpy(ea)
    z = torch.randn((len(obs), cfg.latent_dim), generator=state.gen)
    nll = -policy.log_prob_normalized(policy.act_norm(act), policy.head(obs, z)).mean()
    return nll, nll, {}


def trajectory_cvae(state) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """``cvae_bc_trajectories`` whole expert trajectories, z ~ q(z | trajectory) from the GRU
    encoder: NLL of every step + kl_coef * KL(q || N(0, I))."""
    cfg, nets, ex = state.cfg, state.nets, state.expert
    traj = state.rng.choice(ex.num_trajectories, size=min(cfg.cvae_bc_trajectories, ex.num_trajectories),
                              replace=False)
    obs, act, lens = (torch.from_numpy(a) for a in ex.padded_trajectories(traj))
    mu, logvar = nets.traj_encoder(obs, act, lens)
    z = reparameterize(mu, logvar, torch.randn(mu.shape, generator=state.gen))
    mask = torch.arange(obs.shape[1])[None, :] < lens[:, None]
    logp = nets.policy.log_prob_normalized(nets.policy.act_norm(act[mask]),
                                           nets.policy.head(obs[mask], z.repeat_interleave(lens, dim=0)))
    nll = -logp.mean()
    kl = gaussian_kl_standard(mu, logvar).mean()
    return nll + cfg.kl_coef * kl, nll, {"loss/cvae_kl": float(kl.detach()), "bc/trajectories": float(len(traj))}


BC_OBJECTIVES = {"prior_nll": prior_nll, "trajectory_cvae": trajectory_cvae}


class BCTrainer:
    """Updates a :class:`~learner.algo.state.LearnerState` by maximum likelihood on expert data
    (models with ``trainer = "bc"``): one step of the model's ``bc_objective`` per call."""

    def __init__(self, state) -> None:
        self.state = state
        self.objective = BC_OBJECTIVES[state.model.bc_objective]

    def step(self) -> dict[str, float]:
        """One maximum-likelihood step of the model's ``bc_objective``."""
        t0 = time.perf_counter()
        loss, nll, stats = self.objective(self.state)
        gnorm = _clip_step(self.state.optimizers["bc"], self.state.params["bc"], loss, _max_norm(self.state.cfg))
        if gnorm is None:
            self.state.skipped_steps += 1
        self.state.advance_version()
        log_std = float(self.state.nets.policy.clamped_log_std().mean().detach())
        stats.update({"loss/bc_nll": float(nll.detach()), "loss/total": float(loss.detach()),
                      "ppo/grad_norm": float("nan") if gnorm is None else gnorm,
                      "learner/skipped_steps": float(gnorm is None), "policy/log_std": log_std,
                      "policy/version": float(self.state.version), "time/update_s": time.perf_counter() - t0})
        return stats
