"""Training loop of the behaviour-cloning baselines (``model = bc`` or ``cvae-bc``): no actors,
no rollouts; :meth:`learner.update.Learner.bc_step` on expert data, with the same run
directory, metrics log, checkpoints, resume and evaluation as every other model."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from common.config import TrainConfig
from learner.runtime.inline import StopFlag
from learner.runtime.session import TrainingSession


def train_bc(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False,
             log: Callable[[str], None] = print) -> dict:
    if cfg.model not in ("bc", "cvae-bc"):
        raise ValueError(f"train_bc trains model 'bc' or 'cvae-bc', not {cfg.model!r}")
    s = TrainingSession.open(cfg, run_dir, resume=resume, runtime=f"{cfg.model} (no actors)", log=log)
    total = s.total_iterations
    every = max(cfg.checkpoint_every, total // 20)    # ~20 checkpoints over a run
    metrics: dict = {}
    done = s.start_iteration
    try:
        with StopFlag() as stop:
            for it in range(s.start_iteration + 1, total + 1):
                t0 = time.perf_counter()
                metrics = s.learner.bc_step()
                s.record(it, metrics, 0, time.perf_counter() - t0)
                done = it
                if it % every == 0:
                    s.checkpoint(it)
                if stop.set:
                    log(f"stop requested: checkpointing at step {it}")
                    break
    except KeyboardInterrupt:
        log(f"interrupted: checkpointing at step {done}")
    finally:
        s.finish(done)
    log(f"done: {done} {cfg.model} steps; checkpoints in {s.run_dir / 'checkpoints'}")
    return metrics
