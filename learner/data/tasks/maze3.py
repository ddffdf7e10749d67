"""Task ``maze3`` (not yet built: the Gymnasium path lands first)."""

from __future__ import annotations

from common.config import ConfigError


def load(cfg, run_dir=None, *, log=print, must_have_manifold: bool = False):
    raise ConfigError("env='maze3' is not available yet: the Gymnasium task path is being built")
