"""Task ``circle``: the paper's three circles through the origin (two counter-clockwise above it, one
clockwise below), a point that moves at speed 0.02 in the direction of its action."""

from __future__ import annotations

import sys

import numpy as np

from common.envs import KinematicSpec, direction_task
from learner.data.tasks import scripted

NAME = "circle"
#: Mode labels of the experts (index = label).
MODE_NAMES = ("small_ccw", "large_ccw", "lower_cw")

# (centre, radius, +1 counter-clockwise / -1 clockwise)
PATHS = (
    ((0.0, 0.1), 0.1, 1.0),
    ((0.0, 0.4), 0.4, 1.0),
    ((0.0, -0.3), 0.3, -1.0),
)


def spec(history: int = 5) -> KinematicSpec:
    """Unit-direction actions, speed 0.02, box |x|, |y| < 1, 256 steps."""
    return direction_task(NAME, history, max_steps=256, step_noise=0.0005, start_noise=0.01,
                          low=(-1.0, -1.0), high=(1.0, 1.0))


def expert_actions(mode: int, positions: np.ndarray, phase: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Follow circle ``mode`` one chord ahead of the projected position (no phase)."""
    center, radius, sign = PATHS[mode]
    return scripted.chord_ahead(positions, center, radius, sign), phase


def load(cfg, run_dir=None, *, log=print, must_have_manifold: bool = False):
    return scripted.load_scripted(sys.modules[__name__], cfg, run_dir, log=log)
