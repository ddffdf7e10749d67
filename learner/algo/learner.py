"""The learner: one update step of GAIL (VAIL discriminator) + PPO jointly with the cVAE encoder
and the contrastive loss.

:meth:`Learner.update` reads top to bottom as the algorithm:
  1. stack the rollouts, recompute each step's z from its (window, epsilon);
  2. relabel rewards with the current discriminator, r = -log(1 - D + 1e-8), and compute GAE;
  3. update the discriminator (expert label 1, policy label 0; VAIL beta dual step);
  4. jointly update policy and encoder with PPO-clip - lambda_H * entropy
     + lambda_1 * (NLL + beta_kl * KL) + lambda_2 * contrastive; the value net on its own.
It returns a flat dict of namespaced float metrics.
"""

from __future__ import annotations

import math
import time
from typing import Sequence

import numpy as np
import torch

from common.config import TrainConfig
from common.envs import KinematicSpec
from learner.algo.networks import Dims, Nets
from common.trajectory import Rollout
from learner.algo import losses
from common.expert_arrays import ExpertArrays
from learner.algo.sampler import ExpertSampler


def build_nets(cfg: TrainConfig, spec: KinematicSpec, expert: ExpertArrays) -> Nets:
    dims = Dims(obs_dim=spec.obs_dim, act_dim=spec.act_dim, latent_dim=cfg.latent_dim,
                window=cfg.window, hidden=cfg.hidden)
    return Nets(dims, obs_mean=expert.states.mean(0), obs_std=expert.states.std(0),
                act_mean=expert.actions.mean(0), act_std=expert.actions.std(0),
                log_std_init=cfg.log_std_init, log_std_min=cfg.log_std_min,
                disc_kind=cfg.discriminator, vail_dim=cfg.vail_dim, model=cfg.model, gru_hidden=cfg.gru_hidden)


_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def gaussian_log_prob(u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log N(u; mean, exp(log_std)^2) summed over the last dimension (diagonal Gaussian)."""
    return (-0.5 * ((u - mean) / log_std.exp()).pow(2) - log_std - _HALF_LOG_2PI).sum(-1)


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """Entropy of a diagonal Gaussian with state-independent log-std."""
    return (log_std + 0.5 + _HALF_LOG_2PI).sum()


def _clip_step(opt: torch.optim.Optimizer, params: list[torch.nn.Parameter], loss: torch.Tensor,
               max_norm: float) -> float:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(params, max_norm if max_norm > 0 else float("inf"))
    opt.step()
    return float(norm)


class Learner:
    """Holds the networks, optimizers, VAIL beta and the learner's random state."""

    def __init__(self, cfg: TrainConfig, spec: KinematicSpec, expert: ExpertArrays) -> None:
        self.cfg, self.spec, self.expert = cfg, spec, expert
        torch.manual_seed(cfg.seed)
        self.nets = build_nets(cfg, spec, expert)
        n = self.nets
        self.pe_params = list(n.policy.parameters()) + list(n.encoder.parameters())
        if cfg.model == "infogail":
            self.pe_params += list(n.posterior.parameters())
        self.pe_params = list({id(p): p for p in self.pe_params}.values())
        # which terms this model has (fixed for the run; see common.config's ``model``)
        ours = cfg.model in ("ours", "ours-no-sia")
        self.vae_coef = cfg.vae_coef if ours else 0.0
        self.sia_coef = cfg.sia_coef if cfg.model == "ours" else 0.0
        self.info_coef = cfg.info_coef if cfg.model == "infogail" else 0.0
        self.prior = n.latent_from_prior
        self.opt_pe = torch.optim.Adam(self.pe_params, lr=cfg.lr, fused=True)
        self.v_params = list(n.value.parameters())
        self.opt_v = torch.optim.Adam(self.v_params, lr=cfg.value_lr, fused=True)
        self.opt_d = torch.optim.Adam(n.disc.parameters(), lr=cfg.disc_lr, fused=True)
        self.opt_bc = None
        if cfg.model in ("bc", "cvae-bc"):
            bc_params = list(n.policy.parameters()) + (
                list(n.traj_encoder.parameters()) if cfg.model == "cvae-bc" else [])
            self.bc_params = list({id(p): p for p in bc_params}.values())
            self.opt_bc = torch.optim.Adam(self.bc_params, lr=cfg.bc_lr, fused=True)
        self.beta = float(cfg.vail_beta_init)
        self.rng = np.random.default_rng([cfg.seed, 7])
        self.sampler = ExpertSampler(expert, self.rng)
        self.gen = torch.Generator().manual_seed(cfg.seed + 11)
        self.version = 0            # policy version = number of updates applied
        self._S = torch.from_numpy(expert.states)
        self._A = torch.from_numpy(expert.actions)

    # -- helpers ---------------------------------------------------------------------------
    def _windows(self, idx: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(self.expert.window_features(idx))

    def _latent(self, windows: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        if self.prior:
            return eps
        mu, logvar = self.nets.encoder(windows)
        return mu + (0.5 * logvar).exp() * eps

    def actor_weights(self) -> dict[str, np.ndarray]:
        return self.nets.actor_weights()

    def _joint_forward(self, ppo_windows: torch.Tensor | None = None, ppo_eps: torch.Tensor | None = None,
                       ppo_obs: torch.Tensor | None = None):
        """The encoder and policy passes of one joint step, batched: ONE encoder pass over every
        window the step needs (the PPO minibatch's, the cVAE term's, both sides of the contrastive
        pairs) and ONE policy pass over every (s, z) row (the minibatch's and the cVAE term's).

        Returns (representation loss, stats, z of the PPO rows, standardized policy means of the
        PPO rows); the last two are None without PPO rows.

        Representation loss = lambda_1 * (NLL + beta_kl * KL) + lambda_2 * contrastive. NLL: z ~
        q(z | window) reparameterized, log pi(a_t | s_t, z) over steps of the WHOLE trajectory the
        window was cut from. Contrastive: window pairs, Y = 1 for different trajectories. Terms
        whose weight is 0 are skipped.
        """
        cfg, nets = self.cfg, self.nets
        windows, sizes = [], []
        if ppo_windows is not None and not self.prior:
            windows.append(ppo_windows)
            sizes.append(len(ppo_windows))
        if self.vae_coef > 0:
            vidx, rows = self.sampler.trajectory_steps(cfg.vae_windows, cfg.vae_steps)
            windows.append(self._windows(vidx))
            sizes.append(len(vidx))
        if self.sia_coef > 0:
            i1, i2, y = self.sampler.pairs(cfg.sia_pairs)
            windows.append(self._windows(np.concatenate([i1, i2])))
            sizes.append(2 * len(i1))
        loss = torch.zeros(())
        stats: dict[str, float] = {}
        if not windows and ppo_windows is None:
            return loss, stats, None, None
        if windows:
            mu_all, logvar_all = nets.encoder(torch.cat(windows))
            mus, logvars = list(mu_all.split(sizes)), list(logvar_all.split(sizes))

        obs_rows, z_rows, z_ppo = [], [], None
        if ppo_windows is not None:
            if self.prior:
                z_ppo = ppo_eps
            else:
                mu, logvar = mus.pop(0), logvars.pop(0)
                z_ppo = mu + (0.5 * logvar).exp() * ppo_eps
            obs_rows.append(ppo_obs)
            z_rows.append(z_ppo)
        if self.vae_coef > 0:
            vmu, vlogvar = mus.pop(0), logvars.pop(0)
            vz = vmu + (0.5 * vlogvar).exp() * torch.randn(vmu.shape, generator=self.gen)
            rows_t = torch.from_numpy(rows.reshape(-1))
            obs_rows.append(self._S[rows_t])
            z_rows.append(vz.repeat_interleave(rows.shape[1], dim=0))
        mean_ppo = None
        if obs_rows:
            means = nets.policy.normalized_mean(torch.cat(obs_rows), torch.cat(z_rows))
            parts = list(means.split([len(o) for o in obs_rows]))
            if ppo_windows is not None:
                mean_ppo = parts.pop(0)
            if self.vae_coef > 0:
                logp_e = gaussian_log_prob(nets.policy.act_norm(self._A[rows_t]), parts.pop(0),
                                           nets.policy.clamped_log_std()).view(rows.shape)
                vae, vst = losses.cvae_loss(logp_e, vmu, vlogvar, cfg.kl_coef)
                loss = loss + self.vae_coef * vae
                stats["loss/cvae_nll"] = float(vst["nll"])
                stats["loss/cvae_kl"] = float(vst["kl"])
        if self.sia_coef > 0:
            m1, m2 = mus.pop(0).split(len(i1))
            sia = losses.contrastive_loss(m1, m2, torch.from_numpy(y), cfg.sia_margin)
            loss = loss + self.sia_coef * sia
            stats["loss/contrastive"] = float(sia.detach())
        return loss, stats, z_ppo, mean_ppo

    def representation_loss(self) -> tuple[torch.Tensor, dict[str, float]]:
        """The cVAE + contrastive terms alone, on fresh expert draws (see :meth:`_joint_forward`)."""
        loss, stats, _, _ = self._joint_forward()
        return loss, stats

    def representation_step(self) -> dict[str, float]:
        """One optimizer step on the cVAE + contrastive terms alone (no rollouts needed)."""
        loss, stats = self.representation_loss()
        _clip_step(self.opt_pe, self.pe_params, loss, self.cfg.max_grad_norm)
        return stats

    # -- the update ------------------------------------------------------------------------
    def update(self, rollouts: Sequence[Rollout]) -> dict[str, float]:
        cfg, nets = self.cfg, self.nets
        t0 = time.perf_counter()
        rollouts = sorted(rollouts, key=lambda r: r.actor)

        # 1. stack (T, B) and flatten; recompute z from (window, epsilon) -------------------
        cat = lambda name: np.concatenate([getattr(r, name) for r in rollouts], axis=1)  # noqa: E731
        obs_np, act_np = cat("obs"), cat("actions")
        T, B = obs_np.shape[:2]
        N = T * B
        obs = torch.from_numpy(obs_np.reshape(N, -1))
        actions = torch.from_numpy(act_np.reshape(N, -1))
        eff_np = self.spec.effective_action(act_np.reshape(N, -1)).astype(np.float32)
        eff_actions = torch.from_numpy(eff_np)
        logp_old = torch.from_numpy(cat("logp").reshape(N))
        dones = torch.from_numpy(cat("dones"))
        win_idx = cat("window_idx").reshape(N)
        win_feat = self._windows(win_idx)
        eps = torch.from_numpy(cat("eps").reshape(N, -1))
        last_obs = torch.from_numpy(np.concatenate([r.last_obs for r in rollouts], axis=0))

        # 2. rewards from the current discriminator, values, GAE -------------------------------
        with torch.no_grad():
            z = self._latent(win_feat, eps)
            # D(s, a | z) for ours; D(s, a) (z input zeroed) for the models with z from the prior
            dz = torch.zeros_like(z) if self.prior else z
            logits, _ = nets.disc.logits_expert_is_high(obs, eff_actions, dz, sample=False)
            rewards = losses.reward_from_logits(logits).view(T, B)
            if self.info_coef > 0:
                # infogail: + info_coef * log q(z | window of the policy's last steps)
                post_win = torch.from_numpy(policy_windows(obs_np, eff_np.reshape(T, B, -1), cat("dones"),
                                                           cfg.window))
                pmu, plv = nets.posterior(post_win)
                info_r = gaussian_log_prob(z, pmu, 0.5 * plv).view(T, B)
                rewards = rewards + self.info_coef * info_r
            scaled = rewards * cfg.reward_scale
            values = nets.value(obs, z).view(T, B)
            last_values = nets.value(last_obs, z.view(T, B, -1)[-1])
            adv, returns = losses.gae(scaled, values, dones, last_values, cfg.gamma, cfg.gae_lambda)
            adv, returns = adv.reshape(N), returns.reshape(N)

        # 3. discriminator: expert (s, a | z = mean code of a window of the same trajectory) -----
        d_stats: dict[str, list[float]] = {"disc/loss": [], "disc/acc_expert": [], "disc/acc_policy": [],
                                           "disc/vail_kl": []}
        for _ in range(cfg.disc_epochs):
            perm = torch.randperm(N, generator=self.gen)
            for start in range(0, N, cfg.disc_minibatch):
                mb = perm[start:start + cfg.disc_minibatch]
                es, ea, ewin = self.sampler.expert_steps(len(mb))
                with torch.no_grad():
                    ez = (torch.zeros(len(mb), cfg.latent_dim) if self.prior else nets.encoder(self._windows(ewin))[0])
                le, kl_e = nets.disc.logits_expert_is_high(torch.from_numpy(es), torch.from_numpy(ea), ez,
                                                           sample=True, generator=self.gen)
                lp, kl_p = nets.disc.logits_expert_is_high(obs[mb], eff_actions[mb], dz[mb],
                                                           sample=True, generator=self.gen)
                bce, st = losses.discriminator_bce(le, lp)
                if nets.disc.kind == "vail":
                    kl_mean = 0.5 * (kl_e.mean() + kl_p.mean())
                    d_loss = losses.vail_loss(bce, kl_mean, self.beta, cfg.vail_ic)
                else:
                    kl_mean = torch.zeros(())
                    d_loss = bce
                _clip_step(self.opt_d, list(nets.disc.parameters()), d_loss, cfg.max_grad_norm)
                if nets.disc.kind == "vail":
                    self.beta = losses.vail_beta_update(self.beta, float(kl_mean.detach()), cfg.vail_ic,
                                                        cfg.vail_beta_lr)
                d_stats["disc/loss"].append(float(bce.detach()))
                d_stats["disc/acc_expert"].append(float(st["acc_expert"]))
                d_stats["disc/acc_policy"].append(float(st["acc_policy"]))
                d_stats["disc/vail_kl"].append(float(kl_mean.detach()))

        # 4. PPO + cVAE + contrastive on policy and encoder; value on its own ------------------
        p_stats: dict[str, list[float]] = {k: [] for k in (
            "loss/ppo", "loss/entropy", "loss/value", "loss/cvae_nll", "loss/cvae_kl", "loss/contrastive",
            "loss/total", "ppo/clip_fraction", "ppo/approx_kl", "ppo/grad_norm", "loss/posterior_nll")}
        max_norm = cfg.max_grad_norm if cfg.max_grad_norm > 0 else float("inf")
        for _ in range(cfg.epochs):
            perm = torch.randperm(N, generator=self.gen)
            for start in range(0, N, cfg.minibatch):
                mb = perm[start:start + cfg.minibatch]
                # z is recomputed from (window, epsilon) so the PPO term's gradients reach the encoder
                rep_loss, rst, z_mb, mean_mb = self._joint_forward(win_feat[mb], eps[mb], obs[mb])
                log_std = nets.policy.clamped_log_std()
                logp_new = gaussian_log_prob(nets.policy.act_norm(actions[mb]), mean_mb, log_std)
                a_mb = adv[mb]
                if cfg.normalize_advantages and len(mb) > 1:
                    a_mb = (a_mb - a_mb.mean()) / (a_mb.std() + 1e-8)
                pg_loss, pst = losses.ppo_clip_loss(logp_new, logp_old[mb], a_mb, cfg.clip)
                entropy = gaussian_entropy(log_std)
                loss = pg_loss - cfg.ent_coef * entropy + rep_loss
                for k, v in rst.items():
                    p_stats[k].append(v)
                if self.info_coef > 0:      # infogail's posterior: maximize log q(z | policy window)
                    pmu_mb, plv_mb = nets.posterior(post_win[mb])
                    post_nll = -gaussian_log_prob(z_mb.detach(), pmu_mb, 0.5 * plv_mb).mean()
                    loss = loss + post_nll
                    p_stats["loss/posterior_nll"].append(float(post_nll.detach()))

                # the value net shares no parameters with policy/encoder (z is detached for it),
                # so one backward pass serves both optimizers
                v_loss = losses.value_loss(nets.value(obs[mb], z_mb.detach()), returns[mb])
                self.opt_pe.zero_grad(set_to_none=True)
                self.opt_v.zero_grad(set_to_none=True)
                (loss + v_loss).backward()
                gnorm = float(torch.nn.utils.clip_grad_norm_(self.pe_params, max_norm))
                torch.nn.utils.clip_grad_norm_(self.v_params, max_norm)
                self.opt_pe.step()
                self.opt_v.step()

                p_stats["loss/ppo"].append(float(pg_loss.detach()))
                p_stats["loss/entropy"].append(float(entropy.detach()))
                p_stats["loss/value"].append(float(v_loss.detach()))
                p_stats["loss/total"].append(float(loss.detach()))
                p_stats["ppo/clip_fraction"].append(float(pst["clip_fraction"]))
                p_stats["ppo/approx_kl"].append(float(pst["approx_kl"]))
                p_stats["ppo/grad_norm"].append(gnorm)

        self.version += 1
        ep_lens = np.concatenate([r.episode_lengths for r in rollouts])
        metrics = {k: float(np.mean(v)) for k, v in {**d_stats, **p_stats}.items() if v}
        metrics.update({
            "disc/vail_beta": self.beta,
            "reward/mean": float(rewards.mean()),
            **({"reward/info_mean": float(info_r.mean())} if self.info_coef > 0 else {}),
            "value/mean": float(values.mean()),
            "policy/log_std": float(nets.policy.clamped_log_std().mean().detach()),
            "policy/version": float(self.version),
            "rollout/steps": float(N),
            "rollout/episodes": float(len(ep_lens)),
            "time/update_s": time.perf_counter() - t0,
        })
        if len(ep_lens):
            metrics["rollout/episode_length"] = float(ep_lens.mean())
        return metrics

    # -- behaviour cloning (models bc and cvae-bc; no rollouts) ----------------------------
    def trajectory_batch(self, traj: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Whole expert trajectories, zero-padded: obs (n, L, od), actions (n, L, ad), lengths (n,)."""
        obs, act, lens = self.expert.padded_trajectories(traj)
        return torch.from_numpy(obs), torch.from_numpy(act), torch.from_numpy(lens)

    def bc_step(self) -> dict[str, float]:
        """One maximum-likelihood step. bc: ``bc_batch`` expert (s, a) pairs with z ~ N(0, I).
        cvae-bc: ``cvae_bc_trajectories`` whole trajectories, z ~ q(z | trajectory)
        from the GRU encoder, NLL of every step + kl_coef * KL(q || N(0, I))."""
        cfg, nets = self.cfg, self.nets
        if self.opt_bc is None:
            raise RuntimeError(f"bc_step: model {cfg.model!r} is not trained by behaviour cloning")
        t0 = time.perf_counter()
        log_std = nets.policy.clamped_log_std()
        stats: dict[str, float] = {}
        if cfg.model == "bc":
            es, ea, _ = self.sampler.expert_steps(cfg.bc_batch)
            obs, act = torch.from_numpy(es), torch.from_numpy(ea)
            z = torch.randn((len(obs), cfg.latent_dim), generator=self.gen)
            nll = -gaussian_log_prob(nets.policy.act_norm(act), nets.policy.normalized_mean(obs, z), log_std).mean()
            loss = nll
        else:
            ex = self.expert
            traj = self.rng.choice(ex.num_trajectories, size=min(cfg.cvae_bc_trajectories, ex.num_trajectories),
                                   replace=False)
            obs, act, lens = self.trajectory_batch(traj)
            mu, logvar = nets.traj_encoder(obs, act, lens)
            z = mu + (0.5 * logvar).exp() * torch.randn(mu.shape, generator=self.gen)
            mask = torch.arange(obs.shape[1])[None, :] < lens[:, None]
            rows_obs, rows_act = obs[mask], act[mask]
            rows_z = z.repeat_interleave(lens, dim=0)
            logp = gaussian_log_prob(nets.policy.act_norm(rows_act), nets.policy.normalized_mean(rows_obs, rows_z),
                                     log_std)
            nll = -logp.mean()
            kl = losses.gaussian_kl_standard(mu, logvar).mean()
            loss = nll + cfg.kl_coef * kl
            stats["loss/cvae_kl"] = float(kl.detach())
            stats["bc/trajectories"] = float(len(traj))
        gnorm = _clip_step(self.opt_bc, self.bc_params, loss, cfg.max_grad_norm)
        self.version += 1
        stats.update({"loss/bc_nll": float(nll.detach()), "loss/total": float(loss.detach()),
                      "ppo/grad_norm": gnorm, "policy/log_std": float(log_std.mean().detach()),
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
            "numpy_rng": _rng_state_to_str(self.rng),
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
        self.beta = float(state["beta"])
        self.version = int(state["version"])
        self.rng.bit_generator.state = _rng_state_from_str(state["numpy_rng"])
        self.gen.set_state(state["torch_gen"])
        torch.set_rng_state(state["torch_global"])


def policy_windows(obs: np.ndarray, actions: np.ndarray, dones: np.ndarray, window: int) -> np.ndarray:
    """The window ending at each rollout step: (T*B, window*(obs_dim+act_dim)), steps in time
    order, each [s, a] (the expert windows' layout). Steps before the episode's first step in
    this rollout repeat that first step (an episode begins at row 0 or after a done)."""
    T, B = dones.shape
    start = np.zeros((T, B), dtype=np.int64)
    for t in range(1, T):
        start[t] = np.where(dones[t - 1], t, start[t - 1])
    t_idx = np.arange(T)[:, None, None] - (window - 1 - np.arange(window))[None, None, :]   # (T, 1, w)
    t_idx = np.maximum(t_idx, start[:, :, None])                                          # (T, B, w)
    b_idx = np.broadcast_to(np.arange(B)[None, :, None], t_idx.shape)
    feats = np.concatenate([obs[t_idx, b_idx], actions[t_idx, b_idx]], axis=-1)            # (T, B, w, od+ad)
    return np.ascontiguousarray(feats.reshape(T * B, -1), dtype=np.float32)


def _rng_state_to_str(rng: np.random.Generator) -> str:
    import json
    return json.dumps(rng.bit_generator.state)


def _rng_state_from_str(s: str) -> dict:
    import json
    return json.loads(s)
