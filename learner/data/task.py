"""Resolving ``cfg.env`` into an environment spec, a training expert set and a held-out set."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from common.config import ConfigError, TrainConfig
from common.demos import ExpertSet, generate_experts, load_demos
from common.envs import KinematicSpec, custom_spec_from_demos, spec_by_name

BUILTIN_TASKS = ("circle", "traffic")
MOTION_TASK = "motion"


@dataclass(frozen=True)
class MotionInfo:
    """What the motion task adds: how trajectory points become poses again."""
    manifold: object | None          # learner.data.manifold.MotionVAE, or None without the manifold
    fps: float
    manifold_stats: dict = field(default_factory=dict)

    def to_poses(self, points: np.ndarray) -> np.ndarray:
        """(T, d) trajectory points (manifold points, or poses without the manifold) -> (T, 63) poses."""
        if self.manifold is None:
            return np.asarray(points, dtype=np.float64)
        from learner.data.manifold import decode_points
        return decode_points(self.manifold, points)


@dataclass(frozen=True)
class Task:
    spec: KinematicSpec
    train: ExpertSet
    heldout: ExpertSet   # never used by training
    motion: MotionInfo | None = None


def load_task(cfg: TrainConfig, run_dir: str | Path | None = None, *, log: Callable[[str], None] = print,
              must_have_manifold: bool = False) -> Task:
    """Build the task of ``cfg.env``. For ``motion`` the pose manifold is loaded from
    ``run_dir/manifold.pt`` when there (and checked to belong to this data and these settings),
    otherwise trained and saved there (``must_have_manifold`` makes a missing file an error)."""
    if cfg.env == MOTION_TASK:
        return _load_motion(cfg, None if run_dir is None else Path(run_dir), log, must_have_manifold)
    if cfg.env in BUILTIN_TASKS:
        spec = spec_by_name(cfg.env)
        train = generate_experts(cfg.env, cfg.demos_per_mode, cfg.demo_seed)
        if cfg.heldout_seed == cfg.demo_seed:
            raise ConfigError("heldout_seed must differ from demo_seed (the held-out set would equal training data)")
        n_modes = len(train.mode_names or ()) or 1
        per_mode = max(1, math.ceil(cfg.eval_trajectories / n_modes))
        heldout = generate_experts(cfg.env, per_mode, cfg.heldout_seed)
        return Task(spec=spec, train=train, heldout=heldout)
    path = Path(cfg.env)
    if path.suffix != ".npz":
        raise ConfigError(f"env={cfg.env!r}: expected one of {', '.join(BUILTIN_TASKS + (MOTION_TASK,))} "
                          "or a path to a .npz file")
    demos = load_demos(path, min_length=cfg.window + 1)
    n = demos.num_trajectories
    n_held = int(round(cfg.heldout_fraction * n))
    if cfg.heldout_fraction > 0:
        n_held = max(1, n_held)
    if n - n_held < 2:
        raise ConfigError(f"{path}: {n} trajectories leave fewer than 2 for training after holding out "
                          f"{n_held} (heldout_fraction={cfg.heldout_fraction})")
    perm = np.random.default_rng([cfg.seed, 99]).permutation(n)
    held_idx, train_idx = np.sort(perm[:n_held]), np.sort(perm[n_held:])
    train = demos.subset(train_idx)
    heldout = demos.subset(held_idx) if n_held else demos.subset(train_idx)
    spec = custom_spec_from_demos(train, horizon=cfg.max_steps or None)
    return Task(spec=spec, train=train, heldout=heldout)


def _load_motion(cfg: TrainConfig, run_dir: Path | None, log, must_have_manifold: bool) -> Task:
    from common.motion_data import MotionClips, generate_gaits, load_motion_source
    from learner.data import manifold as mf

    clips = load_motion_source(cfg.motion_source, fps=cfg.motion_fps, per_mode=cfg.motion_clips_per_mode,
                               frames=cfg.motion_clip_frames, seed=cfg.demo_seed)
    if cfg.motion_source == "procedural":
        if cfg.heldout_seed == cfg.demo_seed:
            raise ConfigError("heldout_seed must differ from demo_seed (the held-out set would equal training data)")
        per_mode = max(1, math.ceil(cfg.eval_trajectories / 2))
        held = generate_gaits(per_mode, frames=cfg.motion_clip_frames, fps=cfg.motion_fps, seed=cfg.heldout_seed)
        train = clips
    else:
        n = len(clips.clips)
        n_held = max(1, int(round(cfg.heldout_fraction * n))) if cfg.heldout_fraction > 0 else 0
        if n - n_held < 2:
            raise ConfigError(f"{cfg.motion_source}: {n} clips leave fewer than 2 for training after holding out "
                              f"{n_held} (heldout_fraction={cfg.heldout_fraction})")
        perm = np.random.default_rng([cfg.seed, 99]).permutation(n)
        pick = lambda idx: MotionClips(tuple(clips.clips[i] for i in np.sort(idx)), None, None,  # noqa: E731
                                       clips.fps, clips.source)
        train = pick(perm[n_held:])
        held = pick(perm[:n_held]) if n_held else train

    stats: dict = {}
    model = None
    if cfg.motion_manifold:
        frames = train.all_frames()
        settings = mf.ManifoldSettings(latent=cfg.manifold_dim, hidden=cfg.manifold_hidden, epochs=cfg.manifold_epochs,
                                       batch=cfg.manifold_batch, lr=cfg.manifold_lr, kl_weight=cfg.manifold_kl,
                                       seed=cfg.seed)
        key = settings.key(mf.frames_digest(frames))
        path = run_dir / mf.MANIFOLD_FILE if run_dir is not None else None
        if path is not None and path.exists():
            model = mf.load_manifold(path, key)
            log(f"motion manifold loaded from {path}")
        elif must_have_manifold:
            raise mf.ManifoldError(f"{path}: the run has no motion manifold file")
        else:
            log(f"training the motion manifold ({cfg.manifold_dim}-dim pose VAE) on {len(frames)} frames, "
                f"{cfg.manifold_epochs} epochs")
            model, info = mf.train_manifold(frames, settings, log=log)
            info["heldout_reconstruction"] = mf.reconstruction_error(model, held.all_frames())
            info["train_reconstruction"] = mf.reconstruction_error(model, frames[:: max(1, len(frames) // 20000)])
            stats = info
            if path is not None:
                mf.save_manifold(path, model, key, info)
                log(f"motion manifold saved to {path} (held-out RMS joint-angle error "
                    f"{info['heldout_reconstruction']['rms_rad']:.4f} rad)")

    def expert_set(mc: MotionClips, name: str) -> ExpertSet:
        positions, modes = [], []
        for i, clip in enumerate(mc.clips):
            pts = mf.encode_means(model, clip) if model is not None else np.asarray(clip)
            for seg in mf.segments(pts, cfg.motion_segment):
                if len(seg) < cfg.window + 1:
                    continue
                positions.append(seg)
                if mc.modes is not None:
                    modes.append(int(mc.modes[i]))
        if not positions:
            raise ConfigError(f"{mc.source}: no segment has the {cfg.window + 1} frames a window needs")
        return ExpertSet(tuple(positions), None, np.array(modes) if mc.modes is not None else None,
                         mc.mode_names, "custom", f"{name}:{mc.source}")

    train_set = expert_set(train, "motion-train")
    held_set = expert_set(held, "motion-heldout")
    spec = custom_spec_from_demos(train_set, margin=cfg.motion_margin, horizon=cfg.max_steps or None)
    return Task(spec=spec, train=train_set, heldout=held_set,
                motion=MotionInfo(manifold=model, fps=cfg.motion_fps, manifold_stats=stats))
