"""Task ``traffic``: a point at a crossing that goes straight, turns left, or turns right (the
mirror image of left), at speed 0.02 in a box |x| < 1, |y| < 0.5."""

from __future__ import annotations

import sys

import numpy as np

from common.envs import KinematicSpec, direction_task
from learner.data.tasks import scripted
from learner.data.tasks.scripted import PHASE_HEADING, PHASE_STRAIGHT, PHASE_TURNING

NAME = "traffic"
#: Mode labels of the experts (index = label).
MODE_NAMES = ("forward", "left", "right")

_FORWARD_GOAL = (1.1, 0.0)
_TURN_START_X = 0.16
_TURN_RADIUS = 0.535
_TURN_CENTER_Y = 0.5
_TURN_END_Y = 0.3
_EXIT_GOAL = (0.6, 0.6)


def spec(history: int = 5) -> KinematicSpec:
    """Speed 0.02, box |x| < 1, |y| < 0.5, 80 steps."""
    return direction_task(NAME, history, max_steps=80, step_noise=0.001, start_noise=0.008,
                          low=(-1.0, -0.5), high=(1.0, 0.5))


def expert_actions(mode: int, positions: np.ndarray, phase: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward (mode 0) heads for a point ahead; left (1) and right (2) go straight, turn along an
    arc, then head out, their phase only ever increasing."""
    if mode == 0:  # forward
        return scripted.towards(positions, _FORWARD_GOAL), phase
    # left (mode 1) or its mirror image right (mode 2): work in the left expert's frame
    flip = 1.0 if mode == 1 else -1.0
    p = positions * np.array([1.0, flip])
    phase = np.where((phase == PHASE_STRAIGHT) & (p[:, 0] > _TURN_START_X), PHASE_TURNING, phase)
    phase = np.where((phase == PHASE_TURNING) & (p[:, 1] >= _TURN_END_Y), PHASE_HEADING, phase)
    straight = np.broadcast_to(np.array([1.0, 0.0]), p.shape)
    turning = scripted.chord_ahead(p, (0.0, _TURN_CENTER_Y), _TURN_RADIUS, 1.0)
    heading = scripted.towards(p, _EXIT_GOAL)
    which = phase[:, None]
    a = np.where(which == PHASE_STRAIGHT, straight, np.where(which == PHASE_TURNING, turning, heading))
    return a * np.array([1.0, flip]), phase


INTERPOLATION_PRIMARY = "exit_heading"


def interpolation_features(points: np.ndarray, last: int = 5) -> dict[str, float]:
    """The heading (radians, atan2; 0 straight on, positive to the left) of the mean of the last
    ``last`` steps that moved."""
    steps = np.diff(np.asarray(points, dtype=np.float64), axis=0)
    moved = steps[np.linalg.norm(steps, axis=1) > 1e-9]
    if len(moved) == 0:
        return {"exit_heading": float("nan")}
    d = moved[-last:].mean(0)
    return {"exit_heading": float(np.arctan2(d[1], d[0]))}


def load(cfg, run_dir=None, *, log=print, must_have_manifold: bool = False):
    return scripted.load_scripted(sys.modules[__name__], cfg, run_dir, log=log)
