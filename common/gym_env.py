"""Gymnasium environments as mmgail tasks: a picklable spec and a vectorized wrapper.

A :class:`GymSpec` holds everything a Ray actor needs to build the environment (the id, its
keyword arguments as canonical JSON, the module that registers the id, the spaces' sizes and
bounds); :func:`probe_gym_spec` fills one in by building the environment once.
:class:`GymVecEnv` steps ``num_envs`` independent environments one after another.

* Observations are flattened to one float32 vector.  A Box is flattened in C order.  A Dict
  whose members are all Boxes is flattened member by member and concatenated in key order
  (``obs_keys``, or the Dict space's own order; Gymnasium sorts the keys of a Dict built from a
  mapping).  PointMaze (checked): ``achieved_goal`` (2), ``desired_goal`` (2),
  ``observation`` (4: x, y, vx, vy) -> 8 floats, so its position x, y is columns 4, 5.
* The policy's raw action is CLIPPED per axis into the action Box's bounds before it reaches
  the environment (:meth:`GymSpec.effective_action`); the log-probability stays that of the raw
  sample, as is usual for PPO with clipping.
* An episode ends when the environment reports ``terminated`` or ``truncated`` (``max_steps``
  is the time limit, so a time-limit end is ``truncated``).  Truncated ends are reported apart
  (:attr:`GymVecEnv.truncated`) so that the learner can bootstrap them.
* Environments never reset themselves; the caller resets the finished ones with
  ``env.reset(mask=done)``.  Every reset draws its seed from ``env.rng``.

``gymnasium`` and the registering packages are imported lazily, inside functions, so that
importing this module costs nothing where no Gymnasium task is used.
"""

from __future__ import annotations

import difflib
import importlib
import json
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

__all__ = [
    "GymEnvError",
    "GymSpec",
    "GymVecEnv",
    "probe_gym_spec",
    "flatten_observation",
    "DEFAULT_OBS_BOUND",
]

#: ``obs_bound`` of an observation space whose bounds are not all finite.
DEFAULT_OBS_BOUND = 1e6

_SHOW = 160  # longest shown value in a message


class GymEnvError(ValueError):
    """A problem with a Gymnasium environment a user names; the message is one line."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


def _short(value, limit: int = _SHOW) -> str:
    text = " ".join(repr(value).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if len(text) > 2 * _SHOW:
        text = text[: 2 * _SHOW - 3] + "..."
    return f"{type(exc).__name__}: {text}"


def _values(arr: np.ndarray, k: int = 5) -> str:
    flat = np.asarray(arr).reshape(-1)
    shown = ", ".join(f"{float(v):.6g}" for v in flat[:k])
    return f"[{shown}{', ...' if flat.size > k else ''}]"


# ---------------------------------------------------------------------------------------------
# Lazy imports and building
# ---------------------------------------------------------------------------------------------


def _missing(env_id: str, package: str, extra: str) -> GymEnvError:
    return GymEnvError(f"gym:{env_id} needs the package {package!r}: pip install 'mmgail[{extra}]'")


def _gymnasium(env_id: str, extra: str):
    try:
        import gymnasium
    except ImportError:
        raise _missing(env_id, "gymnasium", extra) from None
    return gymnasium


def quiet_import(name: str):
    """``importlib.import_module(name)`` with whatever the import prints dropped: gymnasium_robotics
    prints a note about its Adroit environments' versions to stderr on import, which would
    otherwise stand before every one-line error and progress line of a run that never uses them."""
    import contextlib
    import io
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        return importlib.import_module(name)


def _import_register(gymnasium, env_id: str, register: str | None, extra: str) -> None:
    if register is None:
        return
    try:
        module = quiet_import(register)
    except ModuleNotFoundError as exc:
        raise _missing(env_id, exc.name or register, extra) from None
    except Exception as exc:  # a broken install of the registering package
        raise GymEnvError(f"gym:{env_id}: importing {register!r} failed ({_why(exc)})") from None
    register_envs = getattr(gymnasium, "register_envs", None)
    if register_envs is not None:  # what gymnasium_robotics' docs ask for (a no-op otherwise)
        register_envs(module)


def _unknown_id(gymnasium, env_id: str, register: str | None, exc: BaseException) -> GymEnvError:
    close = difflib.get_close_matches(env_id, [str(k) for k in gymnasium.registry], n=3, cutoff=0.6)
    if close:
        hint = "close ids: " + ", ".join(close)
    elif register is None:
        hint = "an id from another package needs register='<package>', e.g. register='gymnasium_robotics'"
    else:
        hint = f"{register!r} did not register it"
    return GymEnvError(f"gym:{env_id}: no such Gymnasium environment ({hint}; {_why(exc)})")


def _make(env_id: str, kwargs: dict, max_steps: int | None, register: str | None, extra: str):
    """``gymnasium.make(env_id, max_episode_steps=max_steps, **kwargs)`` after the register
    import; every failure becomes a :class:`GymEnvError`."""
    gymnasium = _gymnasium(env_id, extra)
    _import_register(gymnasium, env_id, register, extra)
    error = gymnasium.error
    try:
        return gymnasium.make(env_id, max_episode_steps=max_steps, **kwargs)
    except error.DependencyNotInstalled as exc:
        raise GymEnvError(
            f"gym:{env_id} needs a package that is missing ({_why(exc)}): pip install 'mmgail[{extra}]'"
        ) from None
    except (error.UnregisteredEnv, error.DeprecatedEnv) as exc:
        raise _unknown_id(gymnasium, env_id, register, exc) from None
    except TypeError as exc:
        raise GymEnvError(f"gym:{env_id}: the environment rejects kwargs {_short(kwargs)} ({_why(exc)})") from None
    except Exception as exc:
        raise GymEnvError(f"gym:{env_id}: making it with kwargs {_short(kwargs)} failed ({_why(exc)})") from None


def _check_json(env_id: str, value, where: str) -> None:
    if value is None or isinstance(value, (bool, str)):
        return
    if isinstance(value, numbers.Integral) and type(value) is int:
        return
    if type(value) is float:
        if not math.isfinite(value):
            raise GymEnvError(f"gym:{env_id}: kwargs{where} must be finite, got {value!r}")
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_json(env_id, v, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise GymEnvError(f"gym:{env_id}: kwargs{where} keys must be str, got {k!r}")
            _check_json(env_id, v, f"{where}[{k!r}]")
        return
    raise GymEnvError(
        f"gym:{env_id}: kwargs{where} must be JSON data (dict, list, str, int, float, bool, None), "
        f"got {_short(value)} of type {type(value).__name__}"
    )


def _kwargs_json(env_id: str, kwargs) -> str:
    if kwargs is None:
        kwargs = {}
    if not isinstance(kwargs, dict):
        raise GymEnvError(f"gym:{env_id}: kwargs must be a dict, got {_short(kwargs)}")
    if "max_episode_steps" in kwargs:
        raise GymEnvError(
            f"gym:{env_id}: give the time limit as max_steps, not kwargs['max_episode_steps'] "
            f"= {kwargs['max_episode_steps']!r}"
        )
    _check_json(env_id, kwargs, "")
    return json.dumps(kwargs, sort_keys=True, allow_nan=False)


# ---------------------------------------------------------------------------------------------
# Flattening
# ---------------------------------------------------------------------------------------------


def flatten_observation(keys, obs) -> np.ndarray:
    """One observation as a float32 1-D array.

    ``keys`` is a :class:`GymSpec` (its ``obs_keys``), a tuple of Dict keys or None.  None: the
    observation is an array, flattened in C order; keys: the observation is a mapping whose
    members are flattened in C order and concatenated in the order of ``keys``.
    """
    if isinstance(keys, GymSpec):
        keys = keys.obs_keys
    if keys is None:
        if isinstance(obs, Mapping):
            raise GymEnvError(f"a Dict observation needs obs_keys to be flattened, got keys {_short(list(obs))}")
        return np.asarray(obs, dtype=np.float32).reshape(-1)
    if not isinstance(obs, Mapping):
        raise GymEnvError(f"obs_keys {_short(tuple(keys))} need a Dict observation, got {_short(obs)}")
    parts = []
    for k in keys:
        if k not in obs:
            raise GymEnvError(f"observation has no key {k!r}; its keys are {', '.join(map(str, obs))}")
        parts.append(np.asarray(obs[k], dtype=np.float32).reshape(-1))
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.float32)


# ---------------------------------------------------------------------------------------------
# Spec
# ---------------------------------------------------------------------------------------------


def _bad(field_name: str, value, why: str) -> GymEnvError:
    return GymEnvError(f"GymSpec.{field_name}: {why}, got {_short(value)}")


def _as_int(field_name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise _bad(field_name, value, "must be an integer")
    if int(value) < minimum:
        raise _bad(field_name, value, f"must be >= {minimum}")
    return int(value)


def _as_floats(field_name: str, value, n: int) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise _bad(field_name, value, f"must be a sequence of {n} numbers")
    if len(value) != n or any(isinstance(v, bool) or not isinstance(v, numbers.Real) for v in value):
        raise _bad(field_name, value, f"must be a sequence of {n} numbers (act_dim)")
    out = tuple(float(v) for v in value)
    if not all(math.isfinite(v) for v in out):
        raise _bad(field_name, value, "must be finite")
    return out


def _as_str_or_none(field_name: str, value) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise _bad(field_name, value, "must be None or a non-empty str")
    return value


@dataclass(frozen=True, kw_only=True, eq=False)
class GymSpec:
    """Everything that defines one Gymnasium task (validated on construction; picklable)."""

    name: str
    """Task name, e.g. ``"gym:PointMaze_UMaze-v3"``."""
    env_id: str
    """Gymnasium id."""
    kwargs_json: str = "{}"
    """Keyword arguments of ``gymnasium.make`` as canonical JSON (sorted keys)."""
    register: str | None = None
    """Module imported before ``gymnasium.make`` so that it registers its ids."""
    extra: str = "gymnasium"
    """pip extra named when a package is missing."""
    max_steps: int
    """Time limit (``max_episode_steps``): its ends are ``truncated``."""
    obs_keys: tuple[str, ...] | None = None
    """Dict observation: keys concatenated, in order (None: all, in the space's order); Box: None."""
    obs_dim: int
    """Length of a flattened observation."""
    act_dim: int
    """Length of an action."""
    act_low: tuple[float, ...]
    """Per-axis lower bounds of the action Box."""
    act_high: tuple[float, ...]
    """Per-axis upper bounds of the action Box (> act_low)."""
    obs_bound: float = DEFAULT_OBS_BOUND
    """Largest plausible |value| of an observation entry (finite, > 0)."""
    position_columns: tuple[int, ...] | None = None
    """Columns of the flat observation that form the task's position (None: none defined)."""

    def __post_init__(self) -> None:
        for name in ("name", "env_id", "extra"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise _bad(name, value, "must be a non-empty str")
        register = _as_str_or_none("register", self.register)
        if register is not None and not all(part.isidentifier() for part in register.split(".")):
            raise _bad("register", register, "must be a module name such as 'gymnasium_robotics'")
        if not isinstance(self.kwargs_json, str):
            raise _bad("kwargs_json", self.kwargs_json, "must be a JSON str")
        try:
            parsed = json.loads(self.kwargs_json)
        except ValueError:
            raise _bad("kwargs_json", self.kwargs_json, "must be valid JSON") from None
        if not isinstance(parsed, dict):
            raise _bad("kwargs_json", self.kwargs_json, "must encode a JSON object")
        try:
            kwargs_json = json.dumps(parsed, sort_keys=True, allow_nan=False)
        except ValueError:
            raise _bad("kwargs_json", self.kwargs_json, "must hold finite numbers only") from None
        max_steps = _as_int("max_steps", self.max_steps, 1)
        obs_dim = _as_int("obs_dim", self.obs_dim, 1)
        act_dim = _as_int("act_dim", self.act_dim, 1)
        keys = self.obs_keys
        if keys is not None:
            if isinstance(keys, str) or not isinstance(keys, (tuple, list)):
                raise _bad("obs_keys", keys, "must be None or a tuple of str")
            keys = tuple(keys)
            if not keys or not all(isinstance(k, str) and k for k in keys):
                raise _bad("obs_keys", keys, "must be None or a non-empty tuple of non-empty str")
            if len(set(keys)) != len(keys):
                raise _bad("obs_keys", keys, "must not repeat a key")
        low = _as_floats("act_low", self.act_low, act_dim)
        high = _as_floats("act_high", self.act_high, act_dim)
        if not all(lo < hi for lo, hi in zip(low, high)):
            raise _bad("act_high", high, f"must be > act_low {low} on every axis")
        bound = self.obs_bound
        if isinstance(bound, bool) or not isinstance(bound, numbers.Real) or not (
            math.isfinite(float(bound)) and float(bound) > 0.0
        ):
            raise _bad("obs_bound", bound, "must be a finite number > 0")
        cols = self.position_columns
        if cols is not None:
            if isinstance(cols, str) or not isinstance(cols, (tuple, list)):
                raise _bad("position_columns", cols, "must be None or a tuple of int")
            if not cols or any(isinstance(c, bool) or not isinstance(c, numbers.Integral) for c in cols):
                raise _bad("position_columns", cols, "must be None or a non-empty tuple of int")
            cols = tuple(int(c) for c in cols)
            if not all(0 <= c < obs_dim for c in cols):
                raise _bad("position_columns", cols, f"must lie in [0, {obs_dim}) (obs_dim)")
            if len(set(cols)) != len(cols):
                raise _bad("position_columns", cols, "must not repeat a column")
        for name, value in (
            ("register", register),
            ("kwargs_json", kwargs_json),
            ("max_steps", max_steps),
            ("obs_keys", keys),
            ("obs_dim", obs_dim),
            ("act_dim", act_dim),
            ("act_low", low),
            ("act_high", high),
            ("obs_bound", float(bound)),
            ("position_columns", cols),
        ):
            object.__setattr__(self, name, value)

    def _key(self) -> tuple:
        return tuple(getattr(self, f.name) for f in fields(self))

    def __eq__(self, other) -> bool:
        if not isinstance(other, GymSpec):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    @property
    def kind(self) -> str:
        """``"gymnasium"`` (a kinematic spec says ``"kinematic"``)."""
        return "gymnasium"

    @property
    def history(self) -> int:
        """Always 1: an observation is the environment's current one."""
        return 1

    @property
    def dim(self) -> int:
        """Position dimension: ``len(position_columns)``, or ``obs_dim`` when None."""
        return self.obs_dim if self.position_columns is None else len(self.position_columns)

    @property
    def kwargs(self) -> dict:
        """The environment's keyword arguments (a fresh dict)."""
        return json.loads(self.kwargs_json)

    def obs_abs_max(self) -> float:
        """Largest plausible |observation entry| (``obs_bound``)."""
        return self.obs_bound

    def action_abs_max(self) -> float:
        """Largest |bound| of the action Box."""
        return max(max(abs(v) for v in self.act_low), max(abs(v) for v in self.act_high))

    def effective_action(self, a: np.ndarray) -> np.ndarray:
        """Raw actions (..., act_dim) clipped per axis into [act_low, act_high]; float64."""
        a = np.asarray(a, dtype=np.float64)
        if a.ndim < 1 or a.shape[-1] != self.act_dim:
            raise ValueError(f"actions must have shape (..., {self.act_dim}), got {a.shape}")
        return np.clip(a, np.asarray(self.act_low), np.asarray(self.act_high))

    def positions(self, obs: np.ndarray) -> np.ndarray:
        """``obs[..., position_columns]`` (the whole observation when None) as float64."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim < 1 or obs.shape[-1] != self.obs_dim:
            raise ValueError(f"observations must have shape (..., {self.obs_dim}), got {obs.shape}")
        if self.position_columns is None:
            return obs.copy()
        return obs[..., list(self.position_columns)]

    def make_env(self):
        """One raw Gymnasium environment: ``gymnasium.make(env_id, max_episode_steps=max_steps,
        **kwargs)`` after importing ``register``."""
        return _make(self.env_id, self.kwargs, self.max_steps, self.register, self.extra)

    def make_vec_env(self, num_envs: int, rng: np.random.Generator) -> GymVecEnv:
        """:class:`GymVecEnv` of ``num_envs`` environments (reset once)."""
        return GymVecEnv(self, num_envs, rng)


# ---------------------------------------------------------------------------------------------
# Probing
# ---------------------------------------------------------------------------------------------


def _observation_layout(gymnasium, env_id: str, space, obs_keys) -> tuple[tuple[str, ...] | None, int, float]:
    """(obs_keys resolved, obs_dim, obs_bound) of an observation space."""
    Box, Dict = gymnasium.spaces.Box, gymnasium.spaces.Dict
    supported = "mmgail needs a Box or a Dict of Boxes"
    if isinstance(space, Box):
        if obs_keys is not None:
            raise GymEnvError(f"gym:{env_id}: obs_keys must be None for a Box observation, got {_short(obs_keys)}")
        keys, boxes = None, [space]
    elif isinstance(space, Dict):
        names = tuple(str(k) for k in space.spaces)
        if obs_keys is None:
            keys = names
        else:
            if isinstance(obs_keys, str) or not isinstance(obs_keys, (tuple, list)) or not obs_keys:
                raise GymEnvError(f"gym:{env_id}: obs_keys must be a non-empty tuple of keys, got {_short(obs_keys)}")
            keys = tuple(obs_keys)
            unknown = [k for k in keys if k not in space.spaces]
            if unknown:
                raise GymEnvError(
                    f"gym:{env_id}: obs_keys has unknown key {unknown[0]!r}; the observation keys are "
                    f"{', '.join(names)}"
                )
        boxes = [space.spaces[k] for k in keys]
        for k, member in zip(keys, boxes):
            if not isinstance(member, Box):
                raise GymEnvError(
                    f"gym:{env_id}: observation member {k!r} is {_short(member)}, which is not supported; {supported}"
                )
    else:
        raise GymEnvError(f"gym:{env_id}: observation space {_short(space)} is not supported; {supported}")
    obs_dim = int(sum(int(np.prod(b.shape, dtype=np.int64)) for b in boxes))
    if obs_dim < 1:
        raise GymEnvError(f"gym:{env_id}: observation space {_short(space)} has no entries")
    lows = np.concatenate([np.asarray(b.low, dtype=np.float64).reshape(-1) for b in boxes])
    highs = np.concatenate([np.asarray(b.high, dtype=np.float64).reshape(-1) for b in boxes])
    bound = DEFAULT_OBS_BOUND
    if np.all(np.isfinite(lows)) and np.all(np.isfinite(highs)):
        largest = float(max(np.max(np.abs(lows)), np.max(np.abs(highs))))
        if largest > 0.0:
            bound = largest
    return keys, obs_dim, bound


def _action_layout(gymnasium, env_id: str, space) -> tuple[tuple[float, ...], tuple[float, ...]]:
    need = "mmgail needs a continuous Box action"
    if not isinstance(space, gymnasium.spaces.Box) or not np.issubdtype(space.dtype, np.floating):
        raise GymEnvError(f"gym:{env_id}: action space {_short(space)} is not supported; {need}")
    if len(space.shape) != 1 or space.shape[0] < 1:
        raise GymEnvError(f"gym:{env_id}: action space {_short(space)} is not supported; {need} of shape (k,)")
    low = np.asarray(space.low, dtype=np.float64)
    high = np.asarray(space.high, dtype=np.float64)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise GymEnvError(
            f"gym:{env_id}: action space {_short(space)} has non-finite bounds; {need} with finite bounds to clip into"
        )
    if not np.all(low < high):
        raise GymEnvError(f"gym:{env_id}: action space {_short(space)} needs low < high on every axis")
    return tuple(float(v) for v in low), tuple(float(v) for v in high)


def probe_gym_spec(
    *,
    name: str,
    env_id: str,
    kwargs: dict | None = None,
    max_steps: int | None = None,
    register: str | None = None,
    extra: str = "gymnasium",
    obs_keys=None,
    position_columns=None,
) -> GymSpec:
    """Build the environment once, read its spaces, close it and return its :class:`GymSpec`.

    ``max_steps`` None takes the registered ``max_episode_steps``.  A Dict observation's keys are
    stored explicitly in the spec's ``obs_keys``.  Every problem raises :class:`GymEnvError`.
    """
    if not isinstance(env_id, str) or not env_id:
        raise GymEnvError(f"env_id must be a non-empty str, got {_short(env_id)}")
    if not isinstance(extra, str) or not extra:
        raise GymEnvError(f"gym:{env_id}: extra must be a non-empty str, got {_short(extra)}")
    if register is not None and (not isinstance(register, str) or not register):
        raise GymEnvError(f"gym:{env_id}: register must be None or a module name, got {_short(register)}")
    if max_steps is not None and (
        isinstance(max_steps, bool) or not isinstance(max_steps, numbers.Integral) or max_steps < 1
    ):
        raise GymEnvError(f"gym:{env_id}: max_steps must be None or an integer >= 1, got {max_steps!r}")
    kwargs_json = _kwargs_json(env_id, kwargs)
    env = _make(env_id, json.loads(kwargs_json), None if max_steps is None else int(max_steps), register, extra)
    try:
        gymnasium = _gymnasium(env_id, extra)
        keys, obs_dim, obs_bound = _observation_layout(gymnasium, env_id, env.observation_space, obs_keys)
        low, high = _action_layout(gymnasium, env_id, env.action_space)
        steps = max_steps if max_steps is not None else getattr(env.spec, "max_episode_steps", None)
        if steps is None:
            raise GymEnvError(f"gym:{env_id} has no registered time limit; give max_steps (e.g. max_steps=500)")
    finally:
        env.close()
    return GymSpec(
        name=name,
        env_id=env_id,
        kwargs_json=kwargs_json,
        register=register,
        extra=extra,
        max_steps=int(steps),
        obs_keys=keys,
        obs_dim=obs_dim,
        act_dim=len(low),
        act_low=low,
        act_high=high,
        obs_bound=obs_bound,
        position_columns=None if position_columns is None else tuple(position_columns),
    )


# ---------------------------------------------------------------------------------------------
# Vectorized environment
# ---------------------------------------------------------------------------------------------


class GymVecEnv:
    """``num_envs`` independent Gymnasium environments of one :class:`GymSpec`, stepped in turn.

    All envs are reset once on construction.  ``step`` never resets: after ``done`` the caller
    calls ``reset(mask=done)``.  Every reset of an env draws ``seed=rng.integers(0, 2**31 - 1)``
    from ``self.rng`` (which the caller may replace).  After each step ``truncated``,
    ``terminated``, ``success`` (bool) and ``reward`` (float64) hold that step's flags, one per
    env; ``reset`` leaves them as they are.  Observations are float32.
    """

    def __init__(self, spec: GymSpec, num_envs: int, rng: np.random.Generator):
        if not isinstance(spec, GymSpec):
            raise TypeError(f"spec must be a GymSpec, got {type(spec).__name__}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, numbers.Integral) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy Generator, got {type(rng).__name__}")
        self.spec = spec
        self.num_envs = n = int(num_envs)
        self.rng = rng
        self.envs: list = []
        try:
            for _ in range(n):
                self.envs.append(spec.make_env())
            self._keys = self._check_spaces(self.envs[0])
            self._act_dtypes = [env.action_space.dtype for env in self.envs]
            self._obs = np.zeros((n, spec.obs_dim), dtype=np.float32)
            self._steps = np.zeros(n, dtype=np.int64)
            self.truncated = np.zeros(n, dtype=bool)
            self.terminated = np.zeros(n, dtype=bool)
            self.success = np.zeros(n, dtype=bool)
            self.reward = np.zeros(n, dtype=np.float64)
            self.reset()
        except BaseException:
            self.close()
            raise

    def _check_spaces(self, env) -> tuple[str, ...] | None:
        """The keys to flatten with; raises if the env no longer matches the spec."""
        spec = self.spec
        import gymnasium  # the env exists, so gymnasium is importable

        space = env.observation_space
        keys = spec.obs_keys
        if keys is None and isinstance(space, gymnasium.spaces.Dict):
            keys = tuple(space.spaces)
        resolved, obs_dim, _ = _observation_layout(gymnasium, spec.env_id, space, keys)
        low, high = _action_layout(gymnasium, spec.env_id, env.action_space)
        if obs_dim != spec.obs_dim or len(low) != spec.act_dim:
            raise GymEnvError(
                f"gym:{spec.env_id}: the environment's sizes (obs_dim {obs_dim}, act_dim {len(low)}) differ "
                f"from the spec's (obs_dim {spec.obs_dim}, act_dim {spec.act_dim})"
            )
        return resolved

    def _flat(self, i: int, obs, where: str) -> np.ndarray:
        spec = self.spec
        try:
            flat = flatten_observation(self._keys, obs)
        except GymEnvError as exc:
            raise GymEnvError(f"gym:{spec.env_id} (env {i}, {where}): {exc}") from None
        if flat.shape != (spec.obs_dim,):
            raise GymEnvError(
                f"gym:{spec.env_id} returned an observation of {flat.size} floats, not {spec.obs_dim} "
                f"(env {i}, {where}): {_values(flat)}"
            )
        if not np.all(np.isfinite(flat)):
            raise GymEnvError(
                f"gym:{spec.env_id} returned a non-finite observation (env {i}, {where}): {_values(flat)}"
            )
        return flat

    @property
    def steps(self) -> np.ndarray:
        """Steps taken in the current episode of each env, (num_envs,) int64 (a copy)."""
        return self._steps.copy()

    @property
    def position(self) -> np.ndarray:
        """``spec.positions`` of the current observations, (num_envs, dim) float64."""
        return self.spec.positions(self._obs)

    def observation(self) -> np.ndarray:
        """Current (last returned) observations, (num_envs, obs_dim) float32 (a copy)."""
        return self._obs.copy()

    def reset(self, mask: np.ndarray | None = None, seeds=None) -> np.ndarray:
        """Reset the envs where ``mask`` is True (all when None) and return all observations.
        ``seeds`` (one int per env reset) replaces the seeds drawn from ``rng``: evaluation starts
        a rollout where a recorded episode started."""
        n = self.num_envs
        if mask is None:
            idx = np.arange(n)
        else:
            mask = np.asarray(mask)
            if mask.dtype != np.bool_ or mask.shape != (n,):
                raise ValueError(f"mask must be a bool array of shape ({n},), got {mask.dtype} {mask.shape}")
            idx = np.flatnonzero(mask)
        if seeds is not None:
            seeds = np.asarray(seeds, dtype=np.int64).reshape(-1)
            if seeds.shape != idx.shape:
                raise ValueError(f"seeds must hold one seed per env reset ({idx.size}), got {seeds.size}")
        for k, i in enumerate(idx):
            seed = int(seeds[k]) if seeds is not None else int(self.rng.integers(0, 2**31 - 1))
            obs, _info = self.envs[i].reset(seed=seed)
            self._obs[i] = self._flat(int(i), obs, "reset")
            self._steps[i] = 0
        return self.observation()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply raw actions (num_envs, act_dim), clipped into the bounds; return
        (observations after the step, done = terminated | truncated)."""
        spec, n = self.spec, self.num_envs
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (n, spec.act_dim):
            raise ValueError(f"actions must have shape ({n}, {spec.act_dim}), got {actions.shape}")
        if not np.all(np.isfinite(actions)):
            raise ValueError("actions must be finite")
        applied = spec.effective_action(actions)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        success = np.zeros(n, dtype=bool)
        reward = np.zeros(n, dtype=np.float64)
        for i, env in enumerate(self.envs):
            obs, r, term, trunc, info = env.step(applied[i].astype(self._act_dtypes[i], copy=False))
            self._steps[i] += 1
            self._obs[i] = self._flat(i, obs, f"step {int(self._steps[i])}")
            terminated[i] = bool(term)
            truncated[i] = bool(trunc) and not bool(term)
            success[i] = bool(info.get("success", False)) if isinstance(info, Mapping) else False
            reward[i] = float(r)
        self.terminated, self.truncated, self.success, self.reward = terminated, truncated, success, reward
        return self.observation(), terminated | truncated

    def close(self) -> None:
        """Close every environment (safe to call twice)."""
        envs, self.envs = self.envs, []
        for env in envs:
            env.close()

    def __enter__(self) -> GymVecEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
