"""Task ``.npz``: a user's own point trajectories (``--env PATH.npz``, format in ``common/demos.py``).
The environment is derived from the data: displacement actions in the data's box widened by a
margin, each episode starting where a random training demonstration starts. A share of the
trajectories (``heldout_fraction``) is held out for evaluation."""

from __future__ import annotations

from pathlib import Path

from common.config import TrainConfig
from common.demos import load_demos
from common.envs import custom_spec_from_demos
from learner.data.task import Task, heldout_split


def load(cfg: TrainConfig, run_dir=None, *, log=print, must_have_manifold: bool = False) -> Task:
    path = Path(cfg.env)
    demos = load_demos(path, min_length=cfg.window + 1)
    train_idx, held_idx = heldout_split(demos.num_trajectories, cfg, str(path), "trajectories")
    train = demos.subset(train_idx)
    heldout = demos.subset(held_idx)
    spec = custom_spec_from_demos(train, horizon=cfg.max_steps or None)
    return Task(spec=spec, train=train, heldout=heldout)
