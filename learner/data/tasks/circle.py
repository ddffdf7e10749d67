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


def interpolation_features(points: np.ndarray) -> dict[str, float]:
    """The least-squares circle through a rollout's (T, 2) points (the algebraic fit
    x^2 + y^2 + D x + E y + F = 0): its radius, centre, and signed curvature (1 / radius,
    positive counter-clockwise; a straight path has curvature ~0 and a huge radius)."""
    p = np.asarray(points, dtype=np.float64)
    A = np.column_stack([p[:, 0], p[:, 1], np.ones(len(p))])
    (D, E, F), *_ = np.linalg.lstsq(A, -(p ** 2).sum(1), rcond=None)
    cx, cy = -D / 2.0, -E / 2.0
    r = float(np.sqrt(max(cx * cx + cy * cy - F, 0.0)))
    steps = np.diff(p, axis=0)
    turn = float(np.sum(steps[:-1, 0] * steps[1:, 1] - steps[:-1, 1] * steps[1:, 0]))
    return {"radius": r, "centre_x": float(cx), "centre_y": float(cy),
            "curvature": (1.0 if turn >= 0 else -1.0) / r if r > 0 else float("inf")}


def interpolation_primary(features: dict[str, list[float]]) -> str:
    """Between two circles turned the same way the radius is what should change evenly; between
    a counter-clockwise and a clockwise one a blend passes through a straight path, where the
    radius is unbounded and only the signed curvature changes continuously."""
    c = features["curvature"]
    return "radius" if c[0] * c[-1] > 0 else "curvature"


def load(cfg, run_dir=None, *, log=print, must_have_manifold: bool = False):
    return scripted.load_scripted(sys.modules[__name__], cfg, run_dir, log=log)
