"""A suite of user-style datasets: what a user might bring instead of circle or traffic.

Each family is a generator of unlabeled-looking trajectories (the mode labels are kept in the
file for evaluation only), with random phase, scale and speed jitter and small noise, so that
defaults can be checked on data they were not tuned on. The families differ in what tends to
break an imitator:

=============  ====  =====  ===============================  ==========================================
family         dim   modes  mode sizes                       what it tests
=============  ====  =====  ===============================  ==========================================
``petals``     2     3      1 : 2 : 4                        closed loops of a rose that share the origin
``lanes``      2     4      equal                            open paths that share their first half
``helices``    3     2      1 : 1, lengths 0.5-1x            3-D, ragged, turning one way or the other
``slow``       2     3      1 : 1 : 2                        slow, long trajectories (400-480 points)
``mixed``      3     6      1 : 1 : 2 : 2 : 3 : 4            3-D, open and closed, ragged 0.5-1x
=============  ====  =====  ===============================  ==========================================

``mmgail demos --suite FAMILY --out FILE.npz`` writes one; ``generate(family, per_mode, seed)``
returns it as an :class:`~common.demos.ExpertSet`. ``per_mode`` is the size of the smallest
mode; the others are that times their weight.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from common.demos import ExpertSet

Family = Callable[[int, np.random.Generator], tuple[np.ndarray, float]]


def _jitter(rng: np.random.Generator, base: float, rel: float) -> float:
    return float(base * (1.0 + rel * rng.uniform(-1.0, 1.0)))


def _noisy(p: np.ndarray, rng: np.random.Generator, sd: float) -> np.ndarray:
    """Points with small noise that varies slowly (a random walk, smoothed), as a hand would."""
    walk = np.cumsum(rng.normal(0.0, sd, p.shape), axis=0)
    walk -= np.linspace(0.0, 1.0, len(p))[:, None] * walk[-1]      # ends where it should
    return p + 0.3 * walk + rng.normal(0.0, sd * 0.3, p.shape)


# -- the families ---------------------------------------------------------------------------------

def _petal(mode: int, rng: np.random.Generator) -> np.ndarray:
    """One loop of a rose through the origin; the three modes point at 90, 210 and 330 degrees and
    have radii 0.25, 0.4 and 0.55."""
    angle = np.deg2rad((90.0, 210.0, 330.0)[mode]) + rng.normal(0.0, 0.03)
    size = _jitter(rng, (0.25, 0.4, 0.55)[mode], 0.06)
    n = int(_jitter(rng, 160, 0.1))
    t = np.linspace(0.0, np.pi, n)           # r = size * sin(t): one petal, out and back through 0
    r = size * np.sin(t)
    phi = angle + (t - np.pi / 2) * 0.6
    p = np.column_stack([r * np.cos(phi), r * np.sin(phi)])
    return _noisy(p, rng, 0.0015)


def _lane(mode: int, rng: np.random.Generator) -> np.ndarray:
    """Straight ahead for the first half, then a lane change to one of four lateral offsets."""
    offset = (-0.45, -0.15, 0.15, 0.45)[mode] * _jitter(rng, 1.0, 0.05)
    n = int(_jitter(rng, 150, 0.1))
    x = np.linspace(0.0, 1.6, n) * _jitter(rng, 1.0, 0.04)
    s = np.clip((x - 0.8) / 0.5, 0.0, 1.0)
    y = offset * (3 * s ** 2 - 2 * s ** 3)
    return _noisy(np.column_stack([x - 0.8, y]), rng, 0.0012)


def _helix(mode: int, rng: np.random.Generator) -> np.ndarray:
    """A helix climbing the z axis, counter-clockwise (mode 0) or clockwise (mode 1); the
    recording stops after 50-100 % of its length."""
    sign = 1.0 if mode == 0 else -1.0
    radius, pitch = _jitter(rng, 0.35, 0.08), _jitter(rng, 0.25, 0.08)
    full = int(_jitter(rng, 200, 0.05))
    n = max(20, int(full * rng.uniform(0.5, 1.0)))
    t = np.linspace(0.0, 4 * np.pi, full)[:n] + rng.uniform(0, 2 * np.pi)
    p = np.column_stack([radius * np.cos(sign * t), radius * np.sin(sign * t), pitch * (t - t[0]) / (2 * np.pi)])
    p -= p[0]
    return _noisy(p, rng, 0.0015)


def _slow(mode: int, rng: np.random.Generator) -> np.ndarray:
    """Slow and long (400-480 points): three smooth open curves (a parabola, a wave, a hook)
    travelled in steps of ~0.0025, a quarter of the other families' step length."""
    n = int(rng.uniform(400, 480))
    u = np.linspace(0.0, 1.0, n)
    scale = _jitter(rng, 1.0, 0.06)
    if mode == 0:
        p = np.column_stack([u - 0.5, 0.6 * (u - 0.5) ** 2])
    elif mode == 1:
        p = np.column_stack([u - 0.5, 0.15 * np.sin(2 * np.pi * u)])
    else:
        a = np.pi * 1.25 * u
        p = np.column_stack([0.35 * np.sin(a), 0.35 * (1 - np.cos(a)) - 0.3])
    return _noisy(scale * p, rng, 0.0008)


def _mixed(mode: int, rng: np.random.Generator) -> np.ndarray:
    """Six 3-D modes: three closed (tilted rings of radius 0.2, 0.3, 0.4, each one full loop at a
    speed that gives 90-180 points) and three open (a rise, a dive, a corkscrew, recorded for
    50-100 % of their length)."""
    full = int(_jitter(rng, 180, 0.05))
    n = max(20, int(full * rng.uniform(0.5, 1.0)))
    t = np.linspace(0.0, 1.0, n) if mode < 3 else np.linspace(0.0, 1.0, full)[:n]
    if mode < 3:
        r = (0.2, 0.3, 0.4)[mode] * _jitter(rng, 1.0, 0.05)
        a = 2 * np.pi * t + rng.uniform(0, 2 * np.pi)
        tilt = (0.3, -0.4, 0.8)[mode]
        p = np.column_stack([r * np.cos(a), r * np.sin(a) * np.cos(tilt), r * np.sin(a) * np.sin(tilt)])
    elif mode == 3:
        p = np.column_stack([t, 0.2 * t, 0.5 * t ** 2])
    elif mode == 4:
        p = np.column_stack([t, -0.3 * t, -0.4 * np.sin(np.pi * t)])
    else:
        a = 3 * np.pi * t
        p = np.column_stack([0.15 * np.cos(a), 0.15 * np.sin(a), 0.8 * t])
    p = p - p[0]
    return _noisy(p, rng, 0.0012)


FAMILIES: dict[str, tuple[Callable[[int, np.random.Generator], np.ndarray], tuple[str, ...], tuple[int, ...]]] = {
    "petals": (_petal, ("petal_up", "petal_left", "petal_right"), (1, 2, 4)),
    "lanes": (_lane, ("far_right", "right", "left", "far_left"), (1, 1, 1, 1)),
    "helices": (_helix, ("ccw", "cw"), (1, 1)),
    "slow": (_slow, ("parabola", "wave", "hook"), (1, 1, 2)),
    "mixed": (_mixed, ("ring_s", "ring_m", "ring_l", "rise", "dive", "corkscrew"), (1, 1, 2, 2, 3, 4)),
}
"""family -> (generator of one trajectory of a mode, mode names, mode weights)."""


def generate(family: str, per_mode: int, seed: int = 0) -> ExpertSet:
    """``per_mode`` x weight trajectories of each mode of ``family``, in a random order."""
    if family not in FAMILIES:
        raise ValueError(f"unknown dataset family {family!r}; choose from {', '.join(FAMILIES)}")
    if per_mode < 1:
        raise ValueError(f"per_mode={per_mode} must be >= 1")
    make, names, weights = FAMILIES[family]
    rng = np.random.default_rng([seed, 2718])
    modes = np.concatenate([np.full(per_mode * w, m) for m, w in enumerate(weights)])
    modes = modes[rng.permutation(len(modes))]
    trajs = tuple(make(int(m), rng) for m in modes)
    return ExpertSet(positions=trajs, actions=None, modes=modes.astype(np.int64), mode_names=names,
                     env="custom", source=f"suite:{family}:seed={seed}:per_mode={per_mode}")
