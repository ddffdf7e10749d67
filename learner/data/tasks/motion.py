"""Task ``motion``: walk and run, imitated on a learned pose manifold (or on the poses themselves
with ``motion_manifold = false``). The pose data is procedural by default, or a user's AMASS/BVH
files; the manifold is trained once per run and saved with it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from common.config import ConfigError, TrainConfig
from common.demos import ExpertSet
from common.envs import custom_spec_from_demos
from learner.data.task import MotionInfo, Task


HAS_MANIFOLD = True


def run_name(cfg: TrainConfig) -> str:
    return "motion" + ("" if cfg.motion_manifold else "-no-manifold")


def load(cfg: TrainConfig, run_dir=None, *, log=print, must_have_manifold: bool = False) -> Task:
    return _load_motion(cfg, None if run_dir is None else Path(run_dir), log, must_have_manifold)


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
