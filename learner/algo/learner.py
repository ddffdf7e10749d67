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
     lambda_1 * (NLL + beta_kl * KL), contrastive: lambda_2 * L_sia; mmgail's MMD and corrective
     terms); z is recomputed with gradients, so the PPO term trains the encoder too. The value
     net has its own optimizer; with ``average_decay`` the weight average then takes the step in.

It returns a flat dict of namespaced float metrics.
"""

from __future__ import annotations

import json
import math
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
from common.trajectory import PRIOR_WINDOW, Rollout
from learner.algo import losses
from learner.algo.adam import adam_step, clear_grads
from learner.algo.averaging import WeightAverage
from learner.algo.adversarial import (RewardInputs, make_disc_objective, make_latent, make_reward,
                                      policy_windows)
from learner.algo.bc import BC_OBJECTIVES
from learner.algo.fused import Fused
from learner.algo.networks import Dims, Nets
from learner.algo.sampler import ExpertSampler
from learner.algo.terms import StepContext, make_terms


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


def _clip_grads(groups: Sequence[list[torch.nn.Parameter]], max_norm: float) -> list[torch.Tensor]:
    """``clip_grad_norm_`` of each parameter group (each clipped to ``max_norm`` on its own), with
    the norms of all groups taken in one pass; returns each group's norm before clipping."""
    grads = [[p.grad for p in g if p.grad is not None] for g in groups]
    flat = [x for g in grads for x in g]
    norms = torch._foreach_norm(flat) if flat else []
    out, i = [], 0
    for g in grads:
        total = torch.linalg.vector_norm(torch.stack(norms[i:i + len(g)])) if g else torch.zeros(())
        i += len(g)
        if g and max_norm != float("inf"):
            torch._foreach_mul_(g, torch.clamp(max_norm / (total + 1e-6), max=1.0))
        out.append(total)
    return out


def _finite(*xs: torch.Tensor) -> bool:
    """Whether every given loss / gradient norm (one-element tensors) is finite."""
    return all(math.isfinite(x.item()) for x in xs)


def _clip_step(opt: torch.optim.Optimizer, params: list[torch.nn.Parameter], loss: torch.Tensor,
               max_norm: float) -> float | None:
    """backward, clip, step; returns the gradient norm, or None when the loss or the gradient is
    not finite: then the step is skipped (every optimizer step of the learner goes through here
    or through the same check in the joint step)."""
    clear_grads(params)
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
    if not _finite(loss, norm):
        clear_grads(params)
        return None
    adam_step(opt)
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
    prior: torch.Tensor | None   # (N,) bool: rows of prior-coded episodes (z = eps); None when there are none
    last_obs: torch.Tensor       # (B, obs_dim)
    truncated: torch.Tensor | None   # (T, B) bool: ends by a time limit; None when there are none
    final_obs: torch.Tensor | None   # (j, obs_dim) their final observations, in (t, b) order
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
        win = cat("window_idx").reshape(N)
        prior = win == PRIOR_WINDOW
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
                   windows=torch.from_numpy(expert.window_features(np.maximum(win, 0))),
                   eps=torch.from_numpy(cat("eps").reshape(N, -1)),
                   prior=torch.from_numpy(prior) if prior.any() else None,
                   last_obs=torch.from_numpy(np.concatenate([r.last_obs for r in rollouts], axis=0)),
                   truncated=torch.from_numpy(trunc_np) if final is not None else None, final_obs=final,
                   episode_lengths=np.concatenate([r.episode_lengths for r in rollouts]), window=expert.window,
                   _obs_np=obs_np, _eff_np=eff_np, _dones_np=dones_np)


def _mean_stats(steps: list[dict[str, torch.Tensor]]) -> dict[str, float]:
    """Per-step statistics (0-dim tensors, or floats) averaged per key, converted to floats once."""
    keys = list(dict.fromkeys(k for st in steps for k in st))
    if not keys:
        return {}

    def column(k: str) -> torch.Tensor:
        vals = [st[k] for st in steps if k in st]
        if all(isinstance(v, torch.Tensor) for v in vals):
            return torch.stack([v.reshape(()) for v in vals]).to(torch.float64)
        return torch.tensor([float(v) for v in vals], dtype=torch.float64)

    means = torch.stack([column(k).mean() for k in keys])
    return dict(zip(keys, means.tolist()))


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
        self.terms = make_terms(self.model.joint_terms, cfg, spec, expert)
        self._minibatch_loss, self._disc_loss = self.minibatch_loss, self.disc_loss
        self.rng = np.random.default_rng([cfg.seed, 7])
        self.sampler = ExpertSampler(expert, self.rng, cfg.window_weighting)
        self.gen = torch.Generator().manual_seed(cfg.seed + 11)
        self.version = 0            # policy version = number of updates applied
        self.skipped_steps = 0      # gradient steps refused for a non-finite loss or gradient
        self._S = torch.from_numpy(expert.states)
        self._A = torch.from_numpy(expert.actions)
        self.average = WeightAverage(self.nets, decay=cfg.average_decay) if cfg.average_decay > 0 else None

    def use_fused_steps(self, log=None) -> None:
        """Compile the joint and discriminator steps (on first use; same losses, faster)."""
        self._minibatch_loss = Fused(self.minibatch_loss, "joint step", log=log)
        self._disc_loss = Fused(self.disc_loss, "discriminator step", log=log)

    @property
    def beta(self) -> float:
        return self.disc_objective.beta_value

    def _windows(self, idx: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(self.sampler.window_features(idx))

    def actor_weights(self) -> dict[str, np.ndarray]:
        return self.nets.actor_weights()

    # -- the joint step ------------------------------------------------------------------------
    def draw_joint(self, steps: int, *, rollout_terms: bool = True) -> list[dict[str, dict]]:
        """Every term's expert draws for ``steps`` joint steps, one vectorized draw per term."""
        terms = [t for t in self.terms if rollout_terms or not t.needs_rollout]
        per_term = {t.name: t.draw(self.sampler, self.gen, steps) for t in terms}
        return [{name: d[i] for name, d in per_term.items()} for i in range(steps)]

    def joint_forward(self, draws: dict[str, dict], ppo: dict[str, torch.Tensor] | None = None):
        """The encoder and policy passes of one joint step, batched by name: ONE encoder pass over
        every window the step needs (the PPO minibatch's, when its codes come from the encoder,
        and each term's) and ONE policy pass over every (s, z) row. Pure tensor code of ``draws``
        (from :meth:`draw_joint`) and ``ppo`` (the minibatch: windows, eps, obs and, for terms
        that read them, policy_windows).

        Returns (sum of the terms' weighted losses, their stats, z of the PPO rows, standardized
        policy means of the PPO rows); the last two are None without ``ppo``.
        """
        nets = self.nets
        terms = [t for t in self.terms if t.name in draws]
        windows = {n: d["windows"] for n, d in draws.items() if "windows" in d}
        if ppo is not None and self.latent.encodes_windows:
            windows = {"ppo": ppo["windows"], **windows}
        enc = _batched(nets.encoder, windows)
        ctx = StepContext(nets=nets, expert_states=self._S, expert_actions=self._A,
                          policy_windows=None if ppo is None else ppo.get("policy_windows"))
        rows: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        if ppo is not None:
            ctx.ppo_z = self.latent.code(enc.get("ppo"), ppo["eps"], ppo.get("prior"))
            rows["ppo"] = (ppo["obs"], ctx.ppo_z)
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

    def minibatch_loss(self, draws: dict[str, dict], mb: dict[str, torch.Tensor]
                       ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The joint step's loss on one PPO minibatch: PPO-clip - lambda_H * H + the joint terms
        (policy and encoder), plus the value loss (value net; z detached for it), so that one
        backward pass serves both optimizers. Pure tensor code (compiled when ``compile`` is on)."""
        cfg, nets = self.cfg, self.nets
        rep_loss, stats, z, mean = self.joint_forward(draws, mb)
        log_std = nets.policy.clamped_log_std()
        logp_new = losses.gaussian_log_prob(nets.policy.act_norm(mb["actions"]), mean, log_std)
        adv = mb["adv"]
        if cfg.normalize_advantages and adv.shape[0] > 1:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        pg_loss, pst = losses.ppo_clip_loss(logp_new, mb["logp_old"], adv, cfg.clip)
        entropy = losses.gaussian_entropy(log_std)
        loss = pg_loss - cfg.ent_coef * entropy + rep_loss
        v_loss = losses.value_loss(nets.value(mb["obs"], z.detach()), mb["returns"])
        stats = {**stats, "loss/ppo": pg_loss.detach(), "loss/entropy": entropy.detach(),
                 "loss/value": v_loss.detach(), "loss/total": loss.detach(),
                 "ppo/clip_fraction": pst["clip_fraction"], "ppo/approx_kl": pst["approx_kl"]}
        return loss + v_loss, stats

    def disc_loss(self, expert: dict[str, torch.Tensor], policy: dict[str, torch.Tensor], beta: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """The discriminator's loss on one minibatch of expert and policy (s, a | code) with their
        bottleneck noise drawn beforehand. Returns (loss, mean bottleneck KL, stats)."""
        disc = self.nets.disc
        le, kl_e = disc.logits_expert_is_high(expert["obs"], expert["actions"], expert["z"], sample=True,
                                              noise=expert["noise"])
        lp, kl_p = disc.logits_expert_is_high(policy["obs"], policy["actions"], policy["z"], sample=True,
                                              noise=policy["noise"])
        bce, st = losses.discriminator_bce(le, lp)
        d_loss, kl_mean = self.disc_objective.loss(bce, kl_e, kl_p, beta)
        return d_loss, kl_mean, {"disc/loss": bce.detach(), "disc/acc_expert": st["acc_expert"],
                                 "disc/acc_policy": st["acc_policy"], "disc/vail_kl": kl_mean.detach()}

    def representation_loss(self) -> tuple[torch.Tensor, dict[str, float]]:
        """The joint terms that need no rollouts (cVAE, contrastive), on fresh expert draws."""
        loss, stats, _, _ = self.joint_forward(self.draw_joint(1, rollout_terms=False)[0])
        return loss, {k: float(v) for k, v in stats.items()}

    def representation_step(self) -> dict[str, float]:
        """One optimizer step on :meth:`representation_loss` alone."""
        loss, stats = self.representation_loss()
        if _clip_step(self.opt_pe, self.pe_params, loss, _max_norm(self.cfg)) is None:
            self.skipped_steps += 1
        return stats

    # -- the update ------------------------------------------------------------------------
    def _anneal_step_sizes(self) -> float:
        """With ``lr_anneal``, every Adam step size of the update is its configured value times
        1 - version / iterations (linear to 0 at the last iteration; a function of the policy
        version alone, so a resumed run continues the same schedule). Returns the fraction."""
        cfg = self.cfg
        if not cfg.lr_anneal:
            return 1.0      # the optimizers keep the step sizes they were built with
        frac = max(0.0, 1.0 - self.version / cfg.iterations)
        for opt, base in ((self.opt_pe, cfg.lr), (self.opt_v, cfg.value_lr), (self.opt_d, cfg.disc_lr)):
            for group in opt.param_groups:
                group["lr"] = base * frac
        return frac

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
            z = self.latent.code(enc, b.eps, b.prior)
            dz = self.latent.disc_code(z)
            rewards, r_stats = self.reward(self.nets, RewardInputs(
                obs=b.obs, actions=b.eff_actions, z=z, disc_z=dz, policy_windows=lambda: b.policy_windows))
            rewards = rewards.view(b.T, b.B)
            values = self.nets.value(b.obs, z).view(b.T, b.B)
            last_values = self.nets.value(b.last_obs, z.view(b.T, b.B, -1)[-1])
            cut_values = None
            if b.truncated is not None:     # V(final observation) where a time limit ended the episode
                cut_values = torch.zeros(b.T, b.B)
                cut_values[b.truncated] = self.nets.value(b.final_obs, z.view(b.T, b.B, -1)[b.truncated])
            adv, returns = losses.gae(rewards * self.cfg.reward_scale, values, b.dones, last_values,
                                      self.cfg.gamma, self.cfg.gae_lambda, cut_values)
        # 3. discriminator; 4. policy + encoder (and value) ----------------------------------------
        lr_frac = self._anneal_step_sizes()
        skipped_before = self.skipped_steps
        d_stats = self._update_discriminator(b, dz)
        p_stats = self._update_policy_encoder(b, adv.reshape(b.N), returns.reshape(b.N))
        self._advance_version()
        metrics = {**d_stats, **p_stats}
        metrics.update({
            "disc/vail_beta": self.beta,
            "reward/mean": float(rewards.mean()),
            **r_stats,
            "value/mean": float(values.mean()),
            "policy/log_std": float(self.nets.policy.clamped_log_std().mean().detach()),
            "policy/version": float(self.version),
            "learner/lr_fraction": lr_frac,
            "rollout/steps": float(b.N),
            "rollout/episodes": float(len(b.episode_lengths)),
            "time/update_s": time.perf_counter() - t0,
            "learner/skipped_steps": float(self.skipped_steps - skipped_before),
        })
        if len(b.episode_lengths):
            metrics["rollout/episode_length"] = float(b.episode_lengths.mean())
        if b.prior is not None:
            metrics["rollout/prior_coded_share"] = float(b.prior.float().mean())
        return metrics

    def _advance_version(self) -> None:
        """One update applied: the policy version counts it and the weight average takes it in."""
        self.version += 1
        if self.average is not None:
            self.average.update()

    def _minibatches(self, n: int, size: int, epochs: int) -> list[torch.Tensor]:
        """Row indices of every minibatch of ``epochs`` shuffled passes over ``n`` rows."""
        out = []
        for _ in range(epochs):
            perm = torch.randperm(n, generator=self.gen)
            out += [perm[s:s + size] for s in range(0, n, size)]
        return out

    def _update_discriminator(self, b: RolloutBatch, dz: torch.Tensor) -> dict[str, float]:
        """Expert (s, a | the mean code of a window of the same trajectory) against the policy's
        (s, a | episode code); ``disc_epochs`` passes of ``disc_minibatch``. The expert rows,
        their codes (one encoder pass; the encoder does not change here) and the bottleneck noise
        of every step are drawn at once."""
        cfg, nets, obj = self.cfg, self.nets, self.disc_objective
        mbs = self._minibatches(b.N, cfg.disc_minibatch, cfg.disc_epochs)
        total = sum(len(mb) for mb in mbs)
        es, ea, ewin = self.sampler.expert_steps(total)
        with torch.no_grad():
            ez = self.latent.expert_disc_code(nets, lambda: self._windows(ewin), total, cfg.latent_dim)
        noise = torch.randn((2, total, cfg.vail_dim), generator=self.gen)
        es, ea = torch.from_numpy(es), torch.from_numpy(ea)
        stats, start = [], 0
        for mb in mbs:
            e = slice(start, start + len(mb))
            start += len(mb)
            d_loss, kl_mean, st = self._disc_loss(
                {"obs": es[e], "actions": ea[e], "z": ez[e], "noise": noise[0, e]},
                {"obs": b.obs[mb], "actions": b.eff_actions[mb], "z": dz[mb], "noise": noise[1, e]}, obj.beta)
            if _clip_step(self.opt_d, list(nets.disc.parameters()), d_loss, _max_norm(cfg)) is None:
                self.skipped_steps += 1
                continue
            obj.after_step(kl_mean)
            stats.append(st)
        return _mean_stats(stats)

    def _update_policy_encoder(self, b: RolloutBatch, adv: torch.Tensor, returns: torch.Tensor) -> dict[str, float]:
        """``epochs`` passes of ``minibatch``: :meth:`minibatch_loss`, one backward, then each
        optimizer clips its own gradients and steps. Every term's expert draws for all the steps
        are made up front, and each epoch gathers the batch in its shuffled order once (the
        minibatches are then slices)."""
        cfg = self.cfg
        n, size = b.N, cfg.minibatch
        perms = [torch.randperm(n, generator=self.gen) for _ in range(cfg.epochs)]
        draws = iter(self.draw_joint(cfg.epochs * -(-n // size)))
        fields = {"windows": b.windows, "eps": b.eps, "obs": b.obs, "actions": b.actions, "logp_old": b.logp_old,
                  "adv": adv, "returns": returns}
        if any(t.needs_rollout for t in self.terms):
            fields["policy_windows"] = b.policy_windows
        if b.prior is not None:
            fields["prior"] = b.prior
        max_norm = _max_norm(cfg)
        stats = []
        for perm in perms:
            shuffled = {k: v[perm] for k, v in fields.items()}
            for start in range(0, n, size):
                batch = {k: v[start:start + size] for k, v in shuffled.items()}
                total, st = self._minibatch_loss(next(draws), batch)
                clear_grads(self.pe_params, self.v_params)
                total.backward()
                gnorm, vnorm = _clip_grads((self.pe_params, self.v_params), max_norm)
                if not _finite(total, gnorm, vnorm):     # never step on NaN/inf: skip and count
                    self.skipped_steps += 1
                    continue
                adam_step(self.opt_pe)
                adam_step(self.opt_v)
                stats.append({**st, "ppo/grad_norm": gnorm})
        return _mean_stats(stats)

    # -- behaviour cloning (trainer "bc"; no rollouts) -----------------------------------------
    def bc_step(self) -> dict[str, float]:
        """One maximum-likelihood step of the model's ``bc_objective``."""
        if self.opt_bc is None:
            raise RuntimeError(f"bc_step: model {self.model.name!r} is not trained by behaviour cloning")
        t0 = time.perf_counter()
        loss, nll, stats = self.bc_objective(self)
        gnorm = _clip_step(self.opt_bc, self.bc_params, loss, _max_norm(self.cfg))
        if gnorm is None:
            self.skipped_steps += 1
        self._advance_version()
        stats.update({"loss/bc_nll": float(nll.detach()), "loss/total": float(loss.detach()),
                      "ppo/grad_norm": float("nan") if gnorm is None else gnorm,
                      "learner/skipped_steps": float(gnorm is None), "policy/log_std": float(self.nets.policy.clamped_log_std().mean()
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
            **({"average": self.average.state_dict()} if self.average is not None else {}),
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
        if self.average is not None:
            if "average" in state:
                self.average.load_state_dict(state["average"])
            else:   # a checkpoint written without the average: it starts from the loaded weights
                self.average = WeightAverage(self.nets, decay=self.cfg.average_decay)
        self.disc_objective.set_beta(float(state["beta"]))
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
