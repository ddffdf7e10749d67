"""The offline runtime of the behaviour-cloning models (trainer ``bc``): no actors, no rollouts;
:meth:`learner.algo.bc.BCTrainer.step` on expert data, through the same run loop, run
directory, metrics log, checkpoints, resume and evaluation as every other model."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from common.config import TrainConfig
from common.models import model_spec
from learner.runtime.loop import RunnerHooks, StepResult, run_loop
from learner.runtime.session import TrainingSession


class OfflineRunner(RunnerHooks):
    unit = "step"

    def __init__(self, s: TrainingSession) -> None:
        self.trainer = s.trainer
        # gradient steps are many and cheap: about 20 checkpoints over a run
        self.checkpoint_every = max(s.cfg.checkpoint_every, s.total_iterations // 20)

    def step(self, it: int, stop) -> StepResult:
        return StepResult(self.trainer.step(), 0)


def train_offline(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False,
                  log: Callable[[str], None] = print) -> dict:
    spec = model_spec(cfg.model)
    if spec.trainer != "bc":
        raise ValueError(f"train_offline trains behaviour-cloning models, not {cfg.model!r} ({spec.trainer})")
    s = TrainingSession.open(cfg, run_dir, resume=resume, runtime=f"{cfg.model} (no actors)", log=log)
    metrics, done = run_loop(s, OfflineRunner(s))
    log(f"done: {done} {cfg.model} steps; checkpoints in {s.run_dir / 'checkpoints'}")
    return metrics
