"""Resolving ``cfg.env`` into a :class:`Task`: the environment spec the actors step, the training
expert set and the held-out set. Which module builds it is the task registry's word
(``common/tasks.py``); the modules are ``learner/data/tasks/<name>.py``."""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Callable

import numpy as np

from common.config import ConfigError, TrainConfig
from common.demos import ExpertSet
from common.tasks import task_entry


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
    spec: object         # common.envs.KinematicSpec or common.gym_env.GymSpec: what the actors step
    train: ExpertSet
    heldout: ExpertSet   # never used by training
    motion: MotionInfo | None = None
    gym: object | None = None   # learner.data.tasks.gym.GymTaskInfo of a Gymnasium task


def heldout_split(n: int, cfg: TrainConfig, source: str, what: str = "episodes") -> tuple[np.ndarray, np.ndarray]:
    """(training, held-out) indices of ``n`` demonstrations: ``heldout_fraction`` of them (at
    least one when > 0) drawn by the run seed, both sorted; with none held out, the held-out set
    is the training set."""
    n_held = int(round(cfg.heldout_fraction * n))
    if cfg.heldout_fraction > 0:
        n_held = max(1, n_held)
    if n - n_held < 2:
        raise ConfigError(f"{source}: {n} {what} leave fewer than 2 for training after holding out "
                          f"{n_held} (heldout_fraction={cfg.heldout_fraction})")
    perm = np.random.default_rng([cfg.seed, 99]).permutation(n)
    train = np.sort(perm[n_held:])
    return train, (np.sort(perm[:n_held]) if n_held else train)


def task_module(env: str) -> ModuleType:
    """The module that implements the task ``env`` selects (ConfigError if none does)."""
    try:
        entry = task_entry(env)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return importlib.import_module(f"learner.data.tasks.{entry.module}")


def load_task(cfg: TrainConfig, run_dir: str | Path | None = None, *, log: Callable[[str], None] = print,
              must_have_manifold: bool = False) -> Task:
    """Build the task of ``cfg.env``. A task that trains something of its own before the run (the
    motion manifold) keeps it in ``run_dir``, loads it from there when present, and with
    ``must_have_manifold`` refuses to train it anew."""
    task = task_module(cfg.env).load(cfg, run_dir, log=log, must_have_manifold=must_have_manifold)
    if cfg.start_from_code:
        points = getattr(task.spec, "start_points", None)
        if points is None or len(points) != task.train.num_trajectories:
            raise ConfigError(f"start_from_code: {cfg.env}'s episodes do not start at its demonstrations' first "
                              "points (only a user's .npz does); set start_from_code=false")
    return task


def run_name(cfg: TrainConfig) -> str:
    """What a default run directory is named after: the task module's ``run_name(cfg)``, else
    the file name stem of ``env``."""
    mod = task_module(cfg.env)
    return mod.run_name(cfg) if hasattr(mod, "run_name") else Path(cfg.env).stem


def scripted_task(name: str) -> ModuleType:
    """The module of a task with scripted experts (``MODE_NAMES``, ``expert_actions``, ``spec``)."""
    mod = task_module(name)
    if not hasattr(mod, "expert_actions"):
        raise ValueError(f"task {name!r} has no scripted experts")
    return mod


def spec_by_name(name: str):
    """The environment spec of a task with scripted experts."""
    return scripted_task(name).spec()


def generate_experts(name: str, per_mode: int = 1024, seed: int = 0) -> ExpertSet:
    """Every scripted expert of task ``name``, ``per_mode`` episodes each (see
    :func:`learner.data.tasks.scripted.generate_experts`)."""
    from learner.data.tasks import scripted
    return scripted.generate_experts(scripted_task(name), per_mode, seed)
