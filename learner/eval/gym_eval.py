"""Evaluation and generation on Gymnasium tasks: the policy rolled out in the real environment.

Positions are the task's (``GymSpec.positions``: on maze3 the point's x, y; the whole observation
where a task defines none), normalized per dimension by the min/max of the TRAINING
demonstrations for the MSE scores, as on the kinematic tasks.

- Prior samples: ``eval_samples`` codes z ~ N(0, I), each rolled out from a fresh reset (seeds
  from the evaluation seed). Per sample: its mode (the task's labeller, e.g. maze3's route; -1 =
  none), success (the environment's ``info["success"]`` at the end, where it reports one) and
  its distance to the nearest held-out demonstration: the path distance
  (:func:`learner.eval.scores.path_distance`) where the task sets a ``path_tolerance``, else the
  MSE of normalized positions. Precision is the share within the tolerance (or below
  ``eval_precision_mse``); the share per mode is over all samples (``none`` included).
- S-MSE: for each held-out trajectory, the closest prior sample (time-aligned MSE of normalized
  positions; a sample that ended early is padded with its last point).
- R-MSE (models with an encoder): for each held-out trajectory, ``RECONSTRUCTIONS`` codes from
  q(z | a random window of it), rolled out from the reset seed it was recorded with where known;
  the closest counts.
- Code transfer (models with an encoder, tasks that record reset seeds): one of those codes per
  held-out trajectory rolled out from a fresh reset instead (``code_transfer``): the share that
  keep their trajectory's mode, and the share judged precise. A gap to the reconstructions' own
  numbers says the codes also carry their episode's situation, which a prior sample does not meet.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from common.atomic import atomic_write
from common.gaussian import reparameterize
from common.gym_env import GymVecEnv
from learner.eval import scores

RECONSTRUCTIONS = 4
"""Reconstructions per held-out trajectory for R-MSE (each is a simulator rollout)."""
MAX_BATCH = 256
"""Environments stepped together."""


@dataclass(frozen=True)
class GymRollouts:
    """K rollouts, NaN after each episode's end."""
    observations: np.ndarray   # (K, T + 1, obs_dim)
    actions: np.ndarray        # (K, T, act_dim), as the policy chose them (before clipping)
    positions: np.ndarray      # (K, T + 1, dim)
    lengths: np.ndarray        # (K,) steps of each episode
    success: np.ndarray        # (K,) bool: the environment reported success at the end

    def paths(self) -> list[np.ndarray]:
        return [p[: n + 1] for p, n in zip(self.positions, self.lengths)]

    def episodes(self) -> list[np.ndarray]:
        """Each rollout's observations (T_i + 1, obs_dim)."""
        return [o[: n + 1] for o, n in zip(self.observations, self.lengths)]


def judge_rollouts(info, r: GymRollouts, held, max_steps: int):
    """(labels or None, Judgement or None) of rollouts ``r``: the task's judge where it has one,
    else its labeller of positions, else neither."""
    if info.judge is not None:
        j = info.judge(r.episodes(), r.lengths < max_steps, held)
        return np.asarray(j.labels, dtype=np.int64), j
    if info.label is not None:
        return np.array([info.label(p) for p in r.paths()], dtype=np.int64), None
    return None, None


@torch.no_grad()
def rollout_gym(nets, spec, z: np.ndarray, *, rng: np.random.Generator, deterministic: bool,
                seeds: np.ndarray | None = None, max_steps: int | None = None, positions=None) -> GymRollouts:
    """Roll out one episode per code (row of ``z``) in ``spec``'s environment, from resets with
    ``seeds`` (one per code) or seeds drawn from ``rng``; ``positions`` (one episode's
    observations -> its positions) replaces the spec's position columns."""
    z = np.atleast_2d(np.asarray(z, dtype=np.float32))
    parts = []
    for c0 in range(0, len(z), MAX_BATCH):
        sl = slice(c0, min(len(z), c0 + MAX_BATCH))
        parts.append(_rollout_batch(nets, spec, z[sl], rng, deterministic,
                                    None if seeds is None else np.asarray(seeds)[sl], max_steps or spec.max_steps,
                                    positions))
    T = max(p.actions.shape[1] for p in parts)

    def padded(a: np.ndarray, length: int) -> np.ndarray:   # NaN rows after the batch's last step
        return np.concatenate([a, np.full((len(a), length - a.shape[1]) + a.shape[2:], np.nan)], axis=1)
    return GymRollouts(observations=np.concatenate([padded(p.observations, T + 1) for p in parts]),
                       actions=np.concatenate([padded(p.actions, T) for p in parts]),
                       positions=np.concatenate([padded(p.positions, T + 1) for p in parts]),
                       lengths=np.concatenate([p.lengths for p in parts]),
                       success=np.concatenate([p.success for p in parts]))


def _rollout_batch(nets, spec, z, rng, deterministic, seeds, steps, positions=None) -> GymRollouts:
    K = len(z)
    env = GymVecEnv(spec, K, rng)
    try:
        obs = env.reset(seeds=seeds) if seeds is not None else env.observation()
        O = np.full((K, steps + 1, spec.obs_dim), np.nan)
        A = np.full((K, steps, spec.act_dim), np.nan)
        O[:, 0] = obs
        alive = np.ones(K, dtype=bool)
        lengths = np.full(K, steps, dtype=np.int64)
        success = np.zeros(K, dtype=bool)
        zt = torch.from_numpy(z)
        for t in range(steps):
            o = torch.from_numpy(obs)
            a = nets.policy.act(o, zt, deterministic=deterministic, rng=rng)
            a = a.numpy().astype(np.float64)
            obs, done = env.step(a)
            A[alive, t] = a[alive]
            O[alive, t + 1] = obs[alive]
            ended = alive & done
            lengths[ended] = t + 1
            success[ended] = env.success[ended]
            alive &= ~done
            if not alive.any():
                O, A = O[:, : t + 2], A[:, : t + 1]
                break
    finally:
        env.close()
    ok = np.all(np.isfinite(O), axis=-1)
    if positions is None:
        P = np.full(O.shape[:2] + (spec.dim,), np.nan)
        P[ok] = spec.positions(O[ok])
    else:                                   # per episode (its finite rows are a prefix)
        per = [positions(O[k, ok[k]]) for k in range(K)]
        P = np.full(O.shape[:2] + (per[0].shape[1],), np.nan)
        for k in range(K):
            P[k, : len(per[k])] = per[k]
    return GymRollouts(observations=O, actions=A, positions=P, lengths=lengths, success=success)


def _aligned(path: np.ndarray, length: int) -> np.ndarray:
    return scores.align(path[np.all(np.isfinite(path), axis=1)], length)


def evaluate_gym(run, *, trajectories: int | None = None, samples: int | None = None, seed: int = 0,
                 figures_dir: Path | None = None, log=print) -> dict:
    """``mmgail eval`` of a run on a Gymnasium task (see the module docstring)."""
    from common.expert_arrays import build_expert_arrays
    from learner.eval.evaluate import _rel as rel
    from learner.eval.evaluate import aggregate_posterior, model_size_mb, part_rng, posterior_codes
    cfg, task, nets, spec, info = run.cfg, run.task, run.nets, run.task.spec, run.task.gym
    held = task.heldout
    n_gt = min(trajectories or cfg.eval_trajectories, held.num_trajectories)
    pick = _balanced(held.modes, n_gt)
    held = held.subset(pick)
    seeds = None if info.heldout_seeds is None else np.asarray(info.heldout_seeds)[pick]
    K = samples or cfg.eval_samples
    low, high = scores.position_bounds(list(task.train.positions))
    gts = [scores.normalize(p, low, high) for p in held.positions]
    arrays = build_expert_arrays(held, window=cfg.window, history=1)
    det = cfg.eval_deterministic
    name = run.checkpoint.name if run.checkpoint is not None else "current weights"
    log(f"evaluating {name} (iteration {run.iteration}) in {spec.env_id}: {n_gt} held-out trajectories, "
        f"{K} prior samples")

    # prior samples ---------------------------------------------------------------------------
    rng = part_rng(seed, "prior")
    z = rng.standard_normal((K, cfg.latent_dim))
    prior = rollout_gym(nets, spec, z, rng=rng, deterministic=det, positions=info.positions)
    paths = prior.paths()
    normed = [scores.normalize(p, low, high) for p in paths]
    acc_s = scores.MinMseAccumulator(gts)
    for i in range(n_gt):
        acc_s.update(np.full(K, i), np.stack([_aligned(p, len(gts[i])) for p in normed]))
    judged = None
    if info.judge is not None:
        judged_labels, judged = judge_rollouts(info, prior, held, spec.max_steps)
        dist, precise = np.asarray(judged.distance, dtype=np.float64), np.asarray(judged.precise, dtype=bool)
        if judged.success is not None:
            prior = dataclasses.replace(prior, success=np.asarray(judged.success, dtype=bool))
    elif info.path_tolerance is not None:
        dist = np.array([min(scores.path_distance(p, g) for g in held.positions) for p in paths])
        precise = dist <= info.path_tolerance
    else:
        _, dist = scores.nearest_reference(normed, gts)
        precise = dist < cfg.eval_precision_mse
    result: dict = {
        "checkpoint": rel(run.checkpoint, run.run_dir) if run.checkpoint is not None else None,
        "iteration": run.iteration, "weights": run.weights, "env": cfg.env, "environment": spec.env_id,
        "heldout_trajectories": n_gt, "samples": K, "deterministic_policy": det, "model": cfg.model,
        "s_mse": acc_s.mean(), "s_mse_x1e3": acc_s.mean() * 1e3,
        "precision": float(precise.mean()),
        "precision_rule": (judged.rule if judged is not None else f"path distance <= {info.path_tolerance}"
                           if info.path_tolerance is not None else f"MSE < {cfg.eval_precision_mse}"),
        "success": float(prior.success.mean()), "episode_length": float(prior.lengths.mean()),
        "sample_distance": [round(float(v), 6) for v in dist],
        "model_size_mb": model_size_mb(nets),
    }
    if judged is not None:
        result.update(judged.extra)
        if info.expert is not None:
            result["expert_reference"] = _expert_reference(run, held, K, seed)
    names = info.mode_names or held.mode_names
    labels = None
    if judged is not None:
        labels = judged_labels
    elif info.label is not None:
        labels = np.array([info.label(p) for p in paths], dtype=np.int64)
    elif held.modes is not None:    # no labeller: the mode of the nearest held-out demonstration
        near, _ = scores.nearest_reference(normed, gts)
        labels = held.modes[near].astype(np.int64)
        names = names or tuple(str(m) for m in range(int(held.modes.max()) + 1))
    if labels is not None:
        share = {n: float(np.mean(labels == m)) for m, n in enumerate(names)}
        share["none"] = float(np.mean(labels < 0))
        result["sample_modes"] = [names[m] if m >= 0 else "none" for m in labels]
        result["mode_coverage"] = share
        result["min_mode_share"] = min(share[n] for n in names)
        result["precision_by_mode"] = {n: (float(precise[labels == m].mean()) if np.any(labels == m) else None)
                                       for m, n in enumerate(names)}
        result["success_by_mode"] = {n: (float(prior.success[labels == m].mean()) if np.any(labels == m) else None)
                                     for m, n in enumerate(names)}
        if judged is not None and held.modes is not None:
            j = info.judge(list(held.observations), np.zeros(held.num_trajectories, dtype=bool), held)
            result["heldout_label_agreement"] = float(np.mean(np.asarray(j.labels) == held.modes))
        elif info.label is not None and held.modes is not None:     # does the labeller agree with the recording?
            held_labels = np.array([info.label(p) for p in held.positions])
            result["heldout_label_agreement"] = float(np.mean(held_labels == held.modes))
        result["mode_rule"] = ("the task's judge" if judged is not None else "the task's labeller"
                               if info.label is not None else "nearest held-out demonstration")
    else:
        result["mode_coverage"] = None

    # R-MSE -----------------------------------------------------------------------------------
    result["r_mse"] = result["r_mse_x1e3"] = None
    codes = None
    if nets.spec.has_encoder:
        traj = np.repeat(np.arange(n_gt), RECONSTRUCTIONS)
        rng = part_rng(seed, "reconstructions")
        mu, logvar = posterior_codes(nets, arrays, traj, rng)
        zr = reparameterize(mu, logvar, rng.standard_normal(mu.shape))
        rec = rollout_gym(nets, spec, zr, rng=rng, deterministic=det,
                          seeds=None if seeds is None else seeds[traj], positions=info.positions)
        acc_r = scores.MinMseAccumulator(gts)
        rpaths = [scores.normalize(p, low, high) for p in rec.paths()]
        for i in range(n_gt):
            block = rpaths[i * RECONSTRUCTIONS:(i + 1) * RECONSTRUCTIONS]
            acc_r.update(np.full(len(block), i), np.stack([_aligned(p, len(gts[i])) for p in block]))
        result["r_mse"] = acc_r.mean()
        result["r_mse_x1e3"] = acc_r.mean() * 1e3
        rec_labels, rec_judged = judge_rollouts(info, rec, held, spec.max_steps)
        rec_success = rec.success if rec_judged is None or rec_judged.success is None else rec_judged.success
        result["reconstruction_success"] = float(np.mean(rec_success))     # as the prior samples' success
        if rec_labels is not None and held.modes is not None:   # does a held-out window's code keep its mode?
            result["reconstruction_mode_agreement"] = float(np.mean(rec_labels == held.modes[traj]))
        if rec_judged is not None:      # precision at the data's own codes, against the prior's
            result["reconstruction_precision"] = float(np.mean(rec_judged.precise))
        result["reconstructions_per_trajectory"] = RECONSTRUCTIONS
        result["reconstruction_starts"] = "recorded reset seeds" if seeds is not None else "fresh resets"
        if seeds is not None:
            result["code_transfer"] = _code_transfer(run, held, zr[::RECONSTRUCTIONS], part_rng(seed, "transfer"))
        wtraj = np.repeat(np.arange(n_gt), 8)
        codes = posterior_codes(nets, arrays, wtraj, part_rng(seed, "codes"))
        result["aggregate_posterior"] = aggregate_posterior(codes[0], codes[1], np.random.default_rng([seed, 2025]))
        if held.modes is not None and len(np.unique(held.modes)) > 1:
            result["silhouette"] = scores.silhouette(codes[0], held.modes[wtraj])
    if figures_dir is not None:
        result["figures"] = [rel(p, run.run_dir) for p in _figures(run, paths, labels, names, held, figures_dir, codes,
                                                                       prior.episodes())]
    if codes is not None and names and held.modes is not None and len(np.unique(held.modes)) > 1:
        result.update(_interpolation(run, codes[0], held.modes[wtraj], list(names), low, high, figures_dir,
                                     np.random.default_rng([seed, 2027])))
    return result


def _code_transfer(run, held, z: np.ndarray, rng: np.random.Generator) -> dict:
    """Held-out codes (one per held-out trajectory, ``z[i]`` from trajectory i) rolled out from
    fresh resets instead of the resets their trajectories were recorded with: does a code carry
    its mode into a situation its demonstration never met (other traffic, another start)? A
    code that also encodes its episode's situation keeps its mode from the recorded reset and
    loses it from a fresh one. Reports the share of rollouts whose mode is their trajectory's,
    and, where the task judges precision, the share judged precise (and the extra judgements)."""
    info = run.task.gym
    r = rollout_gym(run.nets, run.task.spec, z, rng=rng, deterministic=run.cfg.eval_deterministic,
                    positions=info.positions)
    labels, judged = judge_rollouts(info, r, held, run.task.spec.max_steps)
    out: dict = {"rollouts": int(len(z)), "starts": "fresh resets"}
    if labels is not None and held.modes is not None:
        out["mode_agreement"] = float(np.mean(labels == held.modes[:len(z)]))
    if judged is not None:
        out["precision"] = float(np.mean(judged.precise))
        out.update({k: v for k, v in judged.extra.items() if isinstance(v, (int, float))})
    return out


def _expert_reference(run, held, samples: int, seed: int) -> dict:
    """The expert's own episodes (as many a mode as make ``samples``, fresh reset seeds) judged as
    the prior samples are: the precision, shares and crash rate the task's rule gives the process
    that made the data, and its confusion (per recorded mode, how many episodes the rule gives
    each mode): the shares a perfect imitator of a uniform mix would get."""
    from learner.eval.evaluate import part_rng
    info, spec, cfg = run.task.gym, run.task.spec, run.cfg
    names = list(info.mode_names)
    per_mode = max(1, -(-samples // len(names)))
    rec_seed = int(part_rng(seed, "expert").integers(2**31))
    while rec_seed in (cfg.demo_seed, cfg.heldout_seed):
        rec_seed += 1
    rec = info.expert(per_mode, rec_seed)
    episodes = list(rec.observations)
    ended = np.array([len(o) - 1 < spec.max_steps for o in episodes])
    j = info.judge(episodes, ended, held)
    labels = np.asarray(j.labels)
    return {"episodes": len(episodes), "record_seed": rec_seed, "precision": float(np.mean(j.precise)),
            "mode_coverage": {n: float(np.mean(labels == m)) for m, n in enumerate(names)},
            "label_agreement": float(np.mean(labels == rec.modes)), "crash_rate": float(np.mean(ended)),
            "precision_by_mode": {n: float(np.mean(j.precise[rec.modes == m])) for m, n in enumerate(names)},
            "confusion": {n: {o: int(np.sum((rec.modes == m) & (labels == k))) for k, o in enumerate(names)}
                          for m, n in enumerate(names)}}


def _interpolation(run, means, wmodes, names, low, high, figures_dir, rng) -> dict:
    """Interpolation between every pair of modes (:mod:`learner.eval.interpolation`): the codes of
    a pair all start from one reset; progress on the task's positions (an episode that ended is
    held at its last point), the route of each rollout where the task labels routes."""
    from learner.eval import interpolation as itp
    cfg, info, spec = run.cfg, run.task.gym, run.task.spec
    k = cfg.eval_interpolation_codes
    records = []
    for a, b in itp.mode_pairs(names, np.unique(wmodes)):
        reset = int(rng.integers(2**31))
        got = {}

        def rollout(z):
            r = rollout_gym(run.nets, spec, z, rng=rng, deterministic=cfg.eval_deterministic,
                            seeds=np.full(len(z), reset), positions=info.positions)
            got["r"] = r
            return np.stack([scores.align(p, r.positions.shape[1]) for p in r.paths()])
        keep = (wmodes == a) | (wmodes == b)
        rec = itp.interpolate_pairs(means[keep], wmodes[keep], names, k=k, rollout=rollout,
                                    normalize=lambda p: scores.normalize(p, low, high), features=None)[0]
        rec.pop("_positions")
        r = got["r"]
        rec["success"] = r.success.astype(bool).tolist()
        route, _ = judge_rollouts(info, r, run.task.heldout, spec.max_steps)
        if route is not None:
            rec["modes"] = [names[m] if m >= 0 else "none" for m in route]
        if figures_dir is not None:
            from learner.eval import figures
            out = Path(figures_dir) / f"fig7_interpolation_{rec['from']}_{rec['to']}.png"
            figures.plot_paths(out, r.paths(), route, names, info.draw_background,
                               f"{cfg.env}: {rec['from']} -> {rec['to']}, {k} codes")
            rec["figure"] = str(out.relative_to(run.run_dir)) if out.is_relative_to(run.run_dir) else str(out)
        records.append(rec)
    return {"interpolation_pairs": records, "interpolation_summary": itp.summary(records, None)}


def _balanced(modes: np.ndarray | None, n: int) -> np.ndarray:
    """``n`` held-out indices, round robin over the modes where labelled."""
    if modes is None:
        return np.arange(n)
    rank = np.empty(len(modes), dtype=np.int64)
    for m in np.unique(modes):
        where = np.flatnonzero(modes == m)
        rank[where] = np.arange(len(where))
    return np.sort(np.lexsort((modes, rank))[:n])


def _figures(run, paths, labels, names, held, out: Path, codes, episodes) -> list[Path]:
    from learner.eval import figures
    out.mkdir(parents=True, exist_ok=True)
    info, files = run.task.gym, []
    p = out / "fig_prior_samples.png"
    figures.plot_paths(p, paths, labels, names, info.draw_background,
               f"{run.cfg.env}: prior samples (iteration {run.iteration})")
    files.append(p)
    p = out / "fig_heldout.png"
    figures.plot_paths(p, list(held.positions), held.modes, names, info.draw_background,
                       f"{run.cfg.env}: held-out demonstrations")
    files.append(p)
    if codes is not None:
        p = out / "fig6_latent.png"
        wmodes = None if held.modes is None else np.repeat(held.modes, 8)
        figures.plot_latent(p, codes[0], wmodes, names, f"{run.cfg.env}: encoder means of held-out data")
        files.append(p)
    if info.figures is not None:
        files += info.figures(out, episodes, labels, names, f"{run.cfg.env}: prior samples (iteration {run.iteration})")
    return files


def generate_gym(run, z: np.ndarray, *, steps: int | None, out_npz: Path, out_png: Path, seed: int = 0) -> dict:
    """Roll out each code from a fresh reset; write observations, actions, episode lengths and
    positions (N, T, dim; NaN after an episode's end) with the codes (.npz), and a figure."""
    info = run.task.gym
    rng = np.random.default_rng(seed)
    z = np.atleast_2d(np.asarray(z, dtype=np.float64))
    r = rollout_gym(run.nets, run.task.spec, z, rng=rng, deterministic=run.cfg.eval_deterministic, max_steps=steps,
                    positions=info.positions)
    atomic_write(out_npz, lambda fh: np.savez(fh, observations=r.observations, actions=r.actions, lengths=r.lengths,
                                              positions=r.positions, success=r.success, z=z))
    paths = r.paths()
    labels, _ = judge_rollouts(info, r, run.task.heldout, steps or run.task.spec.max_steps)
    from learner.eval import figures
    figures.plot_paths(out_png, paths, labels, info.mode_names, info.draw_background,
                       f"{run.cfg.env}: generated trajectories")
    out = {"npz": str(out_npz), "png": str(out_png), "steps": int(r.observations.shape[1] - 1),
           "z": z.tolist(), "lengths": r.lengths.tolist(), "success": r.success.tolist()}
    if info.figures is not None:
        out["figures"] = [str(p) for p in info.figures(Path(out_png).parent, r.episodes(), labels, info.mode_names,
                                                        f"{run.cfg.env}: generated", stem=Path(out_png).stem)]
    if labels is not None:
        out["modes"] = [info.mode_names[m] if m >= 0 else "none" for m in labels]
    return out
