"""Task ``gym[:ID]`` (not yet built)."""

from __future__ import annotations

from common.config import ConfigError


def load(cfg, run_dir=None, *, log=print, must_have_manifold: bool = False):
    raise ConfigError(f"env={cfg.env!r}: Gymnasium environments are not available yet")
