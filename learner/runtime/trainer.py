"""``make_runner``: the one place that picks how a config is trained (the CLI and ``reproduce``
come through here; ``mmgail bench e2e`` calls the Ray runtime directly, since that is what it
measures)."""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Callable

from common.config import TrainConfig
from common.models import model_spec

TrainFn = Callable[..., dict]


def make_runner(cfg: TrainConfig, *, address: str | None = None) -> TrainFn:
    """The training function for ``cfg``: ``fn(cfg, run_dir, *, resume, log) -> last metrics``.

    Behaviour-cloning models train offline (no actors); the adversarial ones on Ray (local mode
    without ``address``/``RAY_ADDRESS``) or, with ``runtime = "inline"``, in this process.
    """
    from learner.runtime.inline import train_inline
    from learner.runtime.offline import train_offline
    from learner.runtime.ray_service import train_ray
    by_trainer = {"bc": {"inline": train_offline, "ray": train_offline},
                  "adversarial": {"inline": train_inline, "ray": partial(train_ray, address=address)}}
    return by_trainer[model_spec(cfg.model).trainer][cfg.runtime]


def train(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False, address: str | None = None,
          log: Callable[[str], None] = print) -> dict:
    """Train ``cfg`` into ``run_dir`` (resuming its last checkpoint with ``resume``)."""
    return make_runner(cfg, address=address)(cfg, run_dir, resume=resume, log=log)
