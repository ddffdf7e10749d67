"""The learner state and its update: GAIL (VAIL discriminator) + PPO jointly with the model's
representation terms (for ``ours``: the cVAE term and the contrastive loss).

The model (``cfg.model``, see ``common/models.py``) chooses the parts: the latent source, the
discriminator objective, the reward and the joint terms (``learner/algo/adversarial.py``,
``learner/algo/terms.py``). :meth:`Learner.update` reads top to bottom as the algorithm:

  1. stack the rollouts; the episode codes z are recomputed from each step's (window, epsilon);
  2. relabel rewards with the CURRENT discriminator (r = -log(1 - D), D = sigmoid(logit), the
     logit high for expert samples), values and GAE;
  3. update the discriminator (expert label 1, policy label 0; VAIL's beta dual step);
  4. jointly update policy and encoder: PPO-clip - lambda_H * entropy + the joint terms (cVAE:
     lambda_1 * (NLL + beta_kl * KL), contrastive: lambda_2 * L_sia); z is recomputed with
     gradients, so the PPO term trains the encoder too. The value net has its own optimizer.

It returns a flat dict of namespaced float metrics.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from functools import cached_property
from typing import Sequence

import numpy as np
import torch

from common.config import TrainConfig
from common.envs import KinematicSpec
from common.expert_arrays import ExpertArrays
from common.models import model_spec
from common.trajectory import Rollout
from learner.algo import losses
from learner.algo.adversarial import (RewardInputs, make_disc_objective, make_latent, make_reward,
                                      policy_windows)
from learner.algo.bc import BC_OBJECTIVES
from learner.algo.networks import Dims, Nets
from learner.algo.sampler import ExpertSampler
from learner.algo.terms import Draw, StepContext, make_terms


def build_nets(cfg: TrainConfig, spec: KinematicSpec, expert: ExpertArrays) -> Nets:
    dims = Dims(obs_dim=spec.obs_dim, act_dim=spec.act_dim, latent_dim=cfg.latent_dim,
                window=cfg.window, hidden=cfg.hidden)
    return Nets(dims, obs_mean=expert.states.mean(0), obs_std=expert.states.std(0),
                act_mean=expert.actions.mean(0), act_std=expert.actions.std(0),
                log_std_init=cfg.log_std_init, log_std_min=cfg.log_std_min,
                disc_kind=cfg.discriminator, vail_dim=cfg.vail_dim, model=model_spec(cfg.model),
                gru_hidden=cfg.gru_hidden)


def _params(nets: Nets, names: Sequence[str]) -> list[torch.nn.Parameter]:
    """The parameters of the named networks, each once (the normalizers are shared buffers)."""
    found = {id(p): p for n in names for p in getattr(nets, n).parameters()}
    return list(found.values())


def _max_norm(cfg: TrainConfig) -> float:
    return cfg.max_grad_norm if cfg.max_grad_norm > 0 else float("inf")


def _clip_step(opt: torch.optim.Optimizer, params: list[torch.nn.Parameter], loss: torch.Tensor,
               max_norm: float) -> float:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
    opt.step()
    return float(norm)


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
    windows: torch.Tensor        # (N, window_dim) expert window of each step's episode code
    eps: torch.Tensor            # (N, latent)
    last_obs: torch.Tensor       # (B, obs_dim)
    episode_lengths: np.ndarray
    window: int
    _obs_np: np.ndarray
    _eff_np: np.ndarray
    _dones_np: np.ndarray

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
    def stack(cls, rollouts: Sequence[Rollout], spec: KinematicSpec, expert: ExpertArrays) -> "RolloutBatch":
        rollouts = sorted(rollouts, key=lambda r: r.actor)
        cat = lambda name: np.concatenate([getattr(r, name) for r in rollouts], axis=1)  # noqa: E731
        obs_np, act_np, dones_np = cat("obs"), cat("actions"), cat("dones")
        T, B = obs_np.shape[:2]
        N = T * B
        eff_np = spec.effective_action(act_np.reshape(N, -1)).astype(np.float32)
        return cls(T=T, B=B, obs=torch.from_numpy(obs_np.reshape(N, -1)),
                   actions=torch.from_numpy(act_np.reshape(N, -1)), eff_actions=torch.from_numpy(eff_np),
                   logp_old=torch.from_numpy(cat("logp").reshape(N)), dones=torch.from_numpy(dones_np),
                   windows=torch.from_numpy(expert.window_features(cat("window_idx").reshape(N))),
                   eps=torch.from_numpy(cat("eps").reshape(N, -1)),
                   last_obs=torch.from_numpy(np.concatenate([r.last_obs for r in rollouts], axis=0)),
                   episode_lengths=np.concatenate([r.episode_lengths for r in rollouts]), window=expert.window,
                   _obs_np=obs_np, _eff_np=eff_np, _dones_np=dones_np)


class _Stats:
    """Per-step statistics, averaged per update."""

    def __init__(self) -> None:
        self.values: dict[str, list[float]] = {}

    def add(self, items: dict) -> None:
        for k, v in items.items():
            self.values.setdefault(k, []).append(float(v))

    def means(self) -> dict[str, float]:
        return {k: float(np.mean(v)) for k, v in self.values.items() if v}


class Learner:
    """Holds the networks, optimizers, the discriminator objective's state (VAIL beta) and the
    learner's random state; the model spec decides which parts are in play."""

    def __init__(self, cfg: TrainConfig, spec: KinematicSpec, expert: ExpertArrays) -> None:
        self.cfg, self.spec, self.expert = cfg, spec, expert
        self.model = model_spec(cfg.model)
        torch.manual_seed(cfg.seed)
        self.nets = build_nets(cfg, spec, expert)
        self.pe_params = _params(self.nets, self.model.joint_params)
        self.opt_pe = torch.optim.Adam(self.pe_params, lr=cfg.lr, fused=True)
        self.v_params = list(self.nets.value.parameters())
        self.opt_v = torch.optim.Adam(self.v_params, lr=cfg.value_lr, fused=True)
        self.opt_d = torch.optim.Adam(self.nets.disc.parameters(), lr=cfg.disc_lr, fused=True)
        self.opt_bc = None
        if self.model.bc_objective is not None:
            self.bc_params = _params(self.nets, self.model.bc_params)
            self.opt_bc = torch.optim.Adam(self.bc_params, lr=cfg.bc_lr, fused=True)
            self.bc_objective = BC_OBJECTIVES[self.model.bc_objective]
        else:
            self.latent = make_latent(self.model)
            self.reward = make_reward(self.model, cfg)
        self.disc_objective = make_disc_objective(cfg)
        self.terms = make_terms(self.model.joint_terms, cfg)
        self.rng = np.random.default_rng([cfg.seed, 7])
        self.sampler = ExpertSampler(expert, self.rng)
        self.gen = torch.Generator().manual_seed(cfg.seed + 11)
        self.version = 0            # policy version = number of updates applied
        self._S = torch.from_numpy(expert.states)
        self._A = torch.from_numpy(expert.actions)

    @property
    def beta(self) -> float:
        return self.disc_objective.beta

    def _windows(self, idx: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(self.expert.window_features(idx))

    def actor_weights(self) -> dict[str, np.ndarray]:
        return self.nets.actor_weights()

    # -- the joint step's forward pass ---------------------------------------------------------
    def joint_forward(self, ppo: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
                      policy_windows: torch.Tensor | None = None):
        """The encoder and policy passes of one joint step, batched by name: ONE encoder pass over
        every window the step needs (the PPO minibatch's, when its codes come from the encoder,
        and each term's) and ONE policy pass over every (s, z) row.

        ``ppo`` = (windows, eps, obs) of the PPO minibatch, or None for the terms alone. Returns
        (sum of the terms' weighted losses, their stats, z of the PPO rows, standardized policy
        means of the PPO rows); the last two are None without ``ppo``.
        """
        nets = self.nets
        terms = [t for t in self.terms if ppo is not None or not t.needs_rollout]
        draws: dict[str, Draw] = {t.name: t.draw(self.sampler) for t in terms}
        windows = {n: self._windows(d.windows) for n, d in draws.items() if d.windows is not None}
        if ppo is not None and self.latent.encodes_windows:
            windows = {"ppo": ppo[0], **windows}
        enc = _batched(nets.encoder, windows)
        ctx = StepContext(nets=nets, expert_states=self._S, expert_actions=self._A, gen=self.gen,
                          policy_windows=policy_windows)
        rows: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        if ppo is not None:
            ctx.ppo_z = self.latent.code(enc.get("ppo"), ppo[1])
            rows["ppo"] = (ppo[2], ctx.ppo_z)
        for t in terms:
            r = t.policy_rows(draws[t.name], enc.get(t.name), ctx)
            if r is not None:
                rows[t.name] = r
        means = _batched_policy_means(nets, rows)
        loss, stats = torch.zeros(()), {}
        for t in terms:
            term_loss, st = t.loss(draws[t.name], enc.get(t.name), means.get(t.name), ctx)
            loss = loss + term_loss
            stats.update(st)
        return loss, stats, ctx.ppo_z, means.get("ppo")

    def representation_loss(self) -> tuple[torch.Tensor, dict[str, float]]:
        """The joint terms that need no rollouts (cVAE, contrastive), on fresh expert draws."""
        loss, stats, _, _ = self.joint_forward()
        return loss, {k: float(v) for k, v in stats.items()}

    def representation_step(self) -> dict[str, float]:
        """One optimizer step on :meth:`representation_loss` alone."""
        loss, stats = self.representation_loss()
        _clip_step(self.opt_pe, self.pe_params, loss, _max_norm(self.cfg))
        return stats

    # -- the update ------------------------------------------------------------------------
    def update(self, rollouts: Sequence[Rollout]) -> dict[str, float]:
        if self.model.trainer != "adversarial":
            raise RuntimeError(f"update: model {self.model.name!r} is trained by {self.model.trainer}, not from "
                               "rollouts")
        t0 = time.perf_counter()
        # 1. stack; recompute z from (window, epsilon) -------------------------------------------
        b = RolloutBatch.stack(rollouts, self.spec, self.expert)
        # 2. rewards from the current discriminator, values, GAE ---------------------------------
        with torch.no_grad():
            enc = self.nets.encoder(b.windows) if self.latent.encodes_windows else None
            z = self.latent.code(enc, b.eps)
            dz = self.latent.disc_code(z)
            rewards, r_stats = self.reward(self.nets, RewardInputs(
                obs=b.obs, actions=b.eff_actions, z=z, disc_z=dz, policy_windows=lambda: b.policy_windows))
            rewards = rewards.view(b.T, b.B)
            values = self.nets.value(b.obs, z).view(b.T, b.B)
            last_values = self.nets.value(b.last_obs, z.view(b.T, b.B, -1)[-1])
            adv, returns = losses.gae(rewards * self.cfg.reward_scale, values, b.dones, last_values,
                                      self.cfg.gamma, self.cfg.gae_lambda)
        # 3. discriminator; 4. policy + encoder (and value) ----------------------------------------
        d_stats = self._update_discriminator(b, dz)
        p_stats = self._update_policy_encoder(b, adv.reshape(b.N), returns.reshape(b.N))
        self.version += 1
        metrics = {**d_stats, **p_stats}
        metrics.update({
            "disc/vail_beta": self.beta,
            "reward/mean": float(rewards.mean()),
            **r_stats,
            "value/mean": float(values.mean()),
            "policy/log_std": float(self.nets.policy.clamped_log_std().mean().detach()),
            "policy/version": float(self.version),
            "rollout/steps": float(b.N),
            "rollout/episodes": float(len(b.episode_lengths)),
            "time/update_s": time.perf_counter() - t0,
        })
        if len(b.episode_lengths):
            metrics["rollout/episode_length"] = float(b.episode_lengths.mean())
        return metrics

    def _update_discriminator(self, b: RolloutBatch, dz: torch.Tensor) -> dict[str, float]:
        """Expert (s, a | the mean code of a window of the same trajectory) against the policy's
        (s, a | episode code); ``disc_epochs`` passes of ``disc_minibatch``."""
        cfg, nets, obj = self.cfg, self.nets, self.disc_objective
        stats = _Stats()
        for _ in range(cfg.disc_epochs):
            perm = torch.randperm(b.N, generator=self.gen)
            for start in range(0, b.N, cfg.disc_minibatch):
                mb = perm[start:start + cfg.disc_minibatch]
                es, ea, ewin = self.sampler.expert_steps(len(mb))
                with torch.no_grad():
                    ez = self.latent.expert_disc_code(nets, lambda: self._windows(ewin), len(mb), cfg.latent_dim)
                le, kl_e = nets.disc.logits_expert_is_high(torch.from_numpy(es), torch.from_numpy(ea), ez,
                                                           sample=True, generator=self.gen)
                lp, kl_p = nets.disc.logits_expert_is_high(b.obs[mb], b.eff_actions[mb], dz[mb],
                                                           sample=True, generator=self.gen)
                bce, st = losses.discriminator_bce(le, lp)
                d_loss, kl_mean = obj.loss(bce, kl_e, kl_p)
                _clip_step(self.opt_d, list(nets.disc.parameters()), d_loss, _max_norm(cfg))
                obj.after_step(kl_mean)
                stats.add({"disc/loss": bce.detach(), "disc/acc_expert": st["acc_expert"],
                           "disc/acc_policy": st["acc_policy"], "disc/vail_kl": kl_mean.detach()})
        return stats.means()

    def _update_policy_encoder(self, b: RolloutBatch, adv: torch.Tensor, returns: torch.Tensor) -> dict[str, float]:
        """``epochs`` passes of ``minibatch``: PPO-clip - lambda_H * H + the joint terms on policy
        and encoder; the value loss on the value net (z detached for it), one backward for both."""
        cfg, nets = self.cfg, self.nets
        needs_windows = any(t.needs_rollout for t in self.terms)
        stats = _Stats()
        for _ in range(cfg.epochs):
            perm = torch.randperm(b.N, generator=self.gen)
            for start in range(0, b.N, cfg.minibatch):
                mb = perm[start:start + cfg.minibatch]
                rep_loss, rst, z_mb, mean_mb = self.joint_forward(
                    (b.windows[mb], b.eps[mb], b.obs[mb]), b.policy_windows[mb] if needs_windows else None)
                log_std = nets.policy.clamped_log_std()
                logp_new = losses.gaussian_log_prob(nets.policy.act_norm(b.actions[mb]), mean_mb, log_std)
                a_mb = adv[mb]
                if cfg.normalize_advantages and len(mb) > 1:
                    a_mb = (a_mb - a_mb.mean()) / (a_mb.std() + 1e-8)
                pg_loss, pst = losses.ppo_clip_loss(logp_new, b.logp_old[mb], a_mb, cfg.clip)
                entropy = losses.gaussian_entropy(log_std)
                loss = pg_loss - cfg.ent_coef * entropy + rep_loss
                v_loss = losses.value_loss(nets.value(b.obs[mb], z_mb.detach()), returns[mb])
                self.opt_pe.zero_grad(set_to_none=True)
                self.opt_v.zero_grad(set_to_none=True)
                (loss + v_loss).backward()
                gnorm = float(torch.nn.utils.clip_grad_norm_(self.pe_params, _max_norm(cfg)))
                torch.nn.utils.clip_grad_norm_(self.v_params, _max_norm(cfg))
                self.opt_pe.step()
                self.opt_v.step()
                stats.add({**rst, "loss/ppo": pg_loss.detach(), "loss/entropy": entropy.detach(),
                           "loss/value": v_loss.detach(), "loss/total": loss.detach(),
                           "ppo/clip_fraction": pst["clip_fraction"], "ppo/approx_kl": pst["approx_kl"],
                           "ppo/grad_norm": gnorm})
        return stats.means()

    # -- behaviour cloning (trainer "bc"; no rollouts) -----------------------------------------
    def bc_step(self) -> dict[str, float]:
        """One maximum-likelihood step of the model's ``bc_objective``."""
        if self.opt_bc is None:
            raise RuntimeError(f"bc_step: model {self.model.name!r} is not trained by behaviour cloning")
        t0 = time.perf_counter()
        loss, nll, stats = self.bc_objective(self)
        gnorm = _clip_step(self.opt_bc, self.bc_params, loss, _max_norm(self.cfg))
        self.version += 1
        stats.update({"loss/bc_nll": float(nll.detach()), "loss/total": float(loss.detach()),
                      "ppo/grad_norm": gnorm, "policy/log_std": float(self.nets.policy.clamped_log_std().mean()
                                                                       .detach()),
                      "policy/version": float(self.version), "time/update_s": time.perf_counter() - t0})
        return stats

    # -- state for checkpoints ----------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "nets": self.nets.state_dict(),
            "opt_pe": self.opt_pe.state_dict(),
            "opt_v": self.opt_v.state_dict(),
            "opt_d": self.opt_d.state_dict(),
            **({"opt_bc": self.opt_bc.state_dict()} if self.opt_bc is not None else {}),
            "beta": self.beta,
            "version": self.version,
            "numpy_rng": json.dumps(self.rng.bit_generator.state),
            "torch_gen": self.gen.get_state(),
            "torch_global": torch.get_rng_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.nets.load_state_dict(state["nets"])
        self.opt_pe.load_state_dict(state["opt_pe"])
        self.opt_v.load_state_dict(state["opt_v"])
        self.opt_d.load_state_dict(state["opt_d"])
        if self.opt_bc is not None:
            self.opt_bc.load_state_dict(state["opt_bc"])
        self.disc_objective.beta = float(state["beta"])
        self.version = int(state["version"])
        self.rng.bit_generator.state = json.loads(state["numpy_rng"])
        self.gen.set_state(state["torch_gen"])
        torch.set_rng_state(state["torch_global"])


def _batched(net, inputs: dict[str, torch.Tensor]) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """One pass of a (mean, log-variance) network over named input groups, split back by name."""
    if not inputs:
        return {}
    mu, logvar = net(torch.cat(list(inputs.values())))
    sizes = [len(v) for v in inputs.values()]
    return {n: (m, lv) for n, m, lv in zip(inputs, mu.split(sizes), logvar.split(sizes))}


def _batched_policy_means(nets: Nets, rows: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """One policy pass over named (obs, z) row groups; standardized means split back by name."""
    if not rows:
        return {}
    means = nets.policy.normalized_mean(torch.cat([o for o, _ in rows.values()]),
                                        torch.cat([z for _, z in rows.values()]))
    return dict(zip(rows, means.split([len(o) for o, _ in rows.values()])))
