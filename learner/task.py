"""Resolving ``cfg.env`` into an environment spec, a training expert set and a held-out set."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.config import ConfigError, TrainConfig
from common.demos import ExpertSet, generate_experts, load_demos
from common.envs import KinematicSpec, custom_spec_from_demos, spec_by_name

BUILTIN_TASKS = ("circle", "traffic")


@dataclass(frozen=True)
class Task:
    spec: KinematicSpec
    train: ExpertSet
    heldout: ExpertSet   # never used by training


def load_task(cfg: TrainConfig) -> Task:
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
        raise ConfigError(f"env={cfg.env!r}: expected one of {', '.join(BUILTIN_TASKS)} or a path to a .npz file")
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
