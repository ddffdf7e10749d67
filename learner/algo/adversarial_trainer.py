"""The adversarial trainer: GAIL (VAIL discriminator) + PPO jointly with the model's
representation terms (for ``ours``: the cVAE term, the contrastive loss, mmgail's MMD and
corrective terms).

The model (``cfg.model``, see ``common/models.py``) chooses the parts: the latent source, the
discriminator objective, the reward and the joint terms (``learner/algo/adversarial.py``,
``learner/algo/terms.py``). :meth:`AdversarialTrainer.update` reads top to bottom as the algorithm:

  1. stack the rollouts; the episode codes z are recomputed from each step's (window, epsilon);
  2. relabel rewards with the CURRENT discriminator (r = -log(1 - D), D = sigmoid(logit), the
     logit high for expert samples), values and GAE;
  3. update the discriminator (expert label 1, policy label 0; VAIL's beta dual step);
  4. jointly update policy and encoder: PPO-clip - lambda_H * entropy + the joint terms (cVAE:
     lambda_1 * (NLL + beta_kl * KL), contrastive: lambda_2 * L_sia; mmgail's MMD and corrective
     terms); z is recomputed with gradients, so the PPO term trains the encoder too. The value
     net has its own optimizer; with ``average_decay`` the weight average then takes the step in.

It returns a flat dict of namespaced float metrics. Everything it updates lives in the
:class:`~learner.algo.state.LearnerState` it was given.
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

import torch

from common.gaussian import pool_posteriors
from common.trajectory import Rollout
from learner.algo import losses
from learner.algo.adam import adam_step, clear_grads
from learner.algo.adversarial import RewardInputs, make_latent, make_reward
from learner.algo.batch import RolloutBatch
from learner.algo.fused import Fused
from learner.algo.networks import Nets
from learner.algo.state import LearnerState
from learner.algo.steps import _clip_grads, _clip_step, _finite, _max_norm, _mean_stats
from learner.algo.terms import StepContext, make_terms


class JointStep:
    """The loss of one joint step of policy, encoder and value: the model's joint terms on their
    expert draws and, with a PPO minibatch, the PPO term. Pure tensor code of its inputs."""

    def __init__(self, state: LearnerState) -> None:
        self.state = state
        self.latent = make_latent(state.model, state.cfg)
        self.terms = make_terms(state.model.joint_terms, state.cfg, state.spec, state.expert)

    def draw(self, steps: int, *, rollout_terms: bool = True) -> list[dict[str, dict]]:
        """Every term's expert draws for ``steps`` joint steps, one vectorized draw per term."""
        terms = [t for t in self.terms if rollout_terms or not t.needs_rollout]
        for t in terms:
            if hasattr(t, "refresh"):     # state found from the current networks (the blend term's centres)
                t.refresh(self.state.nets, self.state.sampler)
        per_term = {t.name: t.draw(self.state.sampler, self.state.gen, steps) for t in terms}
        return [{name: d[i] for name, d in per_term.items()} for i in range(steps)]

    def joint_forward(self, draws: dict[str, dict], ppo: dict[str, torch.Tensor] | None = None):
        """The encoder and policy passes of one joint step, batched by name: ONE encoder pass over
        every window the step needs (the PPO minibatch's, when its codes come from the encoder,
        and each term's) and ONE policy pass over every (s, z) row. Pure tensor code of ``draws``
        (from :meth:`draw`) and ``ppo`` (the minibatch: windows, eps, obs and, for terms
        that read them, policy_windows).

        Returns (sum of the terms' weighted losses, their stats, z of the PPO rows, standardized
        policy means of the PPO rows); the last two are None without ``ppo``.
        """
        nets = self.state.nets
        terms = [t for t in self.terms if t.name in draws]
        windows = {n: d["windows"] for n, d in draws.items() if "windows" in d}
        if ppo is not None and self.latent.encodes_windows:
            windows = {"ppo": ppo["windows"], **windows}
        enc = _batched(nets.encoder, windows)
        ctx = StepContext(nets=nets, expert_states=self.state.expert_states,
                          expert_actions=self.state.expert_actions,
                          policy_windows=None if ppo is None else ppo.get("policy_windows"))
        rows: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        if ppo is not None:
            ctx.ppo_z = self.latent.code(enc.get("ppo"), ppo["eps"], ppo.get("prior"))
            ctx.ppo_obs = ppo["obs"]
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
        cfg, nets = self.state.cfg, self.state.nets
        rep_loss, stats, z, mean = self.joint_forward(draws, mb)
        log_std = nets.policy.clamped_log_std()
        logp_new = nets.policy.log_prob_normalized(nets.policy.act_norm(mb["actions"]), mean, log_std)
        adv = mb["adv"]
        if cfg.normalize_advantages and adv.shape[0] > 1:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        pg_loss, pst = losses.ppo_clip_loss(logp_new, mb["logp_old"], adv, cfg.clip)
        entropy = losses.gaussian_entropy(log_std)   # of a mixture: its components' (a lower bound)
        loss = pg_loss - cfg.ent_coef * entropy + rep_loss
        v_loss = losses.value_loss(nets.value(mb["obs"], z.detach()), mb["returns"])
        stats = {**stats, "loss/ppo": pg_loss.detach(), "loss/entropy": entropy.detach(),
                 "loss/value": v_loss.detach(), "loss/total": loss.detach(),
                 "ppo/clip_fraction": pst["clip_fraction"], "ppo/approx_kl": pst["approx_kl"]}
        return loss + v_loss, stats


class AdversarialTrainer:
    """Updates a :class:`LearnerState` from rollouts (models with ``trainer = "adversarial"``).

    ``timer``, when set, is called as ``timer(phase, seconds)`` after each phase of an update
    (``discriminator``, ``policy_encoder``): how ``mmgail bench learner`` splits an update."""

    def __init__(self, state: LearnerState) -> None:
        self.state = state
        self.joint = JointStep(state)
        self.reward = make_reward(state.model, state.cfg)
        self._minibatch_loss, self._disc_loss = self.joint.minibatch_loss, self.disc_loss
        self.timer: Callable[[str, float], None] | None = None

    def use_fused_steps(self, log=None) -> None:
        """Compile the joint and discriminator steps (on first use; same losses, faster)."""
        self._minibatch_loss = Fused(self.joint.minibatch_loss, "joint step", log=log)
        if self.state.cfg.disc_grad_penalty > 0:
            (log or print)("the discriminator step stays uncompiled: its gradient penalty needs a double backward")
        else:
            self._disc_loss = Fused(self.disc_loss, "discriminator step", log=log)

    def _timed(self, phase: str, fn, *args):
        if self.timer is None:
            return fn(*args)
        t0 = time.perf_counter()
        try:
            return fn(*args)
        finally:
            self.timer(phase, time.perf_counter() - t0)

    def disc_loss(self, expert: dict[str, torch.Tensor], policy: dict[str, torch.Tensor], beta: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """The discriminator's loss on one minibatch of expert and policy (s, a | code) with their
        bottleneck noise drawn beforehand (and, with ``disc_grad_penalty``, the mixing weights
        ``policy["mix"]``). Returns (loss, mean bottleneck KL, stats)."""
        disc = self.state.nets.disc
        fe = disc._features(expert["obs"], expert["actions"], expert["z"])
        fp = disc._features(policy["obs"], policy["actions"], policy["z"])
        le, kl_e = disc.logits_from_features(fe, sample=True, noise=expert["noise"])
        lp, kl_p = disc.logits_from_features(fp, sample=True, noise=policy["noise"])
        bce, st = losses.discriminator_bce(le, lp)
        d_loss, kl_mean = self.state.disc_objective.loss(bce, kl_e, kl_p, beta)
        stats = {"disc/loss": bce.detach(), "disc/acc_expert": st["acc_expert"],
                 "disc/acc_policy": st["acc_policy"], "disc/vail_kl": kl_mean.detach()}
        coef = self.state.cfg.disc_grad_penalty
        if coef > 0:
            penalty = losses.gradient_penalty(
                lambda x: disc.logits_from_features(x, sample=False)[0], fe.detach(), fp.detach(), policy["mix"])
            d_loss = d_loss + coef * penalty
            stats["disc/grad_penalty"] = penalty.detach()
        return d_loss, kl_mean, stats

    def _anneal_step_sizes(self) -> float:
        """With ``lr_anneal``, every Adam step size of the update is its configured value times
        1 - version / iterations (linear to 0 at the last iteration; a function of the policy
        version alone, so a resumed run continues the same schedule). Returns the fraction."""
        cfg = self.state.cfg
        if not cfg.lr_anneal:
            return 1.0      # the optimizers keep the step sizes they were built with
        frac = max(0.0, 1.0 - self.state.version / cfg.iterations)
        opts = self.state.optimizers
        bases = {"pe": (cfg.lr, cfg.encoder_lr), "v": (cfg.value_lr,), "d": (cfg.disc_lr,)}
        for name, opt_bases in bases.items():     # pe's second group (encoder_lr > 0): the encoder's own step
            for group, base in zip(opts[name].param_groups, opt_bases):
                group["lr"] = base * frac
        return frac

    def update(self, rollouts: Sequence[Rollout]) -> dict[str, float]:
        t0 = time.perf_counter()
        # 1. stack; recompute z from (window, epsilon) -------------------------------------------
        b = RolloutBatch.stack(rollouts, self.state.spec, self.state.expert, self.state.sampler.code_per)
        # 2. rewards from the current discriminator, values, GAE ---------------------------------
        with torch.no_grad():
            enc = self.state.nets.encoder(b.windows) if self.joint.latent.encodes_windows else None
            z = self.joint.latent.code(enc, b.eps, b.prior)
            dz = self.joint.latent.disc_code(z)
            rewards, r_stats = self.reward(self.state.nets, RewardInputs(
                obs=b.obs, actions=b.eff_actions, z=z, disc_z=dz, policy_windows=lambda: b.policy_windows,
                between=b.between, dones=b.dones))
            rewards = rewards.view(b.T, b.B)
            values = self.state.nets.value(b.obs, z).view(b.T, b.B)
            last_values = self.state.nets.value(b.last_obs, z.view(b.T, b.B, -1)[-1])
            cut_values = None
            if b.truncated is not None:     # V(final observation) where a time limit ended the episode
                cut_values = torch.zeros(b.T, b.B)
                cut_values[b.truncated] = self.state.nets.value(b.final_obs, z.view(b.T, b.B, -1)[b.truncated])
            adv, returns = losses.gae(rewards * self.state.cfg.reward_scale, values, b.dones, last_values,
                                      self.state.cfg.gamma, self.state.cfg.gae_lambda, cut_values)
        # 3. discriminator; 4. policy + encoder (and value) ----------------------------------------
        lr_frac = self._anneal_step_sizes()
        skipped_before = self.state.skipped_steps
        d_stats = self._timed("discriminator", self._update_discriminator, b, dz)
        p_stats = self._timed("policy_encoder", self._update_policy_encoder, b, adv.reshape(b.N), returns.reshape(b.N))
        self.state.advance_version()
        metrics = {**d_stats, **p_stats}
        metrics.update({
            "disc/vail_beta": self.state.beta,
            "reward/mean": float(rewards.mean()),
            **r_stats,
            "value/mean": float(values.mean()),
            "policy/log_std": float(self.state.nets.policy.clamped_log_std().mean().detach()),
            "policy/version": float(self.state.version),
            "learner/lr_fraction": lr_frac,
            "rollout/steps": float(b.N),
            "rollout/episodes": float(len(b.episode_lengths)),
            "time/update_s": time.perf_counter() - t0,
            "learner/skipped_steps": float(self.state.skipped_steps - skipped_before),
        })
        if len(b.episode_lengths):
            metrics["rollout/episode_length"] = float(b.episode_lengths.mean())
        if b.prior is not None:
            metrics["rollout/prior_coded_share"] = float(b.prior.float().mean())
        return metrics

    def _minibatches(self, n: int, size: int, epochs: int) -> list[torch.Tensor]:
        """Row indices of every minibatch of ``epochs`` shuffled passes over ``n`` rows."""
        out = []
        for _ in range(epochs):
            perm = torch.randperm(n, generator=self.state.gen)
            out += [perm[s:s + size] for s in range(0, n, size)]
        return out

    def _update_discriminator(self, b: RolloutBatch, dz: torch.Tensor) -> dict[str, float]:
        """Expert (s, a | the mean code of a window of the same trajectory) against the policy's
        (s, a | episode code); ``disc_epochs`` passes of ``disc_minibatch``. The expert rows,
        their codes (one encoder pass; the encoder does not change here) and the bottleneck noise
        of every step are drawn at once."""
        cfg, nets, obj = self.state.cfg, self.state.nets, self.state.disc_objective
        mbs = self._minibatches(b.N, cfg.disc_minibatch, cfg.disc_epochs)
        total = sum(len(mb) for mb in mbs)
        es, ea, ewin = self.state.sampler.expert_steps(total)
        with torch.no_grad():
            ez = self.joint.latent.expert_disc_code(nets, lambda: self.state.code_windows(ewin), total, cfg.latent_dim,
                                                    self.state.gen)
        noise = torch.randn((2, total, cfg.vail_dim), generator=self.state.gen)
        mix = torch.rand((total, 1), generator=self.state.gen) if cfg.disc_grad_penalty > 0 else None
        es, ea = torch.from_numpy(es), torch.from_numpy(ea)
        stats, start = [], 0
        for mb in mbs:
            e = slice(start, start + len(mb))
            start += len(mb)
            d_loss, kl_mean, st = self._disc_loss(
                {"obs": es[e], "actions": ea[e], "z": ez[e], "noise": noise[0, e]},
                {"obs": b.obs[mb], "actions": b.eff_actions[mb], "z": dz[mb], "noise": noise[1, e],
                 **({} if mix is None else {"mix": mix[e]})}, obj.beta)
            if _clip_step(self.state.optimizers["d"], list(nets.disc.parameters()), d_loss, _max_norm(cfg)) is None:
                self.state.skipped_steps += 1
                continue
            obj.after_step(kl_mean)
            stats.append(st)
        return _mean_stats(stats)

    def _update_policy_encoder(self, b: RolloutBatch, adv: torch.Tensor, returns: torch.Tensor) -> dict[str, float]:
        """``epochs`` passes of ``minibatch``: :meth:`minibatch_loss`, one backward, then each
        optimizer clips its own gradients and steps. Every term's expert draws for all the steps
        are made up front, and each epoch gathers the batch in its shuffled order once (the
        minibatches are then slices)."""
        cfg = self.state.cfg
        n, size = b.N, cfg.minibatch
        perms = [torch.randperm(n, generator=self.state.gen) for _ in range(cfg.epochs)]
        draws = iter(self.joint.draw(cfg.epochs * -(-n // size)))
        fields = {"windows": b.windows, "eps": b.eps, "obs": b.obs, "actions": b.actions, "logp_old": b.logp_old,
                  "adv": adv, "returns": returns}
        if any(t.needs_rollout for t in self.joint.terms):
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
                clear_grads(self.state.params["pe"], self.state.params["v"])
                total.backward()
                gnorm, vnorm = _clip_grads((self.state.params["pe"], self.state.params["v"]), max_norm)
                if not _finite(total, gnorm, vnorm):     # never step on NaN/inf: skip and count
                    self.state.skipped_steps += 1
                    continue
                adam_step(self.state.optimizers["pe"])
                adam_step(self.state.optimizers["v"])
                stats.append({**st, "ppo/grad_norm": gnorm})
        return _mean_stats(stats)


def _batched(net, inputs: dict[str, torch.Tensor]) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """One pass of a (mean, log-variance) network over named input groups, split back by name; a
    group of window sets (n, k, window_dim) gets each set's pooled posterior."""
    if not inputs:
        return {}
    mu, logvar = net(torch.cat([v.reshape(-1, v.shape[-1]) for v in inputs.values()]))
    sizes = [v.shape[:-1].numel() for v in inputs.values()]
    out = {}
    for (name, v), m, lv in zip(inputs.items(), mu.split(sizes), logvar.split(sizes)):
        if v.dim() == 3:
            m, lv = pool_posteriors(m.view(*v.shape[:2], -1), lv.view(*v.shape[:2], -1))
        out[name] = (m, lv)
    return out


def _batched_policy_means(nets: Nets, rows: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """One policy pass over named (obs, z) row groups; standardized means split back by name."""
    if not rows:
        return {}
    means = nets.policy.head(torch.cat([o for o, _ in rows.values()]),
                                        torch.cat([z for _, z in rows.values()]))
    return dict(zip(rows, means.split([len(o) for o, _ in rows.values()])))
