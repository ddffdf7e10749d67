"""The kinematic point-mass environment and its spec.

The 2-D tasks (circle, traffic) and environments derived from a user's own point demonstrations
are the same point-mass world:

* the state is the last ``history`` positions, flattened oldest -> newest, so a state has
  ``history * dim`` floats; at reset the whole history is filled with the start point p0;
* an action is turned into a step by the spec's ``action_rule``:
  ``"direction"`` -> ``speed * a / |a|`` (an action shorter than 1e-8 means the unit vector
  e_1 = (1, 0, ...)), ``"displacement"`` -> ``clip(a, -max_action, max_action)`` per axis;
* Gaussian noise with std ``step_noise`` is added per axis to every step;
* an episode ends when, after a step, any coordinate is ``<= low`` or ``>= high`` on its
  axis, or when ``max_steps`` actions have been taken. Either end is terminal: the learner does
  not bootstrap through it (``truncated`` is always False), as the paper's tasks were trained.

Environments never reset themselves; the caller resets the finished ones with
``env.reset(mask=done)``. The scripted experts of the built-in tasks live with their tasks
(``learner/data/tasks/``).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields

import numpy as np

__all__ = [
    "ACTION_RULES",
    "KinematicSpec",
    "direction_task",
    "custom_spec_from_demos",
    "KinematicVecEnv",
]

#: Ways an action becomes a step.
ACTION_RULES = ("direction", "displacement")

_TINY_ACTION = 1e-8


# ---------------------------------------------------------------------------------------------
# Spec
# ---------------------------------------------------------------------------------------------


def _bad(field_name: str, value, why: str) -> ValueError:
    return ValueError(f"KinematicSpec.{field_name}: {why}, got {value!r}")


def _as_int(field_name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise _bad(field_name, value, "must be an integer")
    value = int(value)
    if value < minimum:
        raise _bad(field_name, value, f"must be >= {minimum}")
    return value


def _as_float(field_name: str, value, *, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise _bad(field_name, value, "must be a real number")
    value = float(value)
    if not math.isfinite(value):
        raise _bad(field_name, value, "must be finite")
    if positive and value <= 0.0:
        raise _bad(field_name, value, "must be > 0")
    if not positive and value < 0.0:
        raise _bad(field_name, value, "must be >= 0")
    return value


def _as_point(field_name: str, value, dim: int) -> tuple[float, ...]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _bad(field_name, value, f"must be a sequence of {dim} numbers") from None
    if arr.shape != (dim,):
        raise _bad(field_name, value, f"must have exactly {dim} entries (dim)")
    if not np.all(np.isfinite(arr)):
        raise _bad(field_name, value, "must be finite")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True, kw_only=True, eq=False)
class KinematicSpec:
    """Everything that defines one kinematic environment (validated on construction)."""

    name: str
    """The task's name (any non-empty string; ``"custom"`` for one derived from demonstrations)."""
    dim: int
    """Position dimension d (the action has the same dimension)."""
    history: int
    """Number of past positions in a state; the state has ``history * dim`` floats."""
    max_steps: int
    """Largest number of actions in an episode."""
    action_rule: str
    """``"direction"`` (unit direction times ``speed``) or ``"displacement"`` (clipped)."""
    speed: float
    """Step length of the ``"direction"`` rule (unused by ``"displacement"``)."""
    max_action: float
    """Per-axis clip of the ``"displacement"`` rule (unused by ``"direction"``)."""
    step_noise: float
    """Std of the Gaussian noise added to each axis of each step."""
    start_noise: float
    """Std of the Gaussian noise added to each axis of the start point."""
    start_center: tuple[float, ...]
    """Start point when ``start_points`` is None (before ``start_noise``)."""
    low: tuple[float, ...]
    """Lower bounds: the episode ends once a coordinate is ``<= low``."""
    high: tuple[float, ...]
    """Upper bounds: the episode ends once a coordinate is ``>= high``."""
    start_points: np.ndarray | None = field(default=None)
    """Optional (k, dim) candidate start points, one drawn uniformly per reset."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise _bad("name", self.name, "must be a non-empty string")
        dim = _as_int("dim", self.dim, 1)
        history = _as_int("history", self.history, 1)
        max_steps = _as_int("max_steps", self.max_steps, 1)
        if not isinstance(self.action_rule, str) or self.action_rule not in ACTION_RULES:
            raise _bad("action_rule", self.action_rule, f"must be one of {', '.join(ACTION_RULES)}")
        speed = _as_float("speed", self.speed, positive=True)
        max_action = _as_float("max_action", self.max_action, positive=True)
        step_noise = _as_float("step_noise", self.step_noise, positive=False)
        start_noise = _as_float("start_noise", self.start_noise, positive=False)
        center = _as_point("start_center", self.start_center, dim)
        low = _as_point("low", self.low, dim)
        high = _as_point("high", self.high, dim)
        if not all(lo < hi for lo, hi in zip(low, high)):
            raise _bad("high", high, f"must be > low {low} on every axis")
        if not all(lo < c < hi for lo, c, hi in zip(low, center, high)):
            raise _bad("start_center", center, "must lie strictly inside (low, high)")
        points = self.start_points
        if points is not None:
            try:
                points = np.array(points, dtype=np.float64)  # private copy
            except (TypeError, ValueError):
                raise _bad("start_points", self.start_points, "must be a numeric array") from None
            if points.ndim != 2 or points.shape[0] < 1 or points.shape[1] != dim:
                raise _bad("start_points", points.shape, f"must have shape (k >= 1, {dim})")
            if not np.all(np.isfinite(points)):
                raise _bad("start_points", "non-finite values", "must be finite")
            lo_arr, hi_arr = np.asarray(low), np.asarray(high)
            outside = np.flatnonzero(np.any((points <= lo_arr) | (points >= hi_arr), axis=1))
            if outside.size:
                raise _bad(
                    "start_points",
                    points[outside[0]].tolist(),
                    f"row {int(outside[0])} must lie strictly inside (low, high)",
                )
            points.setflags(write=False)
        for name, value in (
            ("dim", dim),
            ("history", history),
            ("max_steps", max_steps),
            ("speed", speed),
            ("max_action", max_action),
            ("step_noise", step_noise),
            ("start_noise", start_noise),
            ("start_center", center),
            ("low", low),
            ("high", high),
            ("start_points", points),
        ):
            object.__setattr__(self, name, value)

    # equality/hash by value (the array field rules out the generated ones)
    def _key(self) -> tuple:
        out = []
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                value = (value.shape, value.tobytes())
            out.append(value)
        return tuple(out)

    def __eq__(self, other) -> bool:
        if not isinstance(other, KinematicSpec):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    @property
    def obs_dim(self) -> int:
        """Length of a flattened state."""
        return self.history * self.dim

    @property
    def act_dim(self) -> int:
        """Length of an action (equals ``dim``)."""
        return self.dim

    kind = "kinematic"
    """What the learner asks of a spec to tell kinematic tasks from Gymnasium ones
    (:class:`common.gym_env.GymSpec` says ``"gymnasium"``)."""

    def make_vec_env(self, num_envs: int, rng: np.random.Generator) -> "KinematicVecEnv":
        """The actors' environment factory: ``num_envs`` copies stepped together."""
        return KinematicVecEnv(self, num_envs, rng)

    def positions(self, obs: np.ndarray) -> np.ndarray:
        """The current position in each state (..., obs_dim) -> (..., dim), float64."""
        obs = np.asarray(obs)
        return obs[..., (self.history - 1) * self.dim:].astype(np.float64)

    def obs_abs_max(self) -> float:
        """Largest |value| a state can hold: the box with one box span of margin (the last step
        may leave it)."""
        low, high = np.asarray(self.low, dtype=np.float64), np.asarray(self.high, dtype=np.float64)
        return float(np.max(np.maximum(np.abs(low), np.abs(high))) + np.max(high - low))

    def action_abs_max(self) -> float:
        """The per-axis clip of an action (1 for the direction rule, which only reads its direction)."""
        return float(self.max_action)

    def effective_action(self, a: np.ndarray) -> np.ndarray:
        """Map raw actions (..., dim) to what the environment applies before speed and noise.

        ``"direction"``: the unit vector a/|a| (e_1 when |a| < 1e-8); ``"displacement"``: the
        per-axis clip to [-max_action, max_action].  Returns float64.
        """
        a = np.asarray(a, dtype=np.float64)
        if a.ndim < 1 or a.shape[-1] != self.dim:
            raise ValueError(f"actions must have shape (..., {self.dim}), got {a.shape}")
        if self.action_rule == "displacement":
            return np.clip(a, -self.max_action, self.max_action)
        norm = np.linalg.norm(a, axis=-1, keepdims=True)
        tiny = norm < _TINY_ACTION
        safe = np.where(tiny, 1.0, norm)
        unit = a / safe
        e1 = np.zeros(self.dim)
        e1[0] = 1.0
        return np.where(tiny, e1, unit)


def direction_task(name: str, history: int, **values) -> KinematicSpec:
    """A built-in task: unit-direction actions at speed 0.02 from a start near the origin."""
    return KinematicSpec(name=name, dim=2, history=history, action_rule="direction", speed=0.02, max_action=1.0,
                         start_center=(0.0, 0.0), **values)


def custom_spec_from_demos(
    demos, margin: float = 0.1, horizon: int | None = None, *, history: int = 5
) -> KinematicSpec:
    """Derive a displacement environment from an :class:`~common.demos.ExpertSet`.

    Bounds are the data's per-axis min/max widened by ``margin`` times the range (a range of 0
    counts as 1.0); each episode starts at the first point of a random demo (no noise); the
    per-axis action clip is twice the largest |displacement| in the data; ``max_steps`` is
    ``horizon`` or the longest demo's number of actions.
    """
    if isinstance(margin, bool) or not isinstance(margin, numbers.Real) or not (
        math.isfinite(float(margin)) and float(margin) > 0.0
    ):
        raise ValueError(f"margin must be a finite number > 0, got {margin!r}")
    if horizon is not None and (
        isinstance(horizon, bool) or not isinstance(horizon, numbers.Integral) or horizon < 1
    ):
        raise ValueError(f"horizon must be None or an integer >= 1, got {horizon!r}")
    trajectories = [np.asarray(p, dtype=np.float64) for p in demos.positions]
    everything = np.concatenate(trajectories, axis=0)
    lo, hi = everything.min(axis=0), everything.max(axis=0)
    span = hi - lo
    span = np.where(span > 0.0, span, 1.0)
    largest_step = max(
        (float(np.max(np.abs(np.diff(p, axis=0)))) for p in trajectories if len(p) > 1),
        default=0.0,
    )
    max_action = 2.0 * largest_step if largest_step > 0.0 else 1e-6
    starts = np.stack([p[0] for p in trajectories])
    longest = max(len(p) for p in trajectories) - 1
    return KinematicSpec(
        name="custom",
        dim=int(everything.shape[1]),
        history=history,
        max_steps=int(horizon) if horizon is not None else max(longest, 1),
        action_rule="displacement",
        speed=1.0,
        max_action=max_action,
        step_noise=0.0,
        start_noise=0.0,
        start_center=tuple(starts.mean(axis=0)),
        low=tuple(lo - float(margin) * span),
        high=tuple(hi + float(margin) * span),
        start_points=starts,
    )


# ---------------------------------------------------------------------------------------------
# Vectorized environment
# ---------------------------------------------------------------------------------------------


class KinematicVecEnv:
    """``num_envs`` independent copies of one kinematic environment, stepped together.

    All envs are reset once on construction.  ``step`` never resets: after ``done`` the caller
    calls ``reset(mask=done)``.  Observations are float32, internal positions float64.
    """

    def __init__(self, spec: KinematicSpec, num_envs: int, rng: np.random.Generator):
        if not isinstance(spec, KinematicSpec):
            raise TypeError(f"spec must be a KinematicSpec, got {type(spec).__name__}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, numbers.Integral) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy Generator, got {type(rng).__name__}")
        self.spec = spec
        self.num_envs = int(num_envs)
        self.rng = rng
        n, h, d = self.num_envs, spec.history, spec.dim
        self._hist = np.zeros((n, h, d), dtype=np.float64)  # oldest -> newest
        self._steps = np.zeros(n, dtype=np.int64)
        self._low = np.asarray(spec.low, dtype=np.float64)
        self._high = np.asarray(spec.high, dtype=np.float64)
        self._center = np.asarray(spec.start_center, dtype=np.float64)
        self.reset()

    @property
    def position(self) -> np.ndarray:
        """Current positions, (num_envs, dim) float64 (a copy)."""
        return self._hist[:, -1, :].copy()

    @property
    def steps(self) -> np.ndarray:
        """Actions taken in the current episode of each env, (num_envs,) int (a copy)."""
        return self._steps.copy()

    @property
    def truncated(self) -> np.ndarray:
        """Which envs' last step ended the episode by a time limit to bootstrap through: none (both
        of this environment's ends are terminal, see the module docstring)."""
        return np.zeros(self.num_envs, dtype=bool)

    def observation(self) -> np.ndarray:
        """Current states, (num_envs, obs_dim) float32."""
        return self._hist.reshape(self.num_envs, -1).astype(np.float32)

    def _draw_starts(self, k: int) -> np.ndarray:
        spec = self.spec
        if spec.start_points is None:
            base = np.broadcast_to(self._center, (k, spec.dim))
        else:
            rows = self.rng.integers(0, spec.start_points.shape[0], size=k)
            base = spec.start_points[rows]
        if spec.start_noise > 0.0:
            return base + self.rng.normal(0.0, spec.start_noise, size=(k, spec.dim))
        return np.array(base, dtype=np.float64)

    def reset(self, mask: np.ndarray | None = None, starts: np.ndarray | None = None) -> np.ndarray:
        """Reset the envs where ``mask`` is True (all when None) and return all observations.

        ``starts`` (k, dim), k = number of envs reset, gives their start points explicitly
        (no start noise is added then).
        """
        n, d = self.num_envs, self.spec.dim
        if mask is None:
            idx = np.arange(n)
        else:
            mask = np.asarray(mask)
            if mask.dtype != np.bool_ or mask.shape != (n,):
                raise ValueError(f"mask must be a bool array of shape ({n},), got {mask.dtype} {mask.shape}")
            idx = np.flatnonzero(mask)
        k = idx.size
        if starts is None:
            p0 = self._draw_starts(k) if k else np.zeros((0, d))
        else:
            p0 = np.asarray(starts, dtype=np.float64)
            if p0.shape != (k, d):
                raise ValueError(f"starts must have shape ({k}, {d}) (one row per env reset), got {p0.shape}")
            if not np.all(np.isfinite(p0)):
                raise ValueError("starts must be finite")
        if k:
            self._hist[idx] = p0[:, None, :]
            self._steps[idx] = 0
        return self.observation()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply raw actions (num_envs, dim); return (observations after the step, done)."""
        spec = self.spec
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.num_envs, spec.dim):
            raise ValueError(f"actions must have shape ({self.num_envs}, {spec.dim}), got {actions.shape}")
        if not np.all(np.isfinite(actions)):
            raise ValueError("actions must be finite")
        move = spec.effective_action(actions)
        if spec.action_rule == "direction":
            move = spec.speed * move
        if spec.step_noise > 0.0:
            move = move + self.rng.normal(0.0, spec.step_noise, size=move.shape)
        new_pos = self._hist[:, -1, :] + move
        self._hist[:, :-1, :] = self._hist[:, 1:, :].copy()
        self._hist[:, -1, :] = new_pos
        self._steps += 1
        out = np.any((new_pos <= self._low) | (new_pos >= self._high), axis=1)
        done = out | (self._steps >= spec.max_steps)
        return self.observation(), done
