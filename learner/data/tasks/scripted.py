"""What the scripted 2-D tasks (circle, traffic) share: point geometry for their experts, and the
loop that records every expert of a task into an :class:`~common.demos.ExpertSet`.

A scripted task module gives ``spec()`` (its :class:`~common.envs.KinematicSpec`), ``MODE_NAMES``
and ``expert_actions(mode, positions, phase) -> (actions, phase)``; the experts are deterministic
action rules (the stochasticity comes from the environment's noise), vectorized over a batch.
"""

from __future__ import annotations

import math
import numbers
from types import ModuleType

import numpy as np

from common.config import ConfigError
from common.demos import ExpertSet
from common.envs import KinematicVecEnv
from learner.data.task import Task

#: Length of the chord between the projected position and the expert's target point.
CHORD_LENGTH = 0.01

# traffic phases (left/right experts): only ever increase
PHASE_STRAIGHT, PHASE_TURNING, PHASE_HEADING = 0, 1, 2


def unit(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    small = norm < 1e-12
    return np.where(small, fallback, v / np.where(small, 1.0, norm))


def chord_ahead(positions: np.ndarray, center, radius: float, sign: float) -> np.ndarray:
    """Unit vectors from each position to the point one chord ahead on the circle."""
    c = np.asarray(center, dtype=np.float64)
    rel = positions - c
    # a position exactly at the centre has no projection: take the circle point below it
    radial = unit(rel, np.array([0.0, -1.0]))
    angle = sign * 2.0 * math.asin(CHORD_LENGTH / (2.0 * radius))
    cos_a, sin_a = math.cos(angle), math.sin(angle)
    rotated = np.stack(
        [cos_a * radial[:, 0] - sin_a * radial[:, 1], sin_a * radial[:, 0] + cos_a * radial[:, 1]],
        axis=1,
    )
    target = c + radius * rotated
    # tangent in the travel direction, used if the target coincides with the position
    tangent = sign * np.stack([-radial[:, 1], radial[:, 0]], axis=1)
    return unit(target - positions, tangent)


def towards(positions: np.ndarray, goal) -> np.ndarray:
    return unit(np.asarray(goal, dtype=np.float64) - positions, np.array([1.0, 0.0]))


def initial_phase(num_envs: int) -> np.ndarray:
    """Phase state of freshly reset experts."""
    return np.zeros(num_envs, dtype=np.int64)


def check_mode(task: ModuleType, mode: int) -> None:
    names = task.MODE_NAMES
    if isinstance(mode, bool) or not isinstance(mode, numbers.Integral) or not 0 <= mode < len(names):
        raise ValueError(f"{task.NAME} expert mode must be an integer in [0, {len(names) - 1}], got {mode!r}")


def expert_actions(task: ModuleType, mode: int, positions: np.ndarray, phase: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Expert actions of ``task`` for a batch of positions (n, 2).

    Returns ``(actions (n, 2) unit vectors, new phase (n,))``. ``phase`` is the per-env phase of
    experts that have one (traffic's turns: 0 straight, 1 turning, 2 heading out; start from
    :func:`initial_phase`); the others return it unchanged. The input phase array is not modified.
    """
    check_mode(task, mode)
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError(f"positions must have shape (n, 2), got {positions.shape}")
    n = positions.shape[0]
    phase = initial_phase(n) if phase is None else np.array(phase, dtype=np.int64)
    if phase.shape != (n,):
        raise ValueError(f"phase must have shape ({n},), got {phase.shape}")
    return task.expert_actions(int(mode), positions, phase)


class Expert:
    """A batch of ``num_envs`` experts of one mode of a scripted task, holding their phase state."""

    def __init__(self, task: ModuleType, mode: int, num_envs: int):
        check_mode(task, mode)
        self.task = task
        self.mode = int(mode)
        self.phase = initial_phase(num_envs)

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Return the experts where ``mask`` is True (all when None) to their first phase."""
        if mask is None:
            self.phase[:] = PHASE_STRAIGHT
        else:
            self.phase[np.asarray(mask, dtype=bool)] = PHASE_STRAIGHT

    def __call__(self, positions: np.ndarray) -> np.ndarray:
        """Actions (n, 2) for the current positions; advances the phase state."""
        actions, self.phase = expert_actions(self.task, self.mode, positions, self.phase)
        return actions


def generate_experts(task: ModuleType, per_mode: int = 1024, seed: int = 0) -> ExpertSet:
    """Run every expert of a scripted ``task`` for ``per_mode`` episodes.

    One vectorized environment per mode, seeded from ``seed`` and the mode index. A trajectory
    holds p_0 .. p_T where T is the step at which the episode ended; its actions are the
    environment's effective (unit) actions. Trajectories are ordered by mode.
    """
    spec = task.spec()
    if isinstance(per_mode, bool) or not isinstance(per_mode, numbers.Integral) or per_mode < 1:
        raise ValueError(f"per_mode must be an integer >= 1, got {per_mode!r}")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    names = task.MODE_NAMES
    seeds = np.random.SeedSequence(int(seed)).spawn(len(names))
    n, d, horizon = int(per_mode), spec.dim, spec.max_steps

    positions: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    modes: list[int] = []
    for mode, mode_seed in enumerate(seeds):
        env = KinematicVecEnv(spec, n, np.random.default_rng(mode_seed))
        expert = Expert(task, mode, n)
        pos_buf = np.empty((horizon + 1, n, d))
        act_buf = np.empty((horizon, n, d))
        pos_buf[0] = env.position
        end = np.zeros(n, dtype=np.int64)  # number of actions when the episode ended; 0 = running
        for t in range(horizon):
            raw = expert(env.position)
            act_buf[t] = spec.effective_action(raw)
            _, done = env.step(raw)
            pos_buf[t + 1] = env.position
            newly = done & (end == 0)
            end[newly] = t + 1
            if np.all(end > 0):
                break
        # step() reports done at max_steps, so every episode has ended here
        for k in range(n):
            T = int(end[k])
            positions.append(pos_buf[: T + 1, k])
            actions.append(act_buf[:T, k])
            modes.append(mode)

    return ExpertSet(
        positions=tuple(positions),
        actions=tuple(actions),
        modes=np.asarray(modes, dtype=np.int64),
        mode_names=tuple(names),
        env=task.NAME,
        source=f"generated:{task.NAME}:seed={int(seed)}:per_mode={n}",
    )


def load_scripted(task: ModuleType, cfg, run_dir=None, *, log=print, must_have_manifold: bool = False):
    """The Task of a scripted task: its spec, ``demos_per_mode`` demonstrations per expert from
    ``demo_seed``, and a held-out set from ``heldout_seed`` with about ``eval_trajectories``."""
    train = generate_experts(task, cfg.demos_per_mode, cfg.demo_seed)
    if cfg.heldout_seed == cfg.demo_seed:
        raise ConfigError("heldout_seed must differ from demo_seed (the held-out set would equal training data)")
    n_modes = len(train.mode_names or ()) or 1
    per_mode = max(1, math.ceil(cfg.eval_trajectories / n_modes))
    heldout = generate_experts(task, per_mode, cfg.heldout_seed)
    return Task(spec=task.spec(), train=train, heldout=heldout)
