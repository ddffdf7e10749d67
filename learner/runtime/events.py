"""Every metric of every iteration as TensorBoard scalars, in ``RUN_DIR/tensorboard/``, so that
``tensorboard --logdir runs/`` shows the training curves of every run. Written beside
``metrics.jsonl`` (which stays the record) when the ``tensorboard`` package is installed
(``pip install 'mmgail[tensorboard]'``; the ``dev`` extra has it)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable


class EventLog:
    """``write(iteration, metrics)`` adds each finite number of ``metrics`` as a scalar at that
    step; a resumed run first drops the events after the iteration it resumes from."""

    def __init__(self, run_dir: Path, *, start_iteration: int, enabled: bool, log: Callable[[str], None]) -> None:
        self._w = None
        if not enabled:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            log("TensorBoard events off: the tensorboard package is not installed "
                "(pip install 'mmgail[tensorboard]'); metrics.jsonl has every metric")
            return
        self._w = SummaryWriter(log_dir=str(Path(run_dir) / "tensorboard"),
                                purge_step=start_iteration + 1 if start_iteration else None)

    def write(self, iteration: int, metrics: dict) -> None:
        if self._w is None:
            return
        for key, value in metrics.items():
            if key != "iteration" and isinstance(value, (int, float)) and not isinstance(value, bool) \
                    and math.isfinite(value):
                self._w.add_scalar(key, value, iteration)

    def flush(self) -> None:
        if self._w is not None:
            self._w.flush()

    def close(self) -> None:
        if self._w is not None:
            self._w.close()
            self._w = None
