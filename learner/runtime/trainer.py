"""``make_trainer``: the one place that picks how a config is trained. The CLI, ``reproduce`` and
the benchmarks all come through here."""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Callable

from common.config import TrainConfig
from common.models import model_spec

TrainFn = Callable[..., dict]


def make_trainer(cfg: TrainConfig, *, address: str | None = None) -> TrainFn:
    """The training function for ``cfg``: ``fn(cfg, run_dir, *, resume, log) -> last metrics``.

    Behaviour-cloning models train offline (no actors); the adversarial ones on Ray (local mode
    without ``address``/``RAY_ADDRESS``) or, with ``runtime = "inline"``, in this process.
    """
    if model_spec(cfg.model).trainer == "bc":
        from learner.runtime.offline import train_offline
        return train_offline
    if cfg.runtime == "ray":
        from learner.runtime.ray_service import train_ray
        return partial(train_ray, address=address)
    from learner.runtime.inline import train_inline
    return train_inline


def train(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False, address: str | None = None,
          log: Callable[[str], None] = print) -> dict:
    """Train ``cfg`` into ``run_dir`` (resuming its last checkpoint with ``resume``)."""
    return make_trainer(cfg, address=address)(cfg, run_dir, resume=resume, log=log)
