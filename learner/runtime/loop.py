"""The one run loop every runtime uses: iterations, stop signals, the metrics log, checkpoints
and the final checkpoint.

A runtime supplies a :class:`Runner`: its ``step`` produces one iteration's metrics (inline:
roll out in-process and update; Ray: gather rollouts from the actors and update; offline: one
behaviour-cloning step), and optional hooks see each recorded iteration and each checkpoint.
The loop owns everything else, so stopping, resuming and checkpointing behave the same in all
of them (Sample Factory's serial runner is the model).
"""

from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass
from typing import Protocol

from learner.runtime.session import TrainingSession


class StopFlag:
    """Set by SIGTERM/SIGINT; the loop finishes its iteration, checkpoints and exits. A second
    signal (either kind) raises KeyboardInterrupt at once, even in the middle of a long iteration:
    the loop then checkpoints the last FINISHED iteration and exits."""

    def __init__(self) -> None:
        self.set = False
        self._old = {}

    def __enter__(self) -> "StopFlag":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.set:                               # a second SIGINT or SIGTERM: stop now
            raise KeyboardInterrupt
        self.set = True

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


@dataclass
class StepResult:
    metrics: dict
    env_steps: int


class Runner(Protocol):
    unit: str               # what one iteration is called in messages ("iteration", "step")
    checkpoint_every: int

    def step(self, it: int, stop: StopFlag) -> StepResult | None:
        """One iteration; None when a stop request came before it had its data (nothing applied)."""

    def recorded(self, it: int, metrics: dict) -> None:
        """After the iteration's metrics are logged (and its checkpoint, if any, written)."""

    def checkpointed(self, it: int) -> None:
        """After a periodic checkpoint was written."""


def run_loop(s: TrainingSession, runner: Runner) -> tuple[dict, int]:
    """Run iterations ``s.start_iteration + 1 .. s.total_iterations``; checkpoint every
    ``runner.checkpoint_every`` and once at the end (also after SIGINT/SIGTERM). Returns the last
    metrics and the last finished iteration."""
    metrics: dict = {}
    done = s.start_iteration
    try:
        with StopFlag() as stop:
            for it in range(s.start_iteration + 1, s.total_iterations + 1):
                t0 = time.perf_counter()
                out = runner.step(it, stop)
                if out is None:
                    break
                metrics = s.record(it, out.metrics, out.env_steps, time.perf_counter() - t0)
                done = it
                if it % runner.checkpoint_every == 0:
                    s.checkpoint(it)
                    runner.checkpointed(it)
                runner.recorded(it, metrics)
                if s.quality_reached(it, metrics):
                    break
                if stop.set:
                    s.log(f"stop requested: checkpointing at {runner.unit} {it}")
                    break
    except KeyboardInterrupt:
        s.log(f"interrupted: checkpointing at {runner.unit} {done}")
    finally:
        s.finish(done)
    return metrics, done


class RunnerHooks:
    """No-op hooks for runners that need none."""

    def recorded(self, it: int, metrics: dict) -> None:
        pass

    def checkpointed(self, it: int) -> None:
        pass
