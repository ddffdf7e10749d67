"""The in-process runtime (``mmgail train --runtime inline``): workers and learner in one process.

This is the debugging mode and what most tests use. It wires the same components as the Ray
runtime: :class:`actors.worker.RolloutWorker` for rollouts and :class:`learner.update.Learner`
for updates, with checkpoints and a JSON-lines metrics log in the run directory.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from typing import Callable

from actors.worker import RolloutWorker
from common.config import TrainConfig
from learner.runtime.session import RunDirError, TrainingSession, progress_line  # noqa: F401  (re-exported)


class StopFlag:
    """Set by SIGTERM/SIGINT; the loop finishes its iteration, checkpoints and exits."""

    def __init__(self) -> None:
        self.set = False
        self._old = {}

    def __enter__(self) -> "StopFlag":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.set and signum == signal.SIGINT:   # a second Ctrl-C: stop now
            raise KeyboardInterrupt
        self.set = True

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def train_inline(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False,
                 log: Callable[[str], None] = print) -> dict:
    """Train until ``cfg.iterations``; returns the last metrics dict."""
    s = TrainingSession.open(cfg, run_dir, resume=resume, runtime="inline", log=log)
    learner = s.learner
    # all actors' environments are stepped in one batch; the batch is split back per actor
    worker = RolloutWorker(spec=s.task.spec, expert=s.expert, num_envs=cfg.actors * cfg.envs_per_actor,
                           latent_dim=cfg.latent_dim, actor_index=0, seed=cfg.seed)
    metrics: dict = {}
    it = done = s.start_iteration
    try:
        with StopFlag() as stop:
            for it in range(s.start_iteration + 1, cfg.iterations + 1):
                t0 = time.perf_counter()
                worker.set_weights(learner.actor_weights(), learner.version)
                rollouts = worker.rollout_split(cfg.horizon, cfg.actors)
                t_roll = time.perf_counter() - t0
                metrics = learner.update(rollouts)
                metrics["time/rollout_s"] = t_roll
                s.record(it, metrics, sum(r.num_steps for r in rollouts), time.perf_counter() - t0)
                done = it
                if it % cfg.checkpoint_every == 0:
                    s.checkpoint(it)
                if stop.set:
                    log(f"stop requested: checkpointing at iteration {it}")
                    break
    except KeyboardInterrupt:
        log(f"interrupted: checkpointing at iteration {done}")
    finally:
        s.finish(done)
    log(f"done: {done} iterations, {s.env_steps:,} env steps; checkpoints in {s.run_dir / 'checkpoints'}")
    return metrics
