"""Expert demonstration sets: validation and ``.npz`` files of point trajectories.

An expert set is a list of ragged trajectories of points in R^d.  Trajectory i has L_i points
p_0 .. p_{L_i-1} and L_i - 1 actions; when no actions are stored the action at t is the
displacement p_{t+1} - p_t. A set recorded in an environment whose state is not a position
history (a Gymnasium task) also holds each trajectory's L_i observations; its states are those
observations, its actions are required and may have another dimension than the positions.

File format (``.npz``, read with ``numpy.load(path, allow_pickle=False)``)
--------------------------------------------------------------------------
``positions``   float or integer array (N_total, d): all trajectories' points, concatenated in
                order.  Required.
``lengths``     integer array (N,): number of points of each trajectory; must sum to N_total.
``offsets``     integer array (N+1,): alternative to ``lengths``; starts at 0, never decreases,
                ends at N_total; trajectory i is ``positions[offsets[i]:offsets[i+1]]``.
                One of ``lengths``/``offsets`` is required (if both are given they must agree).
``actions``     optional float array (N_total - N, d): each trajectory's L_i - 1 actions,
                concatenated in the same order as the positions.
``modes``       optional integer array (N,): a mode label per trajectory (evaluation only).
``mode_names``  optional string array: a name per mode label.
``env``         optional string: the task the data came from (informational; default ``"custom"``).

Other keys are ignored.  Every trajectory must be finite and have at least ``min_length``
points (the caller passes the encoder window + 1).  Problems raise :class:`DemoFileError`,
whose message names the file, the key and, where it applies, the trajectory index, e.g.
``demos.npz: key 'positions': trajectory 3 has 4 points, fewer than min_length 5``.
"""

from __future__ import annotations

import hashlib
import numbers
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.atomic import atomic_write

__all__ = [
    "ExpertSet",
    "DemoFileError",
    "DemoRuleError",
    "save_demos",
    "load_demos",
]

_DIGEST_VERSION = b"mmgail-expertset-v1"


class DemoFileError(ValueError):
    """A demonstration file that cannot be used (message names file, key and trajectory)."""


def frozen_copy(arr: np.ndarray, dtype) -> np.ndarray:
    """A private, read-only copy of ``arr`` as ``dtype``."""
    out = np.array(arr, dtype=dtype)  # always a private copy
    out.setflags(write=False)
    return out


class DemoRuleError(ValueError):
    """Data that breaks a rule of :class:`ExpertSet`: ``field`` names the part (positions,
    actions, observations, modes, mode_names, env, source) and ``reason`` says how, with the
    trajectory and time step where they apply. The rules are written once, here; the file
    loader builds an ExpertSet and reports its verdict under the file's key."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"ExpertSet.{field}: {reason}")
        self.field, self.reason = field, reason


def _trajectories(field: str, value, what: str) -> list[np.ndarray]:
    if isinstance(value, np.ndarray) or not isinstance(value, (tuple, list)):
        raise DemoRuleError(field, f"must be a tuple of {what} arrays")
    return [np.asarray(v) for v in value]


def _finite(field: str, i: int, arr: np.ndarray) -> None:
    bad = np.flatnonzero(~np.all(np.isfinite(arr.reshape(len(arr), -1)), axis=1))
    if bad.size:
        raise DemoRuleError(field, f"trajectory {i}, time step {int(bad[0])}: non-finite value (NaN or inf)")


def _check_positions(value) -> tuple[np.ndarray, ...]:
    arrs = _trajectories("positions", value, "(L_i, d)")
    if not arrs:
        raise DemoRuleError("positions", "needs at least one trajectory")
    out: list[np.ndarray] = []
    for i, arr in enumerate(arrs):
        if arr.dtype.kind not in "fiu":
            raise DemoRuleError("positions", f"trajectory {i} is not numeric ({arr.dtype})")
        if arr.ndim != 2 or arr.shape[1] < 1:
            raise DemoRuleError("positions", f"trajectory {i} must be 2-D (L, d), got shape {arr.shape}")
        if out and arr.shape[1] != out[0].shape[1]:
            raise DemoRuleError("positions", f"trajectory {i} has dimension {arr.shape[1]}, trajectory 0 has "
                                             f"{out[0].shape[1]}")
        if arr.shape[0] < 2:
            raise DemoRuleError("positions", f"trajectory {i} has {arr.shape[0]} points, needs at least 2")
        _finite("positions", i, arr)
        out.append(frozen_copy(arr, np.float64))
    return tuple(out)


def _check_observations(value, positions) -> tuple[np.ndarray, ...]:
    arrs = _trajectories("observations", value, "(L_i, obs_dim)")
    if len(arrs) != len(positions):
        raise DemoRuleError("observations", f"{len(arrs)} trajectories, positions has {len(positions)}")
    width = arrs[0].shape[1] if arrs[0].ndim == 2 else -1
    out = []
    for i, (arr, p) in enumerate(zip(arrs, positions)):
        if arr.dtype.kind not in "fiu" or arr.shape != (p.shape[0], width) or width < 1:
            raise DemoRuleError("observations", f"trajectory {i} must be numeric with shape ({p.shape[0]}, obs_dim), "
                                                f"got {arr.dtype} {arr.shape}")
        _finite("observations", i, arr)
        out.append(frozen_copy(arr, np.float64))
    return tuple(out)


def _check_actions(value, positions, displacement_dim: bool) -> tuple[np.ndarray, ...]:
    """Actions of the positions' dimension, or (an environment's, ``displacement_dim`` False) of
    any width, the same for every trajectory."""
    arrs = _trajectories("actions", value, "(L_i - 1, d)")
    if len(arrs) != len(positions):
        raise DemoRuleError("actions", f"{len(arrs)} trajectories, positions has {len(positions)}")
    act_dim = positions[0].shape[1]
    if not displacement_dim:
        act_dim = arrs[0].shape[1] if arrs[0].ndim == 2 and arrs[0].shape[1] >= 1 else -1
    out = []
    for i, (arr, p) in enumerate(zip(arrs, positions)):
        expected = (p.shape[0] - 1, act_dim)
        if arr.dtype.kind not in "fiu" or arr.shape != expected:
            raise DemoRuleError("actions", f"trajectory {i} must be numeric with shape {expected}, "
                                           f"got {arr.dtype} {arr.shape}")
        _finite("actions", i, arr)
        out.append(frozen_copy(arr, np.float64))
    return tuple(out)


def _check_mode_names(value) -> tuple[str, ...]:
    names = tuple(value)
    if not names or not all(isinstance(n, str) for n in names):
        raise DemoRuleError("mode_names", "must be a non-empty sequence of str")
    return names


def _check_modes(value, n: int, names) -> np.ndarray:
    modes = np.asarray(value)
    if modes.dtype.kind not in "iu" or modes.ndim != 1:
        raise DemoRuleError("modes", f"must be a 1-D integer array, got {modes.dtype} {modes.shape}")
    if len(modes) != n:
        raise DemoRuleError("modes", f"has {len(modes)} entries, expected one per trajectory ({n})")
    if modes.size and modes.min() < 0:
        bad = int(np.flatnonzero(modes < 0)[0])
        raise DemoRuleError("modes", f"trajectory {bad} has negative label {int(modes[bad])}")
    if names is not None and modes.size and modes.max() >= len(names):
        bad = int(np.flatnonzero(modes >= len(names))[0])
        raise DemoRuleError("modes", f"trajectory {bad} has label {int(modes[bad])}, but mode_names has "
                                     f"{len(names)} names")
    return frozen_copy(modes, np.int64)


@dataclass(frozen=True, eq=False)
class ExpertSet:
    """Ragged expert trajectories plus optional actions and mode labels (validated).

    Arrays are copied and made read-only on construction.  Compare sets with :meth:`digest`.
    """

    positions: tuple[np.ndarray, ...]
    """Trajectory i: (L_i, d) float64 points, L_i >= 2."""
    actions: tuple[np.ndarray, ...] | None
    """Trajectory i: (L_i - 1, d) actions as the environment applies them; None -> displacements."""
    modes: np.ndarray | None
    """(N,) int mode labels, for evaluation only."""
    mode_names: tuple[str, ...] | None
    """Name of each mode label."""
    env: str
    """The task the data came from (any non-empty string; ``"custom"`` for a user's points)."""
    source: str
    """Where the data came from (a file path or ``generated:...``), for messages."""
    observations: tuple[np.ndarray, ...] | None = None
    """Trajectory i: (L_i, obs_dim) float64 observations, where the state is not a position
    history (then ``actions`` are required); None -> states are position histories."""

    def __post_init__(self) -> None:
        positions = _check_positions(self.positions)
        object.__setattr__(self, "positions", positions)
        if self.observations is not None:
            if self.actions is None:
                raise DemoRuleError("actions", "required when observations are given")
            object.__setattr__(self, "observations", _check_observations(self.observations, positions))
        if self.actions is not None:
            object.__setattr__(self, "actions", _check_actions(self.actions, positions, self.observations is None))
        if self.mode_names is not None:
            object.__setattr__(self, "mode_names", _check_mode_names(self.mode_names))
        if self.modes is not None:
            object.__setattr__(self, "modes", _check_modes(self.modes, len(positions), self.mode_names))
        if not isinstance(self.env, str) or not self.env:
            raise DemoRuleError("env", f"must be a non-empty string, got {self.env!r}")
        if not isinstance(self.source, str):
            raise DemoRuleError("source", f"must be a str, got {type(self.source).__name__}")

    # -- sizes -------------------------------------------------------------------------------

    @property
    def num_trajectories(self) -> int:
        return len(self.positions)

    @property
    def dim(self) -> int:
        return int(self.positions[0].shape[1])

    @property
    def lengths(self) -> np.ndarray:
        """(N,) number of points per trajectory."""
        return np.array([p.shape[0] for p in self.positions], dtype=np.int64)

    def __len__(self) -> int:
        return self.num_trajectories

    # -- data views --------------------------------------------------------------------------

    @property
    def act_dim(self) -> int:
        return int(self.action_arrays()[0].shape[1])

    def action_arrays(self) -> tuple[np.ndarray, ...]:
        """Per-trajectory (L_i - 1, d) actions: the stored ones, or displacements."""
        if self.actions is not None:
            return self.actions
        return tuple(np.diff(p, axis=0) for p in self.positions)

    def states(self, i: int, history: int = 5) -> np.ndarray:
        """States s_0 .. s_{L_i-2} of trajectory i as (L_i - 1, history * d) float32.

        s_t is p_{t-history+1} .. p_t flattened oldest -> newest, with indices before 0
        replaced by p_0 -- the same layout :class:`~common.envs.KinematicVecEnv` observes. A set
        with observations returns its observations o_0 .. o_{L_i-2} instead (``history`` is 1 there).
        """
        if isinstance(history, bool) or not isinstance(history, numbers.Integral) or history < 1:
            raise ValueError(f"history must be an integer >= 1, got {history!r}")
        if self.observations is not None:
            if history != 1:
                raise ValueError(f"history={history}: a set with observations has states of one step")
            return self.observations[i][:-1].astype(np.float32)
        p = self.positions[i]
        steps = p.shape[0] - 1
        idx = np.arange(steps)[:, None] + np.arange(1 - history, 1)[None, :]
        idx = np.maximum(idx, 0)
        return p[idx].reshape(steps, history * p.shape[1]).astype(np.float32)

    def subset(self, idx) -> ExpertSet:
        """The trajectories selected by ``idx`` (indices, a bool mask, or a slice), in that order."""
        chosen = np.arange(self.num_trajectories)[idx]
        chosen = np.atleast_1d(chosen)
        if chosen.size == 0:
            raise ValueError("subset: selects no trajectories")
        picks = [int(k) for k in chosen]
        return ExpertSet(
            positions=tuple(self.positions[k] for k in picks),
            actions=None if self.actions is None else tuple(self.actions[k] for k in picks),
            modes=None if self.modes is None else self.modes[chosen],
            mode_names=self.mode_names,
            env=self.env,
            source=self.source,
            observations=None if self.observations is None else tuple(self.observations[k] for k in picks),
        )

    def digest(self) -> str:
        """sha256 hex digest of the data (positions, lengths, actions, modes, names, env).

        Independent of ``source`` and of the Python session.
        """
        h = hashlib.sha256()

        def put(tag: bytes, payload: bytes) -> None:
            h.update(tag)
            h.update(len(payload).to_bytes(8, "little"))
            h.update(payload)

        put(b"version", _DIGEST_VERSION)
        put(b"env", self.env.encode())
        put(b"dim", str(self.dim).encode())
        put(b"lengths", self.lengths.astype("<i8").tobytes())
        put(b"positions", np.concatenate(self.positions).astype("<f8").tobytes())
        if self.actions is not None:
            put(b"actions", np.concatenate(self.actions).astype("<f8").tobytes())
        if self.modes is not None:
            put(b"modes", self.modes.astype("<i8").tobytes())
        if self.mode_names is not None:
            put(b"mode_names", "\x00".join(self.mode_names).encode())
        if self.observations is not None:
            put(b"observations", np.concatenate(self.observations).astype("<f8").tobytes())
        return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------


def save_demos(es: ExpertSet, path) -> None:
    """Write ``es`` to ``path`` in the documented ``.npz`` format, atomically.

    The file is written under a temporary name in the same directory, fsynced, then renamed
    over ``path`` (the name is used as given; no ``.npz`` is appended).
    """
    if not isinstance(es, ExpertSet):
        raise TypeError(f"save_demos needs an ExpertSet, got {type(es).__name__}")
    path = Path(path)
    arrays: dict[str, np.ndarray] = {
        "positions": np.concatenate(es.positions).astype(np.float64),
        "lengths": es.lengths,
        "env": np.array(es.env),
    }
    if es.actions is not None:
        arrays["actions"] = np.concatenate(es.actions).astype(np.float64)
    if es.modes is not None:
        arrays["modes"] = np.asarray(es.modes, dtype=np.int64)
    if es.mode_names is not None:
        arrays["mode_names"] = np.array(es.mode_names, dtype=str)

    atomic_write(path, lambda fh: np.savez(fh, **arrays))


MAX_COORDINATE = 1e9
"""Largest accepted |coordinate| in a demonstration file."""
MAX_DEMO_BYTES = 256 * 2**20
"""Largest accepted total size of a demonstration file's arrays once decompressed."""


def load_demos(path, *, min_length: int) -> ExpertSet:
    """Read and validate an ``.npz`` demonstration file (format in the module docstring).

    Every trajectory needs at least ``min_length`` points (and never fewer than 2).
    Raises :class:`DemoFileError` naming the file, the key and the trajectory.
    """
    if isinstance(min_length, bool) or not isinstance(min_length, numbers.Integral):
        raise ValueError(f"min_length must be an integer, got {min_length!r}")
    need = max(int(min_length), 2)
    name = str(path)

    def fail(key: str | None, msg: str) -> DemoFileError:
        where = f"{name}: key {key!r}: " if key is not None else f"{name}: "
        return DemoFileError(where + msg)

    if not os.path.exists(name):
        raise fail(None, "file not found")
    if os.path.isdir(name):
        raise fail(None, "is a directory, expected an .npz file")
    if not zipfile.is_zipfile(name):
        raise fail(None, "not an .npz file (an .npz is a zip archive of .npy arrays; np.savez writes one)")
    try:
        with zipfile.ZipFile(name) as zf:
            inflated = sum(info.file_size for info in zf.infolist())
    except (OSError, zipfile.BadZipFile) as exc:
        raise fail(None, f"not a valid .npz file ({exc})") from None
    if inflated > MAX_DEMO_BYTES:
        raise fail(None, f"its arrays inflate to {inflated / 2**20:,.0f} MiB, more than the {MAX_DEMO_BYTES / 2**20:,.0f} "
                         "MiB a demonstration file may hold")
    try:
        archive = np.load(name, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise fail(None, f"not a valid .npz file ({exc})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise fail(None, "not an .npz archive (a single .npy array or similar)")

    with archive:
        keys = set(archive.files)

        def read(key: str) -> np.ndarray | None:
            if key not in keys:
                return None
            try:
                return np.asarray(archive[key])
            except Exception as exc:  # object arrays (need pickle), corrupt members, ...
                raise fail(key, f"cannot be read without pickle or is corrupt ({exc})") from None

        # -- positions ------------------------------------------------------------------------
        pos = read("positions")
        if pos is None:
            raise fail("positions", "missing (required)")
        if pos.ndim != 2:
            raise fail("positions", f"must be a 2-D array (N_total, d), got shape {pos.shape}")
        if pos.dtype.kind not in "fiu":
            raise fail("positions", f"must be a float or integer array, got dtype {pos.dtype}")
        total, dim = pos.shape
        if total < 1 or dim < 1:
            raise fail("positions", f"is empty (shape {pos.shape})")

        # -- lengths / offsets ----------------------------------------------------------------
        lengths = read("lengths")
        offsets = read("offsets")
        if lengths is None and offsets is None:
            raise fail("lengths", "missing: one of 'lengths' or 'offsets' is required")
        if lengths is not None:
            if lengths.ndim != 1 or lengths.dtype.kind not in "iu" or lengths.size < 1:
                raise fail("lengths", f"must be a non-empty 1-D integer array, got {lengths.dtype} {lengths.shape}")
            lengths = lengths.astype(np.int64)
            neg = np.flatnonzero(lengths < 0)
            if neg.size:
                raise fail("lengths", f"trajectory {int(neg[0])} has negative length {int(lengths[neg[0]])}")
            if int(lengths.sum()) != total:
                raise fail("lengths", f"sum to {int(lengths.sum())}, but 'positions' has {total} rows")
        if offsets is not None:
            if offsets.ndim != 1 or offsets.dtype.kind not in "iu" or offsets.size < 2:
                raise fail("offsets", f"must be a 1-D integer array of length N+1 >= 2, got {offsets.dtype} {offsets.shape}")
            offsets = offsets.astype(np.int64)
            if offsets[0] != 0:
                raise fail("offsets", f"must start at 0, got {int(offsets[0])}")
            dec = np.flatnonzero(np.diff(offsets) < 0)
            if dec.size:
                raise fail("offsets", f"not monotone: decreases at trajectory {int(dec[0])}")
            if offsets[-1] != total:
                raise fail("offsets", f"must end at {total} (rows of 'positions'), got {int(offsets[-1])}")
            from_offsets = np.diff(offsets)
            if lengths is not None and not np.array_equal(lengths, from_offsets):
                raise fail("offsets", "disagree with 'lengths'")
            lengths = from_offsets
        n_traj = int(lengths.size)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)

        # -- actions --------------------------------------------------------------------------
        acts = read("actions")
        if acts is not None:
            expected = (total - n_traj, dim)
            if acts.dtype.kind not in "fiu":
                raise fail("actions", f"must be a float array, got dtype {acts.dtype}")
            if acts.ndim != 2:
                raise fail("actions", f"expected shape {expected} (one row per step), got {acts.shape}")
            if acts.shape[1] != dim:
                raise fail(
                    "actions",
                    f"wrong dimension {acts.shape[1]}, positions have d={dim}; expected shape {expected}",
                )
            if acts.shape[0] != expected[0]:
                raise fail("actions", f"expected shape {expected} (one row per step), got {acts.shape}")

        # -- labels (their rules are ExpertSet's) ---------------------------------------------
        modes = read("modes")
        names_arr = read("mode_names")
        mode_names = None
        if names_arr is not None:
            if names_arr.dtype.kind not in "US" or names_arr.ndim != 1:
                raise fail("mode_names", f"must be a 1-D string array, got {names_arr.dtype} {names_arr.shape}")
            mode_names = tuple(
                v.decode("utf-8", "replace") if isinstance(v, bytes) else str(v) for v in names_arr.tolist()
            )
        env_arr = read("env")
        env = "custom"
        if env_arr is not None:
            if env_arr.dtype.kind not in "US" or env_arr.size != 1:
                raise fail("env", f"must be a single string, got {env_arr.dtype} {env_arr.shape}")
            value = env_arr.reshape(()).item()
            env = value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)
            if not env or len(env) > 200:
                raise fail("env", f"must be a non-empty string of at most 200 characters, got {env!r}")

        # -- values (non-finite ones are ExpertSet's rule) ----------------------------------------
        p64 = pos.astype(np.float64)
        big = np.isfinite(p64) & (np.abs(p64) > MAX_COORDINATE)
        if big.any():
            row = int(np.flatnonzero(big.any(axis=1))[0])
            t_i = int(np.searchsorted(starts, row, side="right") - 1)
            raise fail("positions", f"trajectory {t_i}, time step {row - int(starts[t_i])}: |value| > "
                                    f"{MAX_COORDINATE:g} (rescale the data; the networks and scores work in float32)")
        short = np.flatnonzero(lengths < need)
        if short.size:
            k = int(short[0])
            raise fail(
                "positions",
                f"trajectory {k} has {int(lengths[k])} points, fewer than min_length {need}",
            )

        traj_pos = tuple(pos[s : s + L] for s, L in zip(starts, lengths))
        traj_act = None
        if acts is not None:
            a_starts = starts - np.arange(n_traj)
            traj_act = tuple(acts[s : s + L - 1] for s, L in zip(a_starts, lengths))
        try:
            return ExpertSet(positions=traj_pos, actions=traj_act, modes=modes, mode_names=mode_names, env=env,
                             source=name)
        except DemoRuleError as exc:          # the set's rules, reported under the file's key
            raise fail(exc.field, exc.reason) from None
