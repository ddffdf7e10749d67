"""``mmgail eval`` and ``mmgail generate``: R-MSE, S-MSE, mode coverage, latent silhouette, and
the reconstruction / latent-space / interpolation figures.

Protocol: positions are normalized per dimension by the min/max of the TRAINING expert
demonstrations. The held-out set (same experts, another seed, or the held-out share of a user's
file) is never seen by training. For each held-out trajectory, generated trajectories start from
its first point; one that stops early is padded with its last point.
- R-MSE: ``eval_samples`` reconstructions per held-out trajectory with z ~ q(z | a random window
  of it); the closest one counts; averaged over trajectories.
- S-MSE: ``eval_samples`` codes z ~ N(0, I), the same set for every held-out trajectory; the
  closest rollout counts; averaged.
- mode coverage: prior sample j, rolled out from held-out trajectory j's start, takes the mode
  of the nearest held-out expert trajectory; share per mode. A run with ``start_from_code``
  starts sample j where the training demonstration nearest its code starts instead, runs it
  for the longest held-out length, and compares it with each held-out trajectory over that
  trajectory's length (precision, mode coverage and ``generate`` alike).
  Where the held-out trajectories differ in length (a user's ragged file), every precision
  sample is likewise run for the longest held-out length and compared with each held-out
  trajectory over that trajectory's length, not cut to the length of the one whose start it
  uses; with equal lengths (circle, traffic) the two are the same.
- silhouette: of encoder means of held-out windows, by mode label.
- heldout_self_precision: the held-out trajectories scored as samples against the others (how
  the precision threshold fits the data); ``--reference FILE`` scores a file's trajectories as
  the samples are (``learner/eval/reference.py``).
"""

from __future__ import annotations

import dataclasses
import json
import zlib

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from common.atomic import atomic_write
from common.config import TrainConfig
from common.envs import KinematicSpec, KinematicVecEnv
from common.gaussian import mmd2, reparameterize
from learner.algo.networks import Nets
from learner.eval import figures, scores
from learner.eval.reference import ReferenceError, check_reference, heldout_self_precision, score_reference
from common.demos import load_demos
from learner.data.checkpoint import CheckpointError, load_latest
from common.expert_arrays import (ExpertArrays, build_expert_arrays, code_features, demonstration_codes,
                                  nearest_demonstration)
from learner.data.task import Task, load_task
from learner.algo.averaging import averaged_state
from learner.algo.state import build_nets

MAX_BATCH = 8192  # rollouts stepped together


@dataclass
class LoadedRun:
    run_dir: Path
    cfg: TrainConfig
    task: Task
    nets: Nets
    checkpoint: Path | None
    iteration: int
    weights: str = "current"    # "average" when the run's weight average was loaded


WEIGHTS = ("average", "current")


def load_run(run_dir: str | Path, *, cfg_overrides: dict | None = None, weights: str = "average") -> LoadedRun:
    """The newest readable checkpoint of a run, with its task and networks. A checkpoint with
    missing or malformed fields, one from another task than the run's ``config.toml``, or one
    whose expert set cannot be rebuilt any more is refused with a :class:`CheckpointError`.

    ``weights="average"`` loads the policy and encoder weight average where the run keeps one
    (``average_decay`` > 0), else the current weights; ``"current"`` always the current ones."""
    if weights not in WEIGHTS:
        raise ValueError(f"load_run: weights must be one of {WEIGHTS}, got {weights!r}")
    run_dir = Path(run_dir)
    path, state = load_latest(run_dir)
    try:
        cfg = TrainConfig.from_mapping(state["config"], origin=str(path), saved=True)
        nets_state, iteration = state["learner"]["nets"], int(state["iteration"])
        average = state["learner"].get("average") if weights == "average" else None
        if average is not None:
            nets_state = averaged_state(nets_state, average)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise CheckpointError(f"{path}: missing or malformed field ({type(exc).__name__}: {exc})") from None
    saved = run_dir / "config.toml"
    if saved.is_file():
        run_cfg = TrainConfig.load(saved, saved=True)
        differ = [k for k in ("env", "model", "latent_dim", "window", "hidden", "seed") if
                  getattr(run_cfg, k) != getattr(cfg, k)]
        if differ:
            raise CheckpointError(f"{path} does not belong to this run: it has "
                                  f"{', '.join(f'{k}={getattr(cfg, k)!r}' for k in differ)}, {saved} has "
                                  f"{', '.join(f'{k}={getattr(run_cfg, k)!r}' for k in differ)}")
    if cfg_overrides:
        cfg = cfg.replace(**cfg_overrides)
    task = load_task(cfg, run_dir, log=lambda m: None, must_have_manifold=True)
    if state.get("expert_digest") != task.train.digest():
        raise CheckpointError(f"{path}: the training demonstrations rebuilt from its config ({task.train.source}) "
                              "are not the ones it was trained on (the file changed?); evaluate with the original")
    expert = build_expert_arrays(task.train, window=cfg.window, history=task.spec.history)
    nets = build_nets(cfg, task.spec, expert)
    try:
        nets.load_state_dict(nets_state)
    except (RuntimeError, TypeError, KeyError) as exc:
        raise CheckpointError(f"{path}: its networks do not fit its config ({str(exc).splitlines()[0]})") from None
    nets.eval()
    return LoadedRun(run_dir, cfg, task, nets, path, iteration, "average" if average is not None else "current")


@torch.no_grad()
def rollout_positions(nets: Nets, spec: KinematicSpec, z: np.ndarray, starts: np.ndarray, steps: int, *,
                      deterministic: bool, rng: np.random.Generator) -> np.ndarray:
    """Roll out the policy for ``steps`` steps from each start with each z (row-paired).

    Returns positions (K, steps+1, dim); after an episode ends its last point is repeated.
    """
    K = len(z)
    env = KinematicVecEnv(spec, K, rng)
    obs = env.reset(starts=np.asarray(starts, dtype=np.float64))
    out = np.empty((K, steps + 1, spec.dim), dtype=np.float64)
    out[:, 0] = env.position
    alive = np.ones(K, dtype=bool)
    zt = torch.as_tensor(z, dtype=torch.float32)
    for t in range(steps):
        o = torch.from_numpy(obs)
        a = nets.policy.act(o, zt, deterministic=deterministic, rng=rng)
        obs, done = env.step(a.numpy().astype(np.float64))
        pos = env.position
        out[:, t + 1] = np.where(alive[:, None], pos, out[:, t])
        alive &= ~done
        if not alive.any():
            out[:, t + 2:] = out[:, t + 1: t + 2]
            break
    return out


@torch.no_grad()
def encode_windows(nets: Nets, arrays: ExpertArrays, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mu, logvar = nets.encoder(torch.from_numpy(arrays.window_features(idx)))
    return mu.numpy(), logvar.numpy()


def model_size_mb(nets: Nets) -> float:
    """Parameters of the networks the model trains (see Nets.used_modules), in MB (10^6 bytes,
    float32 as saved)."""
    seen, total = set(), 0
    for mod in nets.used_modules().values():
        for p in mod.parameters():
            if id(p) not in seen:
                seen.add(id(p))
                total += p.numel() * p.element_size()
    return total / 1e6


class _WindowCodes:
    """Codes from a window network (the window encoder, or InfoGAIL's posterior): a random window
    of each trajectory."""
    per_trajectory = 8          # windows per held-out trajectory in the latent plots and silhouette

    def __init__(self, net: str) -> None:
        self.net = net

    def __call__(self, nets: Nets, arrays: ExpertArrays, traj: np.ndarray, rng: np.random.Generator):
        per = nets.code_per if self.net == "encoder" else 1    # episode_code: a window's or its demonstration's
        feats = torch.from_numpy(code_features(arrays, _window_choice(arrays, traj, rng), per))
        mu, logvar = getattr(nets, self.net)(feats)
        return mu.numpy(), logvar.numpy()


class _TrajectoryCodes:
    """Codes of whole trajectories through cVAE-BC's GRU encoder."""
    per_trajectory = 1

    def __call__(self, nets: Nets, arrays: ExpertArrays, traj: np.ndarray, rng: np.random.Generator):
        mus, lvs = [], []
        for c0 in range(0, len(traj), 256):
            obs, act, lens = arrays.padded_trajectories(traj[c0:c0 + 256])
            mu, lv = nets.traj_encoder(torch.from_numpy(obs), torch.from_numpy(act), torch.from_numpy(lens))
            mus.append(mu.numpy())
            lvs.append(lv.numpy())
        return np.concatenate(mus), np.concatenate(lvs)


CODE_SOURCES = {"encoder": _WindowCodes("encoder"), "posterior": _WindowCodes("posterior"),
                "trajectory": _TrajectoryCodes()}
"""How each model's ``codes`` (see common/models.py) maps data to codes."""


@torch.no_grad()
def posterior_codes(nets: Nets, arrays: ExpertArrays, traj: np.ndarray, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray] | None:
    """(mu, logvar) of q(z | data) for trajectories ``traj`` of ``arrays``, by the model's code
    source; None for models without an encoder (they have no R-MSE)."""
    if nets.spec.codes is None:
        return None
    return CODE_SOURCES[nets.spec.codes](nets, arrays, traj, rng)


def _window_choice(arrays: ExpertArrays, traj: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    nwin = np.diff(arrays.window_offsets)[traj]
    return arrays.window_offsets[traj] + (rng.random(len(traj)) * nwin).astype(np.int64)


def evaluate_run(run: LoadedRun, *, trajectories: int | None = None, samples: int | None = None,
                 seed: int = 0, figures_dir: Path | None = None, log=print, reference=None) -> dict:
    """``mmgail eval`` of a run (see the module docstring); with ``figures_dir`` also the quality
    curve of the run's in-training evaluations where it has any; with ``reference`` (a path to
    an ``.npz`` of point trajectories) that set scored as the samples are (``reference.py``)."""
    if reference is not None and run.task.gym is not None:
        raise ReferenceError("--reference: not yet available on Gymnasium tasks (point tasks only)")
    ref = None
    if reference is not None:            # a bad file ends before the work
        ref = load_demos(Path(reference), min_length=2)
        check_reference(ref, run.task.train.positions[0].shape[1], samples or run.cfg.eval_samples, str(reference))
    if run.task.gym is not None:
        from learner.eval.gym_eval import evaluate_gym
        result = evaluate_gym(run, trajectories=trajectories, samples=samples, seed=seed, figures_dir=figures_dir,
                              log=log)
    else:
        result = _evaluate_points(run, trajectories=trajectories, samples=samples, seed=seed, figures_dir=figures_dir,
                                  log=log)
    if ref is not None:
        held, gts, low, high = heldout_references(run, trajectories)
        result["reference"] = score_reference(ref, held, gts, low, high, samples=samples or run.cfg.eval_samples,
                                              threshold=run.cfg.eval_precision_mse, source=str(reference),
                                              own_starts=run.cfg.start_from_code)
    if figures_dir is not None:
        curve = quality_curve(run.run_dir)
        if curve:
            p = Path(figures_dir) / "fig_quality_curve.png"
            figures.plot_quality_curve(p, curve, f"{run.cfg.env}: in-training evaluations")
            result.setdefault("figures", []).append(_rel(p, run.run_dir))
    return result


def part_rng(seed: int, part: str) -> np.random.Generator:
    """The random stream of one part of an evaluation (``reconstructions``, ``prior``,
    ``precision``, ``codes``, ``gaits``, ``figures``): seeded by the evaluation seed and
    the part's name, so that a change to one part, or to the order of the parts, moves no number
    of another."""
    return np.random.default_rng([int(seed), 2024, zlib.crc32(part.encode())])


def quality_curve(run_dir: Path) -> list[dict]:
    """The in-training evaluations (``eval/*``) of a run's ``metrics.jsonl``, with their iteration."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            m = json.loads(line)
        except ValueError:
            continue            # a torn last line
        if isinstance(m, dict) and "eval/s_mse" in m:
            rows.append({"iteration": m.get("iteration"), **{k[5:]: v for k, v in m.items() if k.startswith("eval/")}})
    return rows


def heldout_references(run: LoadedRun, trajectories: int | None = None):
    """The held-out trajectories a point task's evaluation scores against: ``trajectories`` (or
    ``eval_trajectories``) of them, round robin over the modes where they are labelled, with
    their positions normalized by the training demonstrations' box. Returns
    ``(held, normalized positions, low, high)``; no random draws."""
    cfg, task = run.cfg, run.task
    n_gt = min(trajectories or cfg.eval_trajectories, task.heldout.num_trajectories)
    held = task.heldout
    if held.modes is not None:   # keep the modes balanced when taking a subset
        rank = np.empty(held.num_trajectories, dtype=np.int64)
        for m in np.unique(held.modes):
            where = np.flatnonzero(held.modes == m)
            rank[where] = np.arange(len(where))
        order = np.lexsort((held.modes, rank))   # round robin over modes
        held = held.subset(np.sort(order[:n_gt]))
    else:
        held = held.subset(np.arange(n_gt))
    low, high = scores.position_bounds(list(task.train.positions))
    return held, [scores.normalize(p, low, high) for p in held.positions], low, high


def quick_evaluation(run: LoadedRun, *, seed: int) -> dict:
    """The in-training evaluation (``eval_every``). On a point task: precision and mode shares as
    ``mmgail eval`` computes them (``eval_samples`` prior samples against ``eval_trajectories``
    held-out trajectories: one rollout per sample), and S-MSE / R-MSE on ``eval_quick`` held-out
    trajectories drawn at random for each ``seed`` (a few hard trajectories carry the mean, so a
    fixed first few would not do), each against ``eval_samples`` samples, so that the nearest of as
    many samples counts as in ``mmgail eval``; no figures, clusters or interpolation. On a
    Gymnasium task: ``mmgail eval`` with ``eval_quick`` trajectories and samples."""
    cfg = run.cfg
    if run.task.gym is not None:
        from learner.eval.gym_eval import evaluate_gym
        return evaluate_gym(run, trajectories=cfg.eval_quick, samples=cfg.eval_quick, seed=seed, figures_dir=None,
                            log=lambda m: None)
    return _evaluate_points(run, trajectories=None, samples=None, seed=seed, figures_dir=None, log=lambda m: None,
                            scored=cfg.eval_quick)


def _evaluate_points(run: LoadedRun, *, trajectories: int | None, samples: int | None, seed: int,
                     figures_dir: Path | None, log, scored: int | None = None) -> dict:
    """``scored``: the quick evaluation's number of held-out trajectories for S-MSE and R-MSE
    (None: all of them, with clusters and interpolation too, as ``mmgail eval``)."""
    cfg, task, nets, spec = run.cfg, run.task, run.nets, run.task.spec
    K = samples or cfg.eval_samples
    held, gts, low, high = heldout_references(run, trajectories)
    n_gt = len(gts)
    # quick: S-MSE and R-MSE on a random subset of the held-out trajectories (a new one at each
    # evaluation, so that a hard trajectory left out once is in the next time)
    ids_scored = (np.arange(n_gt) if scored is None else
                  np.sort(part_rng(seed, "scored").choice(n_gt, min(scored, n_gt), replace=False)))
    n_scored = len(ids_scored)
    starts = np.stack([p[0] for p in held.positions])
    arrays = build_expert_arrays(held, window=cfg.window, history=spec.history)
    latent = cfg.latent_dim
    det = cfg.eval_deterministic
    per_chunk = max(1, MAX_BATCH // K)
    # held-out trajectories of several lengths: each precision sample is rolled out on its own for
    # the longest and compared with each held-out trajectory over that one's length, not cut to the
    # length of the trajectory whose start it uses (a long mode's sample from a short one's start
    # would otherwise miss however good it is; docs/users_data_2026-12-18.md, cause 2)
    whole = scores.ragged(gts) and not cfg.start_from_code and task.motion is None

    name = run.checkpoint.name if run.checkpoint is not None else "current weights"
    log(f"evaluating {name} (iteration {run.iteration}) on {n_gt} held-out trajectories x {K} samples")
    # R-MSE (models with an encoder) ------------------------------------------------------------
    has_encoder = nets.spec.has_encoder
    r_mse = None
    if has_encoder:
        rng = part_rng(seed, "reconstructions")
        acc_r = scores.MinMseAccumulator([gts[i] for i in ids_scored])
        for c0 in range(0, n_scored, per_chunk):
            ids = ids_scored[c0:c0 + per_chunk]
            traj = np.repeat(ids, K)
            mu, logvar = posterior_codes(nets, arrays, traj, rng)
            z = reparameterize(mu, logvar, rng.standard_normal(mu.shape))
            steps = max(len(gts[i]) for i in ids) - 1
            pos = rollout_positions(nets, spec, z, starts[traj], steps, deterministic=det, rng=rng)
            pos = scores.normalize(pos, low, high)
            for j in range(len(ids)):
                acc_r.update(np.full(K, c0 + j), pos[j * K:(j + 1) * K])
        r_mse = acc_r.mean()
    # S-MSE and mode coverage -------------------------------------------------------------------
    rng = part_rng(seed, "prior")
    z_prior = rng.standard_normal((K, latent))
    acc_s = scores.MinMseAccumulator([gts[i] for i in ids_scored])
    cover_samples = []
    for c0 in range(0, n_scored, per_chunk):
        ids = ids_scored[c0:c0 + per_chunk]
        traj = np.repeat(ids, K)
        z = np.tile(z_prior, (len(ids), 1))
        steps = max(len(gts[i]) for i in ids) - 1
        pos = scores.normalize(rollout_positions(nets, spec, z, starts[traj], steps, deterministic=det, rng=rng),
                                low, high)
        for j, i in enumerate(ids):
            block = pos[j * K:(j + 1) * K]
            acc_s.update(np.full(K, c0 + j), block)
            if scored is None and i < K and not cfg.start_from_code and not whole:
                cover_samples.append(scores.align(block[i], len(gts[i])))
    s_mse = acc_s.mean()
    n_cover = min(K, n_gt)
    if scored is not None and not cfg.start_from_code and not whole:   # quick: the precision samples on their own
        rest = np.arange(n_cover)
        steps = max(len(gts[i]) for i in rest) - 1
        pos = scores.normalize(rollout_positions(nets, spec, z_prior[rest], starts[rest], steps, deterministic=det,
                                                 rng=rng), low, high)
        cover_samples = [scores.align(pos[i], len(gts[i])) for i in rest]
    if whole:
        rest = np.arange(n_cover)
        steps = max(len(g) for g in gts) - 1
        cover_samples = list(scores.normalize(rollout_positions(nets, spec, z_prior[rest], starts[rest], steps,
                                                                deterministic=det, rng=part_rng(seed, "precision")),
                                              low, high))
    if cfg.start_from_code:      # precision samples start where their code's demonstration starts
        steps = max(len(g) for g in gts) - 1
        pos = rollout_positions(nets, spec, z_prior[:n_cover], code_starts(run, z_prior[:n_cover]), steps,
                                deterministic=det, rng=part_rng(seed, "precision"))
        cover_samples = list(scores.normalize(pos, low, high))
    result: dict = {
        "checkpoint": _rel(run.checkpoint, run.run_dir) if run.checkpoint is not None else None,
        "iteration": run.iteration, "weights": run.weights, "env": cfg.env,
        "heldout_trajectories": n_gt, "samples": K, "deterministic_policy": det,
        "scored_trajectories": n_scored,
        "model": cfg.model,
        "r_mse": r_mse, "s_mse": s_mse, "r_mse_x1e3": None if r_mse is None else r_mse * 1e3,
        "s_mse_x1e3": s_mse * 1e3, "model_size_mb": model_size_mb(nets),
    }
    # latent codes of held-out windows (trajectories for cvae-bc) ------------------------------------
    per_traj = CODE_SOURCES[nets.spec.codes].per_trajectory if nets.spec.has_encoder else 8
    if scored is not None:      # quick: one window each (MMD and silhouette cost the square of the codes)
        per_traj = 1
    wtraj = np.repeat(np.arange(n_gt), per_traj)
    codes = posterior_codes(nets, arrays, wtraj, part_rng(seed, "codes"))
    means = None if codes is None else codes[0]
    wmodes = held.modes[wtraj] if held.modes is not None else None
    nearest, nearest_mse = scores.nearest_reference(cover_samples, gts)
    result["precision"] = float(np.mean(nearest_mse < cfg.eval_precision_mse))
    result["precision_mse"] = cfg.eval_precision_mse
    if scored is None:
        result["heldout_self_precision"] = heldout_self_precision(gts, cfg.eval_precision_mse)
        result["runaway"] = scores.runaway_report(cover_samples, gts, nearest, nearest_mse, cfg.eval_precision_mse,
                                                  z_prior[:len(cover_samples)])
    result["aggregate_posterior"] = (None if codes is None else
                                     aggregate_posterior(codes[0], codes[1], np.random.default_rng([seed, 2025])))
    if held.modes is not None:
        names = list(held.mode_names or [str(m) for m in range(int(held.modes.max()) + 1)])
        sample_modes = held.modes[nearest].astype(np.int64)
        cov = scores.mode_coverage(sample_modes, len(names))
        result["mode_coverage"] = {names[m]: cov[m] for m in range(len(names))}
        result["min_mode_share"] = min(cov)
        by_mode = scores.precision_by_mode(sample_modes, nearest_mse, cfg.eval_precision_mse, len(names))
        result["precision_by_mode"] = {names[m]: by_mode[m] for m in range(len(names))}
        result["silhouette"] = (scores.silhouette(means, wmodes)
                                if means is not None and len(np.unique(wmodes)) > 1 else None)
    else:
        names = None
        result["mode_coverage"] = None
        result["silhouette"] = None
        if scored is None:
            result["clusters"] = unlabeled_clusters(gts, nearest, nearest_mse, cfg.eval_precision_mse, seed)
    if task.motion is not None and held.modes is not None:
        result["precision_pose_mse"] = result["precision"]
        if "heldout_self_precision" in result:
            result["heldout_self_precision_pose_mse"] = result["heldout_self_precision"]
        result.update(motion_precision(run, held, cover_samples, low, high))
    if scored is not None:
        return result

    if task.motion is not None and means is not None and held.modes is not None and len(np.unique(held.modes)) == 2:
        result["interpolation"] = motion_interpolation(run, means, wmodes, starts, held.modes, part_rng(seed, "gaits"),
                                                       figures_dir=figures_dir)

    if figures_dir is not None:
        paths = _figures(run, held, gts, starts, arrays, means, wmodes, names, low, high, figures_dir,
                         part_rng(seed, "figures"))
        result["figures"] = [_rel(f, run.run_dir) for f in paths]
    clusters = result.get("clusters")
    if figures_dir is not None and clusters is not None and clusters["k"] > 1 and held.positions[0].shape[1] >= 2:
        p = Path(figures_dir) / "fig_clusters.png"
        figures.plot_paths(p, list(held.positions), np.asarray(clusters["heldout_cluster"]), [f"cluster {i}" for i in range(clusters["k"])], None,
                           f"{Path(cfg.env).stem}: held-out trajectories by cluster ({clusters['k']} found)")
        result.setdefault("figures", []).append(_rel(p, run.run_dir))
    if means is not None and names is not None and len(np.unique(wmodes)) >= 2:
        # its own random stream, after everything else: the numbers above do not move
        result.update(interpolation_report(run, means, wmodes, names, starts, held.modes, low, high,
                                           rng=np.random.default_rng([seed, 2026]), figures_dir=figures_dir))
    if "interpolation" in result and "figures" in result["interpolation"]:
        result["interpolation"]["figures"] = [_rel(f, run.run_dir) for f in result["interpolation"]["figures"]]
    return result


def motion_precision(run: LoadedRun, held, samples: list[np.ndarray], low, high) -> dict:
    """Motion's precision, by the gait judge (:func:`learner.eval.motion_out.judge_gaits`): each
    prior sample is decoded and judged against the held-out clips of its nearest gait; a pose MSE
    threshold does not fit 63-D poses (held-out clips are 20-26x circle's threshold from each
    other). ``demonstration_precision``, the training demonstrations judged the same way, is what
    a model that reproduced its data exactly would score. The MSE-based numbers stay under
    ``precision_pose_mse`` and ``heldout_self_precision_pose_mse``."""
    from learner.eval import motion_out as mo
    motion, names = run.task.motion, list(held.mode_names or ("walk", "run"))
    ref_clips = [motion.to_poses(p) for p in held.positions]
    ref_stats = np.array([mo.gait_stats(c, motion.fps) for c in ref_clips])
    ref = mo.gait_reference_from_stats(ref_stats, held.modes)
    raw = [scores.denormalize(s, low, high) for s in samples]
    lengths = [mo.episode_length(r) for r in raw]
    stats = np.array([mo.gait_stats(motion.to_poses(r[:n]), motion.fps) for r, n in zip(raw, lengths)])
    ended = np.array([n < len(r) for r, n in zip(raw, lengths)], dtype=bool)
    j = mo.judge_gaits(stats.reshape(-1, len(mo.GAIT_STATS)), ended, ref)
    self_j = mo.judge_gaits(ref_stats, np.zeros(len(ref_clips), dtype=bool), ref)
    demo_stats = np.array([mo.gait_stats(motion.to_poses(p), motion.fps) for p in run.task.train.positions])
    demo_j = mo.judge_gaits(demo_stats, np.zeros(len(demo_stats), dtype=bool), ref)
    out = {"precision": float(j["precise"].mean()) if len(raw) else None}
    share = scores.mode_coverage(j["labels"], len(names)) if len(raw) else [0.0] * len(names)
    per_gait = {}
    for k, name in enumerate(names):
        mine = stats[j["labels"] == k]
        per_gait[name] = {"demonstrations": dict(zip(mo.GAIT_STATS, _rounded(ref[k]["mean"]))) if k in ref else None,
                          "range": [_rounded(ref[k]["low"]), _rounded(ref[k]["high"])] if k in ref else None,
                          "samples": dict(zip(mo.GAIT_STATS, _rounded(np.nanmean(mine, axis=0)))) if len(mine) else None,
                          "precision": float(j["precise"][j["labels"] == k].mean()) if len(mine) else None}
    out.update({
        "precision_rule": (f"decoded, ran its full length, and cadence, hip swing, knee peak and elbow flexion each "
                           f"within the {mo.GAIT_PERCENTILES[0]:g}th-{mo.GAIT_PERCENTILES[1]:g}th percentiles of the "
                           f"nearest gait's held-out clips"),
        "gait_share": dict(zip(names, share)), "min_gait_share": min(share), "gait_statistics": per_gait,
        "ended_early": float(ended.mean()) if len(raw) else None,
        "outside_range": dict(zip(mo.GAIT_STATS, (j["outside"].mean(0).tolist() if len(raw) else [None] * 4))),
        "heldout_self_precision": float(self_j["precise"].mean()),
        "demonstration_precision": float(demo_j["precise"].mean()),
    })
    return out


def _rounded(v) -> list:
    return [None if not np.isfinite(x) else round(float(x), 4) for x in np.asarray(v, dtype=np.float64)]


def unlabeled_clusters(gts, nearest: np.ndarray, nearest_mse: np.ndarray, threshold: float, seed: int) -> dict:
    """For data without mode labels: group the held-out trajectories (:func:`scores.cluster_trajectories`:
    k-means on their normalized positions at 32 evenly spaced times, k = 2..8 by silhouette), give
    each prior sample the group of its nearest held-out trajectory, and report the share and the
    precision per group. The groups are this evaluation's guess at the modes, not labels."""
    c = scores.cluster_trajectories(gts, seed=seed)
    labels, k = c["labels"], c["k"]
    sample_clusters = labels[nearest]
    share = scores.mode_coverage(sample_clusters, k)
    prec = scores.precision_by_mode(sample_clusters, nearest_mse, threshold, k)
    return {"rule": "k-means of held-out trajectories (normalized positions at 32 times), k by silhouette",
            "k": k, "silhouette": c["silhouette"], "heldout_per_cluster": np.bincount(labels, minlength=k).tolist(),
            "heldout_cluster": labels.tolist(),
            "share": share, "min_share": min(share), "precision_by_cluster": prec}


def interpolation_report(run: LoadedRun, means: np.ndarray, wmodes: np.ndarray, names: list[str],
                         starts: np.ndarray, traj_modes: np.ndarray, low, high, *, rng: np.random.Generator,
                         figures_dir: Path | None = None) -> dict:
    """``interpolation_pairs`` (one record per pair of modes: codes, progress, the task's
    features, their smoothness) and ``interpolation_summary`` (the worst pair), see
    :mod:`learner.eval.interpolation`; one figure per pair. Rollouts start where mode a's first
    held-out trajectory starts; on motion they run twice the training horizon, which the cadence
    needs, and are decoded, and the feature that sums them up is the stride speed (an estimate from
    the cadence and the hip's swing: the root's translation is not modelled)."""
    from learner.data.task import task_module
    cfg, task, spec = run.cfg, run.task, run.task.spec
    mod = task_module(cfg.env)
    features = getattr(mod, "interpolation_features", None)
    primary = getattr(mod, "interpolation_primary", getattr(mod, "INTERPOLATION_PRIMARY", None))
    steps, rspec = spec.max_steps, spec
    if task.motion is not None:
        from learner.eval.motion_out import episode_length, gait_stats, stride_speed
        steps = 2 * spec.max_steps
        rspec = dataclasses.replace(spec, max_steps=steps)

        def gait(points):
            cad, swing, _, _ = gait_stats(task.motion.to_poses(points[:episode_length(points)]), task.motion.fps)
            return {"stride_speed": stride_speed(cad, swing), "cadence_hz": float(cad), "hip_swing_rad": float(swing)}
        features, primary = gait, "stride_speed"
    pairs_out, k = [], cfg.eval_interpolation_codes

    def make_rollout(start):
        return lambda z: rollout_positions(run.nets, rspec, z, np.repeat(start[None], len(z), axis=0), steps,
                                           deterministic=cfg.eval_deterministic, rng=rng)
    from learner.eval import interpolation as itp
    for a, b in itp.mode_pairs(names, np.unique(wmodes)):
        start = starts[np.flatnonzero(traj_modes == a)[0]]
        keep = (wmodes == a) | (wmodes == b)
        pairs_out += itp.interpolate_pairs(means[keep], wmodes[keep], names, k=k, rollout=make_rollout(start),
                                           normalize=lambda p: scores.normalize(p, low, high), features=features)
    paths = []
    for rec in pairs_out:
        pos = rec.pop("_positions")
        if figures_dir is not None:
            p = Path(figures_dir) / f"fig7_interpolation_{rec['from']}_{rec['to']}.png"
            prog = rec["progress_smoothness"]["largest_step_share"]
            figures.plot_interpolation(p, list(pos), rec["alpha"],
                                       f"{Path(cfg.env).stem}: {rec['from']} -> {rec['to']} (largest step "
                                       f"{'-' if prog is None else f'{prog:.2f}'} of the change)",
                                       z1=np.asarray(rec["z"][0]), z2=np.asarray(rec["z"][-1]))
            paths.append(_rel(p, run.run_dir))
            rec["figure"] = paths[-1]
    return {"interpolation_pairs": pairs_out, "interpolation_summary": itp.summary(pairs_out, primary)}


def aggregate_posterior(mu: np.ndarray, logvar: np.ndarray, rng: np.random.Generator) -> dict:
    """How far the codes of held-out windows, all together, are from the prior N(0, I): MMD^2
    between codes z ~ q(z | window) and as many prior samples (the estimator of the training
    term; about 0 when they match), the mean and covariance of the encoder means, and the mean
    posterior standard deviation per dimension."""
    z = reparameterize(mu, logvar, rng.standard_normal(mu.shape))
    prior = rng.standard_normal(mu.shape)
    return {"mmd2": float(mmd2(z, prior)), "codes": int(len(mu)),
            "mean": mu.mean(0).tolist(), "cov": np.atleast_2d(np.cov(mu, rowvar=False)).tolist(),
            "sigma": np.exp(0.5 * logvar).mean(0).tolist()}


def _rel(path, run_dir: Path) -> str:
    """A path as the JSON output names it: relative to the run directory when inside it (no
    machine-specific prefix in results that get shared or committed)."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path(run_dir).resolve()))
    except ValueError:
        return str(p)


def motion_interpolation(run: LoadedRun, means: np.ndarray, wmodes: np.ndarray, starts: np.ndarray,
                         traj_modes: np.ndarray, rng: np.random.Generator, *, points: int = 7,
                         figures_dir: Path | None = None) -> dict:
    """Walk -> run interpolation check: z_a = mean code of mode 0's held-out windows, z_b of mode
    1's; roll out from a start of mode 0 with (1 - alpha) z_a + alpha z_b for ``points`` alphas;
    decode; cadence (Hz) = dominant frequency of the decoded left-hip flexion. Reports whether
    the cadence changes monotonically with alpha."""
    from learner.eval.motion_out import cadence_hz, episode_length
    cfg, task = run.cfg, run.task
    za, zb = means[wmodes == 0].mean(0), means[wmodes == 1].mean(0)
    alpha = np.linspace(0.0, 1.0, points)
    z = (1.0 - alpha)[:, None] * za + alpha[:, None] * zb
    start = starts[np.flatnonzero(traj_modes == 0)[0]]
    steps = 2 * task.spec.max_steps       # longer than training episodes: finer frequency resolution
    long_spec = dataclasses.replace(task.spec, max_steps=steps)
    pos = rollout_positions(run.nets, long_spec, z, np.repeat(start[None], points, axis=0), steps,
                            deterministic=cfg.eval_deterministic, rng=rng)
    cad, lens = [], []
    for traj in pos:
        n = episode_length(traj)
        lens.append(n)
        cad.append(cadence_hz(task.motion.to_poses(traj[:n]), task.motion.fps))
    d = np.diff([c if c is not None else np.nan for c in cad])
    mono = bool(np.all(d > 0) or np.all(d < 0)) if not np.any(np.isnan(d)) else False
    out = {"alpha": alpha.tolist(), "z": z.tolist(), "cadence_hz": cad, "frames": lens,
           "monotonic": mono, "steps": steps}
    if figures_dir is not None:
        from learner.eval.motion_out import plot_manifold, plot_stick_strip
        names = task.heldout.mode_names or ("mode 0", "mode 1")
        clips = [task.motion.to_poses(traj[:n]) for traj, n in zip(pos, lens)]
        labels = [f"a={a:.2f}" + (f" ({names[0]})" if a == 0 else f" ({names[1]})" if a == 1 else "")
                  for a in alpha]
        env_name = Path(cfg.env).stem
        p8 = figures_dir / "fig8_motion_interpolation.png"
        plot_stick_strip(p8, clips, labels, title=f"{env_name}: decoded motion, z from {names[0]} to {names[1]} "
                         f"(cadence {cad[0]:.2f} -> {cad[-1]:.2f} Hz)")
        out["figures"] = [str(p8)]
        if task.motion.manifold is not None:
            step = max(1, task.train.num_trajectories // 60)
            p4 = figures_dir / "fig4c_manifold.png"
            plot_manifold(p4, [t[:n] for t, n in zip(pos, lens)], labels, task.train.positions[::step],
                          None if task.train.modes is None else task.train.modes[::step], task.train.mode_names,
                          f"{env_name}: expert trajectories and the interpolation on the manifold (PCA)")
            out["figures"].append(str(p4))
    return out


def _figures(run, held, gts, starts, arrays, means, wmodes, names, low, high, out: Path, rng) -> list[str]:
    cfg, nets, spec = run.cfg, run.nets, run.task.spec
    out.mkdir(parents=True, exist_ok=True)
    det = cfg.eval_deterministic
    env_name = Path(cfg.env).stem
    # Fig. 5: reconstructions (z = mean code of a window), a few per mode
    if held.modes is not None:
        pick = np.concatenate([np.flatnonzero(held.modes == m)[:3] for m in np.unique(held.modes)])
    else:
        pick = np.arange(min(9, len(gts)))
    codes = posterior_codes(nets, arrays, pick, rng)
    # without an encoder (bc, gail) there is nothing to reconstruct from: a fixed set of prior codes
    mu = codes[0] if codes is not None else np.random.default_rng(12345).standard_normal((len(pick), cfg.latent_dim))
    steps = max(len(held.positions[i]) for i in pick) - 1
    rec = rollout_positions(nets, spec, mu, starts[pick], steps, deterministic=det, rng=rng)
    paths = []
    p = out / "fig5_reconstruction.png"
    figures.plot_reconstructions(p, [held.positions[i] for i in pick],
                                 [scores.align(r, len(held.positions[i])) for r, i in zip(rec, pick)],
                                 held.modes[pick] if held.modes is not None else None, names,
                                 f"{env_name}: reconstructions (iteration {run.iteration})")
    paths.append(str(p))
    # Fig. 6: latent space
    if means is not None:
        p = out / "fig6_latent.png"
        figures.plot_latent(p, means, wmodes, names, f"{env_name}: encoder means of held-out data")
        paths.append(str(p))
    # Fig. 7: interpolation between two codes
    if means is None:
        z1, z2 = -np.ones(cfg.latent_dim), np.ones(cfg.latent_dim)
    elif held.modes is not None and len(np.unique(wmodes)) >= 2:
        ms = np.unique(wmodes)
        z1, z2 = means[wmodes == ms[0]].mean(0), means[wmodes == ms[1]].mean(0)
    else:
        d = ((means[:, None] - means[None]) ** 2).sum(-1)
        i, j = np.unravel_index(np.argmax(d), d.shape)
        z1, z2 = means[i], means[j]
    alphas = np.linspace(0, 1, 7)
    zs = np.stack([(1 - a) * z1 + a * z2 for a in alphas])
    start = np.repeat(np.asarray(spec.start_center, dtype=np.float64)[None] if spec.start_points is None
                      else spec.start_points[:1], len(alphas), axis=0)
    inter = rollout_positions(nets, spec, zs, start, spec.max_steps, deterministic=det, rng=rng)
    p = out / "fig7_interpolation.png"
    figures.plot_interpolation(p, list(inter), list(alphas), f"{env_name}: latent interpolation", z1=z1, z2=z2)
    paths.append(str(p))
    return paths


def draw_codes(run: LoadedRun, n: int, *, from_demos: bool, rng: np.random.Generator) -> np.ndarray:
    """``n`` codes for generation: z ~ N(0, I), or (``from_demos``) z ~ the aggregate posterior
    of the training demonstrations, i.e. q(z | data) of a random training trajectory (a random
    window of it for window encoders), sampled: the distribution the policy was trained on."""
    if not from_demos:
        return rng.standard_normal((n, run.cfg.latent_dim))
    if not run.nets.spec.has_encoder:
        raise ValueError(f"--from-demos: model {run.cfg.model!r} has no encoder, so its codes come from the prior "
                         "only")
    arrays = build_expert_arrays(run.task.train, window=run.cfg.window, history=run.task.spec.history)
    mu, logvar = posterior_codes(run.nets, arrays, rng.integers(0, arrays.num_trajectories, size=n), rng)
    return reparameterize(mu.astype(np.float64), logvar.astype(np.float64), rng.standard_normal(mu.shape))


def code_starts(run: LoadedRun, z: np.ndarray) -> np.ndarray:
    """``start_from_code``: for each code, the first point of the training demonstration whose
    address code (:func:`demonstration_codes`) is nearest, as the actors start prior-coded episodes."""
    arrays = build_expert_arrays(run.task.train, window=run.cfg.window, history=run.task.spec.history)
    codes = demonstration_codes(lambda i: encode_windows(run.nets, arrays, i)[0], arrays)
    nearest = nearest_demonstration(z, codes)
    return np.stack([np.asarray(run.task.train.positions[i][0], dtype=np.float64) for i in nearest])


def start_point(run: LoadedRun, *, point=None, demo: int | None = None) -> np.ndarray:
    """Where generated trajectories start: ``point`` (checked against the task's valid region),
    the first position of training demonstration ``demo``, or by default the task's first
    start point (its start centre when it has none); None where each code starts at its own
    demonstration's start (``start_from_code``)."""
    spec = run.task.spec
    if point is not None and demo is not None:
        raise ValueError("give --start or --start-demo, not both")
    if run.task.gym is not None:
        if point is not None or demo is not None:
            raise ValueError(f"--start / --start-demo: on {run.cfg.env} an episode starts where the environment "
                             "resets it (from the seed)")
        return None
    if demo is not None:
        n = run.task.train.num_trajectories
        if not 0 <= demo < n:
            raise ValueError(f"--start-demo {demo}: the training set has demonstrations 0..{n - 1}")
        return np.asarray(run.task.train.positions[demo][0], dtype=np.float64)
    if point is not None:
        p = np.asarray(point, dtype=np.float64).reshape(-1)
        low, high = np.asarray(spec.low, dtype=np.float64), np.asarray(spec.high, dtype=np.float64)
        if p.shape != low.shape:
            raise ValueError(f"--start has {p.size} values; positions of this task have {low.size}")
        if not (np.all(p > low) and np.all(p < high)):
            raise ValueError(f"--start {p.tolist()}: must lie strictly inside the task's valid region "
                             f"{low.tolist()} .. {high.tolist()}")
        return p
    if run.cfg.start_from_code:
        return None                       # each code's own start (code_starts)
    return (np.asarray(spec.start_center, dtype=np.float64) if spec.start_points is None
            else np.asarray(spec.start_points[0], dtype=np.float64))


def generate(run: LoadedRun, z: np.ndarray, *, steps: int | None, out_npz: Path, out_png: Path,
             seed: int = 0, start: np.ndarray | None = None) -> dict:
    """Roll out the policy mean (``eval_deterministic``) with each code from ``start`` (default:
    :func:`start_point`); writes positions and codes (.npz) and a plot (.png)."""
    if run.task.gym is not None:
        from learner.eval.gym_eval import generate_gym
        return generate_gym(run, z, steps=steps, out_npz=out_npz, out_png=out_png, seed=seed)
    spec = run.task.spec
    steps = steps or spec.max_steps
    # the training horizon only bounds training episodes; generation may run longer (the
    # environment's valid region still ends an episode)
    spec = dataclasses.replace(spec, max_steps=max(spec.max_steps, steps))
    z = np.atleast_2d(np.asarray(z, dtype=np.float64))
    if z.shape[1] != run.cfg.latent_dim:
        raise ValueError(f"--z has {z.shape[1]} values; this run's latent dimension is {run.cfg.latent_dim}")
    start = start_point(run) if start is None else np.asarray(start, dtype=np.float64)
    starts = code_starts(run, z) if start is None else np.repeat(start[None], len(z), axis=0)
    rng = np.random.default_rng(seed)
    pos = rollout_positions(run.nets, spec, z, starts, steps, deterministic=run.cfg.eval_deterministic, rng=rng)
    atomic_write(out_npz, lambda fh: np.savez(fh, positions=pos, z=z))
    figures.plot_generated(out_png, list(pos), [f"z={np.array2string(zz, precision=2)}" for zz in z],
                           f"{Path(run.cfg.env).stem}: generated trajectories")
    info = {"npz": str(out_npz), "png": str(out_png), "steps": steps,
            "start": starts.tolist() if start is None else start.tolist(), "z": z.tolist()}
    if run.task.motion is not None:
        from learner.eval.motion_out import write_motion_outputs
        info["motion"] = write_motion_outputs(run.task, pos, z, out_npz.with_suffix(""),
                                              title=f"{Path(run.cfg.env).stem}: decoded motion")
    return info
