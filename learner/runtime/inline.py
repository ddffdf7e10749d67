"""The in-process runtime (``mmgail train --runtime inline``): workers and learner in one process.

This is the debugging mode and what most tests use. It wires the same components as the Ray
runtime: :class:`actors.worker.RolloutWorker` for rollouts and
:class:`learner.algo.adversarial_trainer.AdversarialTrainer` for updates, through the same run loop.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from actors.worker import EpisodeRules, RolloutWorker
from common.config import TrainConfig
from learner.runtime.loop import RunnerHooks, StepResult, run_loop
from learner.runtime.session import TrainingSession


class InlineRunner(RunnerHooks):
    """All actors' environments stepped in one batch by one worker; the batch is split back per
    actor, so the learner sees what ``actors`` separate workers would send."""

    unit = "iteration"

    def __init__(self, s: TrainingSession) -> None:
        cfg = s.cfg
        self.cfg, self.state, self.trainer = cfg, s.state, s.trainer
        self.checkpoint_every = cfg.checkpoint_every
        self.worker = RolloutWorker(spec=s.task.spec, expert=s.expert, num_envs=cfg.actors * cfg.envs_per_actor,
                                    latent_dim=cfg.latent_dim, actor_index=0, seed=cfg.seed,
                                    rules=EpisodeRules.from_config(cfg))

    def step(self, it: int, stop) -> StepResult:
        t0 = time.perf_counter()
        self.worker.set_weights(self.state.actor_weights(), self.state.version)
        rollouts = self.worker.rollout_split(self.cfg.horizon, self.cfg.actors)
        t_roll = time.perf_counter() - t0
        metrics = self.trainer.update(rollouts)
        metrics["time/rollout_s"] = t_roll
        return StepResult(metrics, sum(r.num_steps for r in rollouts))


def train_inline(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False,
                 log: Callable[[str], None] = print) -> dict:
    """Train until ``cfg.iterations``; returns the last metrics dict."""
    s = TrainingSession.open(cfg, run_dir, resume=resume, runtime="inline", log=log)
    metrics, done = run_loop(s, InlineRunner(s))
    log(f"done: {done} iterations, {s.env_steps:,} env steps; checkpoints in {s.run_dir / 'checkpoints'}")
    return metrics
