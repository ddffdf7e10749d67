"""Minari datasets in and out, without jax (``minari.DataCollector`` needs it; we do not).

Writing (:func:`write_minari`)
------------------------------
Episodes become ``minari.data_collector.EpisodeBuffer`` objects and go through
``minari.create_dataset_from_buffers`` with an environment made by
``gymnasium.make(env_id, max_episode_steps=..., **env_kwargs)``, so the dataset records the
environment spec with its kwargs.  The dataset is built in a hidden staging directory inside
the datasets root and renamed into place only when complete: a failed write leaves nothing
behind, and an existing dataset id is never touched.

Mode labels (evaluation only) are kept where Minari keeps and returns them: each episode's
label as the per-episode metadata key ``mmgail_mode`` (HDF5 attributes of the episode group,
``MinariStorage.update_episode_metadata`` / ``get_episode_metadata``), the names as the
dataset-level metadata key ``mmgail_mode_names`` (``metadata.json``,
``MinariStorage.update_metadata`` / ``.metadata``).

Reading (:func:`read_minari`)
-----------------------------
``ref`` is a local dataset id (looked up under ``MINARI_DATASETS_PATH``, else
``~/.minari/datasets``; never downloaded) or a path to a dataset directory (the one that holds
``data/``) or to its ``data/`` directory.  Observations are flattened to one float64 row per
step: a Box observation in C order, a Dict of Boxes as the concatenation of its members in
sorted key order (the order Gymnasium keeps a Dict space in) or in the order of ``obs_keys``.

Every problem is one :class:`~common.demos.DemoFileError` line naming the dataset and, where it
applies, the episode, e.g. ``minari dataset 'maze3-v0': episode 3 has 2 steps, fewer than
min_length 5``.  Reading writes nothing.

gymnasium, minari and h5py are imported inside the functions; a missing one is a
:class:`DemoFileError` naming the ``mmgail[gymnasium]`` extra.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import shutil
import tempfile
import threading
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.atomic import fsync_dir
from common.config import minari_root
from common.demos import DemoFileError, frozen_copy

__all__ = [
    "RecordedDemos",
    "write_minari",
    "read_minari",
    "check_spaces",
    "env_from_dataset",
    "datasets_root",
    "MODE_KEY",
    "MODE_NAMES_KEY",
]

MODE_KEY = "mmgail_mode"
"""Per-episode metadata key of an episode's mode label."""
MODE_NAMES_KEY = "mmgail_mode_names"
"""Dataset-level metadata key of the mode names."""

_EXTRA_HINT = "install it with: pip install 'mmgail[gymnasium]'"
_STAGING_PREFIX = ".mmgail-staging-"
_ENV_LOCK = threading.Lock()  # guards the temporary MINARI_DATASETS_PATH switch in write_minari


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


def _one_line(text: object) -> str:
    s = " ".join(str(text).split())
    return s if len(s) <= 300 else s[:297] + "..."


def _exc_text(exc: BaseException) -> str:
    msg = _one_line(exc)
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


def _import(module: str, what: str):
    from common.gym_env import quiet_import
    try:
        return quiet_import(module)
    except ImportError as exc:
        raise DemoFileError(
            f"{what} needs the package '{module.split('.')[0]}' ({_exc_text(exc)}); {_EXTRA_HINT}"
        ) from None


def _imports(what: str):
    """(gymnasium, minari) with h5py present, or a one-line DemoFileError."""
    gym = _import("gymnasium", what)
    _import("h5py", what)
    minari = _import("minari", what)
    return gym, minari


def datasets_root() -> Path:
    """Minari's local datasets root (:func:`common.config.minari_root`)."""
    return minari_root()


def _local_dataset_ids(root: Path, limit: int = 200) -> list[str]:
    """Ids of the dataset directories (those holding ``data/``) under ``root``, read-only."""
    found: list[str] = []

    def walk(directory: Path, prefix: str, depth: int) -> None:
        if depth > 6 or len(found) >= limit:
            return
        try:
            entries = sorted(e for e in os.listdir(directory) if not e.startswith("."))
        except OSError:
            return
        for name in entries:
            sub = directory / name
            if not sub.is_dir():
                continue
            ident = f"{prefix}{name}"
            if (sub / "data").is_dir():
                found.append(ident)
            else:
                walk(sub, ident + "/", depth + 1)

    walk(root, "", 0)
    return found


def _describe_local(root: Path) -> str:
    ids = _local_dataset_ids(root)
    if not ids:
        return "none"
    shown = ", ".join(ids[:10])
    return shown if len(ids) <= 10 else f"{shown}, ... ({len(ids)} in all)"


def _valid_dataset_id(dataset_id: str) -> bool:
    try:
        from minari.dataset.minari_dataset import parse_dataset_id
    except ImportError:
        return False
    try:
        parse_dataset_id(dataset_id)
    except Exception:  # malformed, or no -vN (parse_dataset_id then fails on int(None))
        return False
    return True


def _check_int(name: str, value, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {value!r}")
    return int(value)


def _json_normal(obj, what: str):
    """``obj`` after a JSON round trip (tuples become lists), or a one-line DemoFileError."""
    try:
        return json.loads(json.dumps(obj, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise DemoFileError(f"{what} is not JSON-able ({_exc_text(exc)})") from None


def _space_layout(gym, obs_space, act_space, where: str):
    """(obs layout [(key|None, shape)], action shape) or a one-line DemoFileError."""
    Box, Dict = gym.spaces.Box, gym.spaces.Dict
    if not isinstance(act_space, Box):
        raise DemoFileError(f"{where}: action space is {type(act_space).__name__}, only Box is supported")
    if isinstance(obs_space, Box):
        layout = [(None, tuple(int(s) for s in obs_space.shape))]
    elif isinstance(obs_space, Dict):
        layout = []
        for key, sub in obs_space.spaces.items():
            if not isinstance(sub, Box):
                raise DemoFileError(
                    f"{where}: observation key {key!r} is a {type(sub).__name__} space, "
                    "only a Box or a Dict of Boxes is supported"
                )
            layout.append((str(key), tuple(int(s) for s in sub.shape)))
        if not layout:
            raise DemoFileError(f"{where}: observation space is an empty Dict")
    else:
        raise DemoFileError(
            f"{where}: observation space is {type(obs_space).__name__}, only a Box or a Dict of Boxes is supported"
        )
    return layout, tuple(int(s) for s in act_space.shape)


def _order_keys(layout, obs_keys, where: str):
    """The layout in flatten order: sorted keys, or the explicit ``obs_keys``."""
    if layout[0][0] is None:
        if obs_keys is not None:
            raise DemoFileError(f"{where}: obs_keys {list(obs_keys)!r} given, but the observation space is a Box")
        return layout
    shapes = dict(layout)
    if obs_keys is None:
        return [(k, shapes[k]) for k in sorted(shapes)]
    if isinstance(obs_keys, str):
        raise DemoFileError(f"{where}: obs_keys must be a sequence of key names, got the string {obs_keys!r}")
    keys = list(obs_keys)
    if not keys:
        raise DemoFileError(f"{where}: obs_keys is empty")
    for k in keys:
        if k not in shapes:
            raise DemoFileError(f"{where}: obs_keys names {k!r}, the observation keys are {', '.join(sorted(shapes))}")
    if len(set(keys)) != len(keys):
        raise DemoFileError(f"{where}: obs_keys {keys!r} repeats a key")
    return [(k, shapes[k]) for k in keys]


def _first_bad_row(arr: np.ndarray) -> int | None:
    flat = arr.reshape(arr.shape[0], -1) if arr.ndim else arr.reshape(1, 1)
    bad = np.flatnonzero(~np.all(np.isfinite(flat), axis=1))
    return int(bad[0]) if bad.size else None


# ---------------------------------------------------------------------------------------------
# The data read back
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RecordedDemos:
    """Episodes read from a Minari dataset, flattened and validated (arrays copied, read-only).

    Construction raises :class:`DemoFileError` (one line, naming ``source`` and the episode).
    """

    observations: tuple[np.ndarray, ...]
    """Episode i: (T_i + 1, obs_dim) float64, flattened (see the module docstring)."""
    actions: tuple[np.ndarray, ...]
    """Episode i: (T_i, act_dim) float64."""
    terminations: tuple[np.ndarray, ...]
    """Episode i: (T_i,) bool."""
    truncations: tuple[np.ndarray, ...]
    """Episode i: (T_i,) bool."""
    env_id: str | None
    """The recorded environment id, None when the dataset has no environment spec."""
    env_kwargs: dict
    """The recorded environment kwargs (JSON-able)."""
    max_episode_steps: int | None
    obs_keys: tuple[str, ...] | None
    """The Dict keys in flatten order; None for a Box observation."""
    obs_shape_info: tuple[tuple[str | None, tuple[int, ...]], ...]
    """(key, per-step shape) of each flattened member in order; key None for a Box."""
    modes: np.ndarray | None
    """(N,) int64 mode labels (evaluation only)."""
    mode_names: tuple[str, ...] | None
    source: str
    """The dataset id or path, for messages."""

    def _fail(self, msg: str) -> DemoFileError:
        return DemoFileError(f"minari dataset '{self.source}': {msg}")

    def __post_init__(self) -> None:
        if not isinstance(self.source, str):
            raise DemoFileError(f"RecordedDemos.source must be a str, got {type(self.source).__name__}")
        seqs = {}
        for name in ("observations", "actions", "terminations", "truncations"):
            v = getattr(self, name)
            if isinstance(v, np.ndarray) or not isinstance(v, (tuple, list)):
                raise self._fail(f"{name} must be a tuple of per-episode arrays")
            seqs[name] = list(v)
        n = len(seqs["observations"])
        if n == 0:
            raise self._fail("has no episodes")
        for name, v in seqs.items():
            if len(v) != n:
                raise self._fail(f"{name} has {len(v)} episodes, observations has {n}")

        # shapes: check the flatten layout first so the dimension errors name it
        info = tuple((None if k is None else str(k), tuple(int(s) for s in shp)) for k, shp in self.obs_shape_info)
        if not info:
            raise self._fail("obs_shape_info is empty")
        obs_dim = int(sum(math.prod(shp) for _, shp in info))
        keys = None if self.obs_keys is None else tuple(self.obs_keys)
        if keys is None:
            if len(info) != 1 or info[0][0] is not None:
                raise self._fail("obs_keys is None (a Box observation) but obs_shape_info names Dict keys")
        elif keys != tuple(k for k, _ in info):
            raise self._fail(f"obs_keys {list(keys)!r} disagree with obs_shape_info {[k for k, _ in info]!r}")
        object.__setattr__(self, "obs_shape_info", info)
        object.__setattr__(self, "obs_keys", keys)

        obs_out, act_out, term_out, trunc_out = [], [], [], []
        act_dim = None
        for i in range(n):
            o = np.asarray(seqs["observations"][i])
            a = np.asarray(seqs["actions"][i])
            if o.dtype.kind not in "fiu" or o.ndim != 2 or o.shape[1] != obs_dim:
                raise self._fail(f"episode {i}: observations must be numeric (T + 1, {obs_dim}), got {o.dtype} {o.shape}")
            T = o.shape[0] - 1
            if T < 1:
                raise self._fail(f"episode {i} has {max(T, 0)} steps, needs at least 1")
            if a.dtype.kind not in "fiu" or a.ndim != 2 or a.shape[0] != T or a.shape[1] < 1:
                raise self._fail(f"episode {i}: actions must be numeric ({T}, act_dim), got {a.dtype} {a.shape}")
            if act_dim is None:
                act_dim = a.shape[1]
            elif a.shape[1] != act_dim:
                raise self._fail(f"episode {i}: actions have {a.shape[1]} values per step, episode 0 has {act_dim}")
            bad = _first_bad_row(o)
            if bad is not None:
                raise self._fail(f"episode {i}, step {bad}: non-finite observation")
            bad = _first_bad_row(a)
            if bad is not None:
                raise self._fail(f"episode {i}, step {bad}: non-finite action")
            obs_out.append(frozen_copy(o, np.float64))
            act_out.append(frozen_copy(a, np.float64))
            for name, out in (("terminations", term_out), ("truncations", trunc_out)):
                f = np.asarray(seqs[name][i])
                if f.shape != (T,) or f.dtype.kind not in "biu":
                    raise self._fail(f"episode {i}: {name} must be ({T},) booleans, got {f.dtype} {f.shape}")
                out.append(frozen_copy(f, bool))
        object.__setattr__(self, "observations", tuple(obs_out))
        object.__setattr__(self, "actions", tuple(act_out))
        object.__setattr__(self, "terminations", tuple(term_out))
        object.__setattr__(self, "truncations", tuple(trunc_out))

        if self.env_id is not None and (not isinstance(self.env_id, str) or not self.env_id):
            raise self._fail(f"env_id must be a non-empty str or None, got {self.env_id!r}")
        if not isinstance(self.env_kwargs, Mapping):
            raise self._fail(f"env_kwargs must be a dict, got {type(self.env_kwargs).__name__}")
        object.__setattr__(self, "env_kwargs", dict(self.env_kwargs))
        mes = self.max_episode_steps
        if mes is not None and (isinstance(mes, bool) or not isinstance(mes, numbers.Integral) or mes < 1):
            raise self._fail(f"max_episode_steps must be an integer >= 1 or None, got {mes!r}")
        object.__setattr__(self, "max_episode_steps", None if mes is None else int(mes))

        if self.mode_names is not None:
            if isinstance(self.mode_names, str):
                raise self._fail("mode_names must be a sequence of str, got a single str")
            names = tuple(self.mode_names)
            if not names or not all(isinstance(s, str) for s in names):
                raise self._fail(f"mode_names must be a non-empty sequence of str, got {list(names)!r}")
            object.__setattr__(self, "mode_names", names)
        if self.modes is not None:
            modes = np.asarray(self.modes)
            if modes.shape != (n,) or (modes.size and modes.dtype.kind not in "iu"):
                raise self._fail(f"modes must be ({n},) integers, got {modes.dtype} {modes.shape}")
            if modes.size and modes.min() < 0:
                bad = int(np.flatnonzero(modes < 0)[0])
                raise self._fail(f"episode {bad} has negative mode label {int(modes[bad])}")
            if self.mode_names is not None and modes.size and modes.max() >= len(self.mode_names):
                bad = int(np.flatnonzero(modes >= len(self.mode_names))[0])
                raise self._fail(
                    f"episode {bad} has mode label {int(modes[bad])}, mode_names has {len(self.mode_names)} names"
                )
            object.__setattr__(self, "modes", frozen_copy(modes, np.int64))

    @property
    def num_episodes(self) -> int:
        return len(self.observations)

    def __len__(self) -> int:
        return self.num_episodes

    @property
    def obs_dim(self) -> int:
        return int(self.observations[0].shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions[0].shape[1])

    @property
    def lengths(self) -> np.ndarray:
        """(N,) number of steps (actions) T_i per episode."""
        return np.array([a.shape[0] for a in self.actions], dtype=np.int64)


def check_spaces(rec: RecordedDemos, *, obs_dim: int, act_dim: int, where: str) -> None:
    """One-line DemoFileError unless ``rec``'s flattened dims are the environment's.

    ``where`` names the environment, e.g. ``gym:Pendulum-v1``.
    """
    if not isinstance(rec, RecordedDemos):
        raise TypeError(f"check_spaces needs RecordedDemos, got {type(rec).__name__}")
    if rec.obs_dim != obs_dim:
        raise DemoFileError(
            f"minari dataset '{rec.source}': observations have {rec.obs_dim} values per step, "
            f"the environment {where} gives {obs_dim}"
        )
    if rec.act_dim != act_dim:
        raise DemoFileError(
            f"minari dataset '{rec.source}': actions have {rec.act_dim} values per step, "
            f"the environment {where} takes {act_dim}"
        )


def env_from_dataset(rec: RecordedDemos) -> tuple[str, dict, int | None]:
    """(env_id, env_kwargs, max_episode_steps) the dataset recorded, or a DemoFileError."""
    if not isinstance(rec, RecordedDemos):
        raise TypeError(f"env_from_dataset needs RecordedDemos, got {type(rec).__name__}")
    if rec.env_id is None:
        raise DemoFileError(f"minari dataset '{rec.source}': records no environment spec (env_spec)")
    return rec.env_id, json.loads(json.dumps(rec.env_kwargs)), rec.max_episode_steps


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------


def _field(ep, name: str, default=None):
    if isinstance(ep, Mapping):
        return ep.get(name, default)
    return getattr(ep, name, default)


def _episode_buffer(EpisodeBuffer, ep, i: int, layout, act_shape, where: str):
    """(EpisodeBuffer, mode or None) for episode ``i``, checked against the spaces."""
    obs = _field(ep, "observations")
    acts = _field(ep, "actions")
    if obs is None or acts is None:
        raise DemoFileError(f"{where}: episode {i} has no observations or no actions")
    a = np.asarray(acts)
    if a.dtype.kind not in "fiu" or a.ndim < 1 or a.shape[1:] != act_shape:
        raise DemoFileError(f"{where}: episode {i}: actions must be numeric (T, {', '.join(map(str, act_shape))}), "
                            f"got {a.dtype} {a.shape}")
    T = a.shape[0]
    if T < 1:
        raise DemoFileError(f"{where}: episode {i} has 0 steps")
    if layout[0][0] is None:
        o = np.asarray(obs)
        shape = layout[0][1]
        if isinstance(obs, Mapping) or o.dtype.kind not in "fiu" or o.shape != (T + 1, *shape):
            raise DemoFileError(f"{where}: episode {i}: observations must be numeric {(T + 1, *shape)}, "
                                f"got {'a dict' if isinstance(obs, Mapping) else f'{o.dtype} {o.shape}'}")
        bad = _first_bad_row(o)
        if bad is not None:
            raise DemoFileError(f"{where}: episode {i}, step {bad}: non-finite observation")
        obs_buf = np.ascontiguousarray(o)
    else:
        if not isinstance(obs, Mapping):
            raise DemoFileError(f"{where}: episode {i}: observations must be a dict of arrays (Dict space)")
        want = dict(layout)
        if set(obs) != set(want):
            raise DemoFileError(f"{where}: episode {i}: observation keys {sorted(map(str, obs))} "
                                f"differ from the space's {sorted(want)}")
        obs_buf = {}
        for key in sorted(want):
            o = np.asarray(obs[key])
            if o.dtype.kind not in "fiu" or o.shape != (T + 1, *want[key]):
                raise DemoFileError(f"{where}: episode {i}: observations[{key!r}] must be numeric "
                                    f"{(T + 1, *want[key])}, got {o.dtype} {o.shape}")
            bad = _first_bad_row(o)
            if bad is not None:
                raise DemoFileError(f"{where}: episode {i}, step {bad}: non-finite observation ({key!r})")
            obs_buf[key] = np.ascontiguousarray(o)
    bad = _first_bad_row(a)
    if bad is not None:
        raise DemoFileError(f"{where}: episode {i}, step {bad}: non-finite action")

    flags = {}
    for name, kind in (("rewards", "fiub"), ("terminations", "biu"), ("truncations", "biu")):
        v = _field(ep, name)
        if v is None:
            raise DemoFileError(f"{where}: episode {i} has no {name}")
        arr = np.asarray(v)
        if arr.shape != (T,) or arr.dtype.kind not in kind:
            raise DemoFileError(f"{where}: episode {i}: {name} must have shape ({T},), got {arr.dtype} {arr.shape}")
        flags[name] = arr.astype(np.float64 if name == "rewards" else bool)
    seed = _field(ep, "seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, numbers.Integral)):
        raise DemoFileError(f"{where}: episode {i}: seed must be an int or None, got {seed!r}")
    mode = _field(ep, "mode")
    if mode is not None and (isinstance(mode, bool) or not isinstance(mode, numbers.Integral) or mode < 0):
        raise DemoFileError(f"{where}: episode {i}: mode must be an int >= 0 or None, got {mode!r}")
    buf = EpisodeBuffer(
        id=None,
        seed=None if seed is None else int(seed),
        observations=obs_buf,
        actions=np.ascontiguousarray(a),
        rewards=flags["rewards"],
        terminations=flags["terminations"],
        truncations=flags["truncations"],
    )
    return buf, None if mode is None else int(mode)


def _fsync_tree(directory: Path) -> None:
    for dirpath, _dirs, files in os.walk(directory):
        for name in files:
            try:
                fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            except OSError:
                continue
            try:
                os.fsync(fd)
            except OSError:
                pass
            finally:
                os.close(fd)
        fsync_dir(Path(dirpath))


def check_new_dataset_id(dataset_id: str) -> Path:
    """Where a new local dataset ``dataset_id`` would go; a one-line DemoFileError when the id is
    malformed or taken (nothing is written)."""
    where = f"minari dataset '{dataset_id}'"
    if not isinstance(dataset_id, str) or not _valid_dataset_id(dataset_id):
        raise DemoFileError(f"{where}: malformed dataset id, expected (namespace/)name-vN, e.g. 'mmgail/maze3-v0'")
    target = datasets_root() / dataset_id
    if os.path.lexists(target):
        raise DemoFileError(f"{where}: already exists at {target}; refusing to overwrite it (pick a new version -vN)")
    return target


def write_minari(
    dataset_id: str,
    episodes: Sequence,
    *,
    env_id: str,
    env_kwargs: dict,
    max_episode_steps: int,
    mode_names: Sequence[str] | None,
    algorithm_name: str,
    description: str,
    register: str | None = None,
) -> Path:
    """Write ``episodes`` as the local Minari dataset ``dataset_id``; returns its directory.

    An episode is any object (or mapping) with ``observations`` ((T + 1, ...) array, or a dict
    of them for a Dict space), ``actions`` (T, ...), ``rewards``, ``terminations``,
    ``truncations`` (T,), and optionally ``seed`` and ``mode`` (int label; all or none).
    ``register`` names a module to import and pass to ``gymnasium.register_envs`` first
    (e.g. ``"gymnasium_robotics"``).  Refuses an id that exists; leaves nothing behind on failure.
    """
    where = f"minari dataset '{dataset_id}'"
    gym, minari = _imports(f"writing {where}")
    from minari.data_collector import EpisodeBuffer

    if not isinstance(dataset_id, str) or not _valid_dataset_id(dataset_id):
        raise DemoFileError(f"{where}: malformed dataset id, expected (namespace/)name-vN, e.g. 'mmgail/maze3-v0'")
    if not isinstance(env_id, str) or not env_id:
        raise DemoFileError(f"{where}: env_id must be a non-empty str, got {env_id!r}")
    if not isinstance(env_kwargs, Mapping):
        raise DemoFileError(f"{where}: env_kwargs must be a dict, got {type(env_kwargs).__name__}")
    kwargs = _json_normal(dict(env_kwargs), f"{where}: env_kwargs")
    try:
        steps = _check_int("max_episode_steps", max_episode_steps, 1)
    except ValueError as exc:
        raise DemoFileError(f"{where}: {exc}") from None
    for name, v in (("algorithm_name", algorithm_name), ("description", description)):
        if not isinstance(v, str):
            raise DemoFileError(f"{where}: {name} must be a str, got {type(v).__name__}")
    names = None
    if mode_names is not None:
        if isinstance(mode_names, str):
            raise DemoFileError(f"{where}: mode_names must be a sequence of str, got the string {mode_names!r}")
        names = list(mode_names)
        if not names or not all(isinstance(s, str) for s in names):
            raise DemoFileError(f"{where}: mode_names must be a non-empty sequence of str, got {names!r}")
    if isinstance(episodes, (str, bytes, Mapping)) or not isinstance(episodes, Sequence):
        raise DemoFileError(f"{where}: episodes must be a sequence of episodes, got {type(episodes).__name__}")
    if len(episodes) == 0:
        raise DemoFileError(f"{where}: no episodes to write")

    target = check_new_dataset_id(dataset_id)
    root = datasets_root()

    if register is not None:
        module = _import(register, f"writing {where} (register={register!r})")
        try:
            gym.register_envs(module)
        except Exception as exc:
            raise DemoFileError(f"{where}: gymnasium.register_envs({register}) failed ({_exc_text(exc)})") from None
    try:
        env = gym.make(env_id, max_episode_steps=steps, **kwargs)
    except Exception as exc:
        raise DemoFileError(f"{where}: cannot make environment {env_id!r} ({_exc_text(exc)})") from None

    staging = None
    try:
        layout, act_shape = _space_layout(gym, env.observation_space, env.action_space, where)
        buffers, modes = [], []
        for i, ep in enumerate(episodes):
            buf, mode = _episode_buffer(EpisodeBuffer, ep, i, layout, act_shape, where)
            buffers.append(buf)
            modes.append(mode)
        have = [m is not None for m in modes]
        if any(have) and not all(have):
            bad = have.index(False)
            raise DemoFileError(f"{where}: episode {bad} has no mode label, episode {have.index(True)} has one")
        if not any(have):
            modes = None
            if names is not None:
                raise DemoFileError(f"{where}: mode_names given but the episodes carry no mode labels")
        elif names is not None:
            over = [i for i, m in enumerate(modes) if m >= len(names)]
            if over:
                raise DemoFileError(f"{where}: episode {over[0]} has mode label {modes[over[0]]}, "
                                    f"mode_names has {len(names)} names")

        root.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=_STAGING_PREFIX, dir=root))
        with _ENV_LOCK:
            saved = os.environ.get("MINARI_DATASETS_PATH")
            os.environ["MINARI_DATASETS_PATH"] = str(staging)
            try:
                with warnings.catch_warnings():
                    # author / author_email / code_permalink / eval_env "is None" reminders
                    warnings.filterwarnings("ignore", category=UserWarning, module=r"minari(\.|$)")
                    dataset = minari.create_dataset_from_buffers(
                        dataset_id,
                        buffers,
                        env=env,
                        algorithm_name=algorithm_name,
                        description=description,
                    )
                    storage = dataset.storage
                    if modes is not None:
                        storage.update_episode_metadata([{MODE_KEY: int(m)} for m in modes], range(len(modes)))
                    if names is not None:
                        storage.update_metadata({MODE_NAMES_KEY: names})
            finally:
                if saved is None:
                    os.environ.pop("MINARI_DATASETS_PATH", None)
                else:
                    os.environ["MINARI_DATASETS_PATH"] = saved
        built = staging / dataset_id
        if not (built / "data").is_dir():
            raise DemoFileError(f"{where}: minari wrote no data directory under {built}")
        _fsync_tree(built)

        namespace = dataset_id.rsplit("/", 1)[0] if "/" in dataset_id else None
        if namespace is not None:
            from minari.namespace import create_namespace, list_local_namespaces

            if namespace not in list_local_namespaces():
                create_namespace(namespace)
        target.parent.mkdir(parents=True, exist_ok=True)
        if os.path.lexists(target):
            raise DemoFileError(f"{where}: already exists at {target}; refusing to overwrite it")
        os.rename(built, target)
        fsync_dir(target.parent)
    except DemoFileError:
        raise
    except Exception as exc:
        raise DemoFileError(f"{where}: writing failed ({_exc_text(exc)})") from None
    finally:
        env.close()
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
    return target


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


def _resolve(ref: str) -> tuple[Path, str]:
    """(data directory, label for messages) of a dataset id or path, or a DemoFileError."""
    root = datasets_root()
    is_id = _valid_dataset_id(ref) and not os.path.isabs(ref)
    if is_id and (root / ref / "data").is_dir():
        return root / ref / "data", ref
    path = Path(os.path.expanduser(ref))
    if os.path.exists(path):
        if not path.is_dir():
            raise DemoFileError(f"minari dataset '{ref}': is a file, expected a dataset directory (the one holding data/)")
        if (path / "data").is_dir():
            return path / "data", ref
        if path.name == "data" and (path / "metadata.json").is_file():
            return path, ref
        raise DemoFileError(f"minari dataset '{ref}': not a Minari dataset directory (no data/ folder in it)")
    if is_id:
        raise DemoFileError(f"minari dataset '{ref}' not found under {root} (local datasets: {_describe_local(root)})")
    raise DemoFileError(
        f"minari dataset '{ref}' not found: not a local dataset id under {root} and no such directory"
    )


def read_minari(ref: str, *, min_length: int = 2, obs_keys: Sequence[str] | None = None) -> RecordedDemos:
    """Read a local Minari dataset (id or directory) into validated :class:`RecordedDemos`.

    Every episode needs at least ``min_length`` steps (actions).  Offline; writes nothing.
    """
    if not isinstance(ref, (str, os.PathLike)):
        raise TypeError(f"read_minari needs a dataset id or path, got {type(ref).__name__}")
    ref = os.fspath(ref)
    need = _check_int("min_length", min_length, 1)
    gym, minari = _imports(f"reading minari dataset '{ref}'")
    data_path, label = _resolve(ref)
    where = f"minari dataset '{label}'"

    if not (data_path / "metadata.json").is_file():
        raise DemoFileError(f"{where}: not a Minari dataset (no {data_path / 'metadata.json'})")
    try:
        with open(data_path / "metadata.json", encoding="utf-8") as fh:
            raw_meta = json.load(fh)
        if not isinstance(raw_meta, dict):
            raise ValueError("metadata.json is not a JSON object")
    except (OSError, ValueError) as exc:
        raise DemoFileError(f"{where}: not a Minari dataset, unreadable metadata.json ({_exc_text(exc)})") from None
    main_file = data_path / "main_data.hdf5"
    if raw_meta.get("data_format", "hdf5") == "hdf5" and main_file.is_file():
        h5py = _import("h5py", f"reading {where}")
        try:
            is_hdf5 = bool(h5py.is_hdf5(main_file))
        except Exception:
            is_hdf5 = False
        if not is_hdf5:
            raise DemoFileError(f"{where}: {main_file} is not an HDF5 file (corrupt or truncated)")
        try:
            with h5py.File(main_file, "r"):
                pass
        except Exception as exc:
            raise DemoFileError(f"{where}: {main_file} cannot be opened, corrupt HDF5 ({_exc_text(exc)})") from None
    try:
        dataset = minari.MinariDataset(str(data_path))
        storage = dataset.storage
        obs_space, act_space = dataset.observation_space, dataset.action_space
        n = int(dataset.total_episodes)
    except Exception as exc:
        raise DemoFileError(f"{where}: not a readable Minari dataset ({_exc_text(exc)})") from None

    layout, act_shape = _space_layout(gym, obs_space, act_space, where)
    order = _order_keys(layout, obs_keys, where)
    if n == 0:
        raise DemoFileError(f"{where}: has no episodes")

    observations, actions, terms, truncs = [], [], [], []
    indices = [int(k) for k in dataset.episode_indices]
    it = iter(storage.get_episodes(indices))
    try:
        for i in indices:
            try:
                ep = next(it)
            except StopIteration:
                raise DemoFileError(f"{where}: episode {i} is missing") from None
            except Exception as exc:
                raise DemoFileError(f"{where}: episode {i} cannot be read, corrupt HDF5? ({_exc_text(exc)})") from None
            a = np.asarray(ep["actions"])
            T = int(a.shape[0]) if a.ndim else 0
            if T < need:
                raise DemoFileError(f"{where}: episode {i} has {T} steps, fewer than min_length {need}")
            if a.dtype.kind not in "fiu" or a.shape[1:] != act_shape:
                raise DemoFileError(f"{where}: episode {i}: actions are {a.dtype} {a.shape}, the action space has shape {act_shape}")
            obs = ep["observations"]
            parts = []
            for key, shape in order:
                o = obs if key is None else (obs.get(key) if isinstance(obs, Mapping) else None)
                if o is None:
                    raise DemoFileError(f"{where}: episode {i}: observation key {key!r} is missing")
                o = np.asarray(o)
                if o.dtype.kind not in "fiu" or o.shape != (T + 1, *shape):
                    name = "observations" if key is None else f"observations[{key!r}]"
                    raise DemoFileError(f"{where}: episode {i}: {name} are {o.dtype} {o.shape}, expected {(T + 1, *shape)}")
                parts.append(o.reshape(T + 1, -1).astype(np.float64))
            flat = np.concatenate(parts, axis=1) if len(parts) > 1 else parts[0]
            bad = _first_bad_row(flat)
            if bad is not None:
                raise DemoFileError(f"{where}: episode {i}, step {bad}: non-finite observation")
            a = a.reshape(T, -1).astype(np.float64)
            bad = _first_bad_row(a)
            if bad is not None:
                raise DemoFileError(f"{where}: episode {i}, step {bad}: non-finite action")
            observations.append(flat)
            actions.append(a)
            for name, out in (("terminations", terms), ("truncations", truncs)):
                f = np.asarray(ep[name])
                if f.shape != (T,):
                    raise DemoFileError(f"{where}: episode {i}: {name} have shape {f.shape}, expected ({T},)")
                out.append(f.astype(bool))
    finally:
        close = getattr(it, "close", None)  # a generator holds the HDF5 file open until closed
        if close is not None:
            close()

    # mode labels (evaluation only)
    try:
        metas = list(storage.get_episode_metadata(indices))
    except Exception as exc:
        raise DemoFileError(f"{where}: episode metadata cannot be read ({_exc_text(exc)})") from None
    labels = [m.get(MODE_KEY) for m in metas]
    modes = None
    if any(v is not None for v in labels):
        missing = [indices[k] for k, v in enumerate(labels) if v is None]
        if missing:
            raise DemoFileError(f"{where}: episode {missing[0]} has no '{MODE_KEY}' label while others have one")
        for k, v in enumerate(labels):
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (numbers.Integral, np.integer)) or int(v) < 0:
                raise DemoFileError(f"{where}: episode {indices[k]}: '{MODE_KEY}' is {v!r}, expected an int >= 0")
        modes = np.array([int(v) for v in labels], dtype=np.int64)
    mode_names = raw_meta.get(MODE_NAMES_KEY)
    if mode_names is not None:
        if not isinstance(mode_names, list) or not mode_names or not all(isinstance(s, str) for s in mode_names):
            raise DemoFileError(f"{where}: metadata '{MODE_NAMES_KEY}' is {mode_names!r}, expected a list of str")
        mode_names = tuple(mode_names)

    env_spec = dataset.env_spec
    if env_spec is None:
        env_id, env_kwargs, mes = None, {}, None
    else:
        env_id = env_spec.id
        env_kwargs = _json_normal(dict(env_spec.kwargs or {}), f"{where}: env_spec kwargs")
        mes = env_spec.max_episode_steps

    return RecordedDemos(
        observations=tuple(observations),
        actions=tuple(actions),
        terminations=tuple(terms),
        truncations=tuple(truncs),
        env_id=env_id,
        env_kwargs=env_kwargs,
        max_episode_steps=mes,
        obs_keys=None if order[0][0] is None else tuple(k for k, _ in order),
        obs_shape_info=tuple(order),
        modes=modes,
        mode_names=mode_names,
        source=label,
    )
