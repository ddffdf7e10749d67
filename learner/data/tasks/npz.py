"""Task ``.npz``: a user's own point trajectories (``--env PATH.npz``, format in ``common/demos.py``).
The environment is derived from the data: displacement actions in the data's box widened by a
margin, each episode starting where a random training demonstration starts. A share of the
trajectories (``heldout_fraction``) is held out for evaluation."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.config import ConfigError, TrainConfig
from common.demos import load_demos
from common.envs import custom_spec_from_demos
from learner.data.task import Task


def load(cfg: TrainConfig, run_dir=None, *, log=print, must_have_manifold: bool = False) -> Task:
    path = Path(cfg.env)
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
