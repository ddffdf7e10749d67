"""Behaviour-cloning objectives (models with ``trainer = "bc"``), chosen by ``bc_objective``.

Each is a function ``(learner) -> (loss, nll, stats)`` on fresh expert draws; the learner takes
the optimizer step (:meth:`learner.algo.learner.Learner.bc_step`).
"""

from __future__ import annotations

import torch

from common.gaussian import gaussian_kl_standard, reparameterize
from learner.algo import losses


def prior_nll(learner) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """``bc_batch`` expert (s, a) pairs, z ~ N(0, I): -mean log pi(a | s, z)."""
    cfg, policy = learner.cfg, learner.nets.policy
    es, ea, _ = learner.sampler.expert_steps(cfg.bc_batch)
    obs, act = torch.from_numpy(es), torch.from_numpy(ea)
    z = torch.randn((len(obs), cfg.latent_dim), generator=learner.gen)
    nll = -losses.gaussian_log_prob(policy.act_norm(act), policy.normalized_mean(obs, z),
                                    policy.clamped_log_std()).mean()
    return nll, nll, {}


def trajectory_cvae(learner) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """``cvae_bc_trajectories`` whole expert trajectories, z ~ q(z | trajectory) from the GRU
    encoder: NLL of every step + kl_coef * KL(q || N(0, I))."""
    cfg, nets, ex = learner.cfg, learner.nets, learner.expert
    traj = learner.rng.choice(ex.num_trajectories, size=min(cfg.cvae_bc_trajectories, ex.num_trajectories),
                              replace=False)
    obs, act, lens = (torch.from_numpy(a) for a in ex.padded_trajectories(traj))
    mu, logvar = nets.traj_encoder(obs, act, lens)
    z = reparameterize(mu, logvar, torch.randn(mu.shape, generator=learner.gen))
    mask = torch.arange(obs.shape[1])[None, :] < lens[:, None]
    logp = losses.gaussian_log_prob(nets.policy.act_norm(act[mask]),
                                    nets.policy.normalized_mean(obs[mask], z.repeat_interleave(lens, dim=0)),
                                    nets.policy.clamped_log_std())
    nll = -logp.mean()
    kl = gaussian_kl_standard(mu, logvar).mean()
    return nll + cfg.kl_coef * kl, nll, {"loss/cvae_kl": float(kl.detach()), "bc/trajectories": float(len(traj))}


BC_OBJECTIVES = {"prior_nll": prior_nll, "trajectory_cvae": trajectory_cvae}
