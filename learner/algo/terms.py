"""Loss terms that the joint policy + encoder step adds to PPO, chosen by a model's ``joint_terms``
(see ``common/models.py``).

A term works in three phases so that the joint step can batch every term's work:

1. :meth:`draw` takes what it needs for ALL the joint steps of one update at once (one
   vectorized numpy draw and gather, one torch noise draw) and returns one dict of tensors per
   step; a ``"windows"`` entry holds expert windows to encode;
2. after ONE encoder pass over the windows of every term (and the PPO minibatch's),
   :meth:`policy_rows` may ask for policy means at some (s, z) rows;
3. after ONE policy pass over every term's rows, :meth:`loss` returns its weighted loss and its
   statistics (detached tensors, named ``loss/...``).

Phases 2 and 3 are pure tensor functions of the drawn tensors (no random draws, no numpy), so
the whole joint step can be compiled. Each term receives only its own encoder outputs and policy
means, by name: nothing is paired by position. A term whose weight is 0 is left out of the step
altogether (it draws nothing).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from common.config import TrainConfig
from common.envs import KinematicSpec
from common.expert_arrays import ExpertArrays
from common.gaussian import mmd2, reparameterize
from learner.algo import losses
from learner.algo.networks import Nets
from learner.algo.sampler import ExpertSampler

Gaussian = tuple[torch.Tensor, torch.Tensor]   # (mean, log-variance)


Draw = dict   # name -> tensor: what one term drew for one joint step


@dataclass
class StepContext:
    """What every term of one joint step may read."""
    nets: Nets
    expert_states: torch.Tensor                # (M, obs_dim), flat expert steps
    expert_actions: torch.Tensor               # (M, act_dim)
    ppo_z: torch.Tensor | None = None          # codes of the PPO minibatch rows (None without PPO)
    ppo_obs: torch.Tensor | None = None        # observations of the PPO minibatch rows (None without PPO)
    policy_windows: torch.Tensor | None = None  # the policy's own windows of the minibatch rows


class JointTerm(Protocol):
    name: str
    weight: float
    needs_rollout: bool

    def draw(self, sampler: ExpertSampler, gen: torch.Generator, steps: int) -> list[Draw]: ...

    def policy_rows(self, draw: Draw, enc: Gaussian | None, ctx: StepContext
                    ) -> tuple[torch.Tensor, torch.Tensor] | None: ...

    def loss(self, draw: Draw, enc: Gaussian | None, means: torch.Tensor | None, ctx: StepContext
             ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]: ...


class CvaeTerm:
    """lambda_1 * (NLL + beta_kl * KL): z ~ q(z | window) reparameterized, NLL of ``vae_steps``
    (s, a) steps drawn from the WHOLE trajectory the window was cut from (the paper's L_vae,
    negated), KL of q against N(0, I). Under ``episode_code = "demonstration"`` q is the pooled
    posterior of the window's whole demonstration (its address windows), so the code that
    reconstructs a trajectory is the one its episodes get."""

    name = "cvae"
    needs_rollout = False

    def __init__(self, cfg: TrainConfig, spec: KinematicSpec, expert: ExpertArrays) -> None:
        self.weight, self.kl_coef = cfg.vae_coef, cfg.kl_coef
        self.windows, self.steps, self.latent = cfg.vae_windows, cfg.vae_steps, cfg.latent_dim

    def draw(self, sampler: ExpertSampler, gen: torch.Generator, steps: int) -> list[Draw]:
        idx, rows = sampler.trajectory_steps(self.windows * steps, self.steps)
        feats = _code_features(sampler, idx, steps, self.windows)
        rows = torch.from_numpy(rows).view(steps, self.windows, self.steps)
        noise = torch.randn((steps, self.windows, self.latent), generator=gen)
        return [{"windows": feats[i], "rows": rows[i], "noise": noise[i]} for i in range(steps)]

    def policy_rows(self, draw, enc, ctx):
        z = reparameterize(enc[0], enc[1], draw["noise"])
        return ctx.expert_states[draw["rows"].reshape(-1)], z.repeat_interleave(draw["rows"].shape[1], dim=0)

    def loss(self, draw, enc, means, ctx):
        policy = ctx.nets.policy
        acts = policy.act_norm(ctx.expert_actions[draw["rows"].reshape(-1)])
        logp = policy.log_prob_normalized(acts, means).view(draw["rows"].shape)
        vae, st = losses.cvae_loss(logp, enc[0], enc[1], self.kl_coef)
        return self.weight * vae, {"loss/cvae_nll": st["nll"], "loss/cvae_kl": st["kl"]}


class ContrastiveTerm:
    """lambda_2 * Siamese loss on the encoder means of ``sia_pairs`` window pairs: half from the same
    trajectory (pulled together), half from two different ones (pushed past the margin)."""

    name = "contrastive"
    needs_rollout = False

    def __init__(self, cfg: TrainConfig, spec: KinematicSpec, expert: ExpertArrays) -> None:
        self.weight, self.margin, self.pairs = cfg.sia_coef, cfg.sia_margin, cfg.sia_pairs

    def draw(self, sampler: ExpertSampler, gen: torch.Generator, steps: int) -> list[Draw]:
        i1, i2, y = sampler.pairs_batch(steps, self.pairs)
        feats = torch.from_numpy(sampler.window_features(np.concatenate([i1, i2], axis=1).reshape(-1)))
        feats = feats.view(steps, 2 * self.pairs, -1)
        y = torch.from_numpy(y)
        return [{"windows": feats[i], "y": y[i]} for i in range(steps)]

    def policy_rows(self, draw, enc, ctx):
        return None

    def loss(self, draw, enc, means, ctx):
        m1, m2 = enc[0].split(self.pairs)
        sia = losses.contrastive_loss(m1, m2, draw["y"], self.margin)
        return self.weight * sia, {"loss/contrastive": sia.detach()}


class PosteriorTerm:
    """InfoGAIL's posterior q(z | window of the policy's own last steps), trained by maximum
    likelihood of the minibatch's codes (z detached: the policy is rewarded for being
    recognizable, it is not moved by this term). Active while its reward term is
    (``info_coef`` > 0)."""

    name = "posterior"
    needs_rollout = True

    def __init__(self, cfg: TrainConfig, spec: KinematicSpec, expert: ExpertArrays) -> None:
        self.weight = cfg.info_coef

    def draw(self, sampler: ExpertSampler, gen: torch.Generator, steps: int) -> list[Draw]:
        return [{} for _ in range(steps)]

    def policy_rows(self, draw, enc, ctx):
        return None

    def loss(self, draw, enc, means, ctx):
        pmu, plv = ctx.nets.posterior(ctx.policy_windows)
        nll = -losses.gaussian_log_prob(ctx.ppo_z.detach(), pmu, 0.5 * plv).mean()
        return nll, {"loss/posterior_nll": nll.detach()}


class MmdTerm:
    """mmd_coef * MMD^2 between the aggregate posterior and the prior: the codes of ``mmd_windows``
    expert windows (their encoder means, or z ~ q(z | window) reparameterized, by ``mmd_codes``)
    against as many samples of N(0, I) (their demonstrations' codes under ``episode_code =
    "demonstration"``). The
    per-window KL of the cVAE term only pulls each posterior toward N(0, I) on its own; this term
    asks that the codes of all windows TOGETHER look like prior samples, so that z ~ N(0, I) lands
    where the policy was trained (the InfoVAE / WAE idea)."""

    name = "mmd"
    needs_rollout = False

    def __init__(self, cfg: TrainConfig, spec: KinematicSpec, expert: ExpertArrays) -> None:
        self.weight, self.windows, self.latent = cfg.mmd_coef, cfg.mmd_windows, cfg.latent_dim
        self.sampled = cfg.mmd_codes == "sampled"

    def draw(self, sampler: ExpertSampler, gen: torch.Generator, steps: int) -> list[Draw]:
        feats = _code_features(sampler, sampler.windows(self.windows * steps), steps, self.windows)
        noise = torch.randn((steps, 2, self.windows, self.latent), generator=gen)
        return [{"windows": feats[i], "noise": noise[i, 0], "prior": noise[i, 1]} for i in range(steps)]

    def policy_rows(self, draw, enc, ctx):
        return None

    def loss(self, draw, enc, means, ctx):
        codes = reparameterize(enc[0], enc[1], draw["noise"]) if self.sampled else enc[0]
        mmd = mmd2(codes, draw["prior"])
        return self.weight * mmd, {"loss/mmd": mmd.detach()}


class CorrectiveTerm:
    """corrective_coef * NLL of corrective actions at translated expert states.

    Demonstrations of a precise expert stay on their path, so neither the cVAE term nor the
    discriminator's samples say what to do a little off it; a policy that never learned that
    drifts to a neighbouring orbit and stays there. This term draws expert steps (``corrective_steps``
    from the trajectory of each of ``corrective_windows`` windows, z ~ q(z | window) detached: it
    teaches the policy, not the encoder), translates each state's whole history by an offset
    delta across the path (N(0, (corrective_scale * mean expert step)^2 I) less its component
    along the step's move m), and asks for the action that moves the translated agent to the
    expert's next position: the move m - delta as the spec applies it (``direction``: its unit
    vector; ``displacement``: clipped to max_action). With ``corrective_gain`` g < 1 the label is
    m - g * delta: on the path it is the expert's move, and its turn back grows with the offset
    over about 1 / g steps instead of saturating within one. (Aiming at the expert's position
    several steps on instead cut the corners of curved paths: circle's small orbit came out at
    radius 0.064 for 0.10, docs/interpolation_2026-12-21.md.)"""

    name = "corrective"
    needs_rollout = False

    def __init__(self, cfg: TrainConfig, spec: KinematicSpec, expert: ExpertArrays) -> None:
        self.weight, self.scale, self.drift = cfg.corrective_coef, cfg.corrective_scale, cfg.corrective_drift
        if self.weight == 0:    # off, and dropped by make_terms: a spec without position histories has no moves
            return
        self.windows, self.steps, self.latent = cfg.corrective_windows, cfg.corrective_steps, cfg.latent_dim
        self.dim, self.history = spec.dim, spec.history
        self.rule, self.max_action = spec.action_rule, spec.max_action
        self.moves = torch.from_numpy(expert_moves(expert, spec))     # (M, dim), indexed by expert row
        self.move_length = self.moves.norm(dim=-1).mean()
        self.gain = cfg.corrective_gain

    def draw(self, sampler: ExpertSampler, gen: torch.Generator, steps: int) -> list[Draw]:
        idx, rows = sampler.trajectory_steps(self.windows * steps, self.steps)
        feats = _code_features(sampler, idx, steps, self.windows)
        rows = torch.from_numpy(rows).view(steps, self.windows, self.steps)
        noise = torch.randn((steps, self.windows, self.latent), generator=gen)
        offsets = torch.randn((steps, 2, self.windows * self.steps, self.dim), generator=gen)
        return [{"windows": feats[i], "rows": rows[i], "noise": noise[i], "offsets": offsets[i, 0],
                 "drift": offsets[i, 1]} for i in range(steps)]

    def _across(self, raw, draw, ctx) -> torch.Tensor:
        """``raw`` without its component along each row's expert move: an offset along the path
        would only move the state ahead or behind on it, where no action is wrong."""
        u = self.moves[draw["rows"].reshape(-1)]
        u = u / u.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return raw - (raw * u).sum(-1, keepdim=True) * u

    def offsets(self, draw, ctx) -> torch.Tensor:
        """(n, dim): how far each translated state's newest point is off the path."""
        return self._across(draw["offsets"] * (self.scale * self.move_length), draw, ctx)

    def history_offsets(self, draw, ctx) -> torch.Tensor:
        """(n, history * dim): the offset of every point of each state's history, oldest first:
        the newest point's offset, less ``drift`` per step back (an agent that has been
        drifting across the path, not only one that runs beside it)."""
        drift = self._across(draw["drift"] * (self.drift * self.move_length), draw, ctx)
        back = torch.arange(self.history - 1, -1, -1, dtype=drift.dtype).view(1, -1, 1)   # H-1 ... 0
        return (self.offsets(draw, ctx)[:, None, :] - back * drift[:, None, :]).reshape(drift.shape[0], -1)

    def policy_rows(self, draw, enc, ctx):
        z = reparameterize(enc[0], enc[1], draw["noise"]).detach()
        rows = draw["rows"].reshape(-1)
        shifted = ctx.expert_states[rows] + self.history_offsets(draw, ctx)
        return shifted, z.repeat_interleave(draw["rows"].shape[1], dim=0)

    def loss(self, draw, enc, means, ctx):
        policy = ctx.nets.policy
        target = corrective_actions(self.moves[draw["rows"].reshape(-1)] - self.gain * self.offsets(draw, ctx),
                                    self.rule, self.max_action)
        nll = -policy.log_prob_normalized(policy.act_norm(target), means).mean()
        return self.weight * nll, {"loss/corrective_nll": nll.detach()}


class BlendTerm:
    """blend_coef * squared distance of the policy's standardized mean at (s, z_a) from the same
    blend of its means at the two ends, (1 - a) mu(s, c_i) + a mu(s, c_j), where
    z_a = (1 - a) c_i + a c_j lies on the segment between two of the modes' centres c in the latent
    space, a ~ U(0, 1), and s are expert states of any mode (``blend_states = experts``) or states
    of the update's own rollouts, the PPO minibatch's (``rollouts``; expert states where a step has
    no minibatch).

    Nothing in the demonstrations or the discriminator asks for behaviour between modes, so the
    policy switches from one mode to the next wherever it likes, usually at once. This term asks for
    a blend only on the segments between centres, which is where a slider between two modes runs,
    and leaves the rest of the latent space to the other terms. The centres are the k-means
    centres (k = 2 .. :attr:`MAX_MODES` by silhouette, 2 restarts) of the encoder means of
    :attr:`CENTRE_WINDOWS` expert windows, found again by :meth:`refresh` every
    :attr:`REFRESH_EVERY` updates (~0.1 s each on the 2-core machine beside other runs); with fewer
    than two groups the term asks nothing (its rows are the centre's own).

    The idea behind rollout states: a policy linear in z at every state moves, at z_a, by the same blend of the
    two modes' vector fields, whose attractor lies between theirs (two orbits' attractions blend
    into one between them). Linear only on the demonstrations' states, it can still switch: at
    codes between two circles' it was (loss 0.004-0.009 on circle, seed 0) and the rollouts
    still jumped from one circle to the other (largest step 0.90-1.00 of the change).

    Gradients flow through all three means: with the ends' blend held fixed as a target the
    policy chased it (moving the middle moved the ends more; the loss grew 10^4-fold in 50 Adam
    steps on circle's networks), as a bootstrapped target can."""

    name = "blend"
    needs_rollout = False
    CENTRE_WINDOWS = 256
    MAX_MODES = 6
    STATES = 4
    REFRESH_EVERY = 10

    def __init__(self, cfg: TrainConfig, spec: KinematicSpec, expert: ExpertArrays) -> None:
        self.weight, self.pairs, self.latent = cfg.blend_coef, cfg.blend_pairs, cfg.latent_dim
        self.on_rollouts = cfg.blend_states == "rollouts"
        self.centres = np.zeros((1, self.latent), dtype=np.float32)
        self.k, self.calls = 1, 0

    def refresh(self, nets: Nets, sampler: ExpertSampler) -> None:
        """The modes' centres from the current encoder (no gradients), at the first call and every
        :attr:`REFRESH_EVERY` calls after it."""
        from common.clusters import best_kmeans
        self.calls += 1
        if (self.calls - 1) % self.REFRESH_EVERY:
            return
        feats = torch.from_numpy(sampler.code_features(sampler.windows(self.CENTRE_WINDOWS)))
        with torch.no_grad():
            mu = nets.encoder(feats)[0].double().numpy()
        best = best_kmeans(mu, self.MAX_MODES, sampler.rng, restarts=2)
        if best is None:
            self.centres, self.k = mu.mean(0, keepdims=True).astype(np.float32), 1
            return
        labels, k, _ = best
        self.centres = np.stack([mu[labels == j].mean(0) for j in range(k)]).astype(np.float32)
        self.k = k

    def draw(self, sampler: ExpertSampler, gen: torch.Generator, steps: int) -> list[Draw]:
        n, k = steps * self.pairs, self.k
        a = sampler.rng.integers(0, k, size=n)
        b = (a + sampler.rng.integers(1, k, size=n)) % k if k > 1 else a
        rows = sampler.rng.integers(0, len(sampler.x.states), size=(n, self.STATES))
        alpha = torch.rand((steps, self.pairs, 1), generator=gen)
        ca = torch.from_numpy(self.centres[a]).view(steps, self.pairs, -1)
        cb = torch.from_numpy(self.centres[b]).view(steps, self.pairs, -1)
        rows = torch.from_numpy(rows).view(steps, self.pairs, self.STATES)
        where = torch.rand((steps, self.pairs * self.STATES), generator=gen) if self.on_rollouts else None
        return [{"ends": torch.stack([ca[i], cb[i]]), "alpha": alpha[i], "rows": rows[i],
                 **({} if where is None else {"where": where[i]})} for i in range(steps)]

    def states(self, draw, ctx) -> torch.Tensor:
        """(pairs * STATES, obs_dim): the states the term asks its blends at."""
        if self.on_rollouts and ctx.ppo_obs is not None:
            n = ctx.ppo_obs.shape[0]
            return ctx.ppo_obs[(draw["where"] * n).long().clamp_max(n - 1)]
        return ctx.expert_states[draw["rows"].reshape(-1)]

    def policy_rows(self, draw, enc, ctx):
        ca, cb = draw["ends"]
        za = (1.0 - draw["alpha"]) * ca + draw["alpha"] * cb
        codes = torch.cat([ca, cb, za]).repeat_interleave(self.STATES, dim=0)
        return self.states(draw, ctx).repeat(3, 1), codes

    def loss(self, draw, enc, means, ctx):
        means = ctx.nets.policy.mixture_mean(means)     # a mixture's expected action
        at_a, at_b, between = means.view(3, self.pairs, self.STATES, -1)
        alpha = draw["alpha"][:, :, None]
        err = (between - (1.0 - alpha) * at_a - alpha * at_b).pow(2).sum(-1).mean()
        return self.weight * err, {"loss/blend": err.detach()}


def _code_features(sampler: ExpertSampler, idx: np.ndarray, steps: int, per_step: int) -> torch.Tensor:
    """The encoder's input for the codes of windows ``idx`` (``steps * per_step``), one group of
    ``per_step`` per joint step: (steps, per_step, window_dim), or (steps, per_step, 8,
    window_dim) under ``episode_code = "demonstration"``."""
    feats = torch.from_numpy(sampler.code_features(idx))
    return feats.view(steps, per_step, *feats.shape[1:])


def corrective_actions(moves: torch.Tensor, rule: str, max_action: float) -> torch.Tensor:
    """The action that makes each move (n, dim) under an action rule: its unit vector for
    ``direction`` (e_1 for a null move), the move clipped to +-max_action for ``displacement``."""
    if rule == "displacement":
        return moves.clamp(-max_action, max_action)
    norm = moves.norm(dim=-1, keepdim=True)
    e1 = torch.zeros_like(moves)
    e1[..., 0] = 1.0
    return torch.where(norm < 1e-8, e1, moves / norm.clamp_min(1e-8))


def expert_moves(arrays: ExpertArrays, spec: KinematicSpec) -> np.ndarray:
    """(M, dim): for each expert step row, its next position minus its current one (the newest
    point of the next row's history); the last step of a trajectory, whose next position is not
    kept, uses the move its action makes without noise (speed * a / |a|, or a clipped)."""
    d = spec.dim
    pos = arrays.states[:, -d:].astype(np.float64)
    moves = np.empty_like(pos)
    moves[:-1] = pos[1:] - pos[:-1]
    last = arrays.step_offsets[1:] - 1
    eff = spec.effective_action(arrays.actions[last])
    moves[last] = eff * spec.speed if spec.action_rule == "direction" else eff
    return moves.astype(np.float32)


TERMS: dict[str, type] = {"cvae": CvaeTerm, "contrastive": ContrastiveTerm, "posterior": PosteriorTerm,
                          "mmd": MmdTerm, "corrective": CorrectiveTerm, "blend": BlendTerm}


def make_terms(names: tuple[str, ...], cfg: TrainConfig, spec: KinematicSpec, expert: ExpertArrays
               ) -> tuple[JointTerm, ...]:
    """The model's terms, in its order, without those whose weight is 0."""
    unknown = [n for n in names if n not in TERMS]
    if unknown:
        raise ValueError(f"unknown joint term(s) {unknown}; known: {sorted(TERMS)}")
    terms = (TERMS[n](cfg, spec, expert) for n in names)
    return tuple(t for t in terms if t.weight > 0)
