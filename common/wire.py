"""Versioned msgpack wire format for trajectory messages (actors -> learner over ZeroMQ).

This layout is a public contract between actor and learner processes, which may run different
builds of the code. Change it only together with :data:`SCHEMA_VERSION`.

Message layout (schema 2)
-------------------------
One message is one msgpack **map** with exactly these keys (all keys are msgpack str):

============  =========  ==========================================================
key           type       meaning
============  =========  ==========================================================
``schema``    int        :data:`SCHEMA_VERSION` (currently 2)
``kind``      str        ``"rollout"``
``actor``     int        actor index, ``0 <= actor < num_actors``
``version``   int        policy version the rollout was generated with, ``>= 0``
``arrays``    map        exactly the ten array fields of :class:`~common.trajectory.Rollout`
============  =========  ==========================================================

Every entry of ``arrays`` is a map with exactly the keys ``dtype`` (str, a numpy dtype string),
``shape`` (array of non-negative ints) and ``data`` (bin: the array's raw bytes in C order,
little-endian). The dtypes are fixed; T = horizon, B = number of envs, k = episodes that ended:

===================  ========  =========================
field                dtype     shape
===================  ========  =========================
``obs``              ``<f4``   (T, B, obs_dim)
``actions``          ``<f4``   (T, B, act_dim)
``logp``             ``<f4``   (T, B)
``dones``            ``|b1``   (T, B), bytes 0 or 1 only
``window_idx``       ``<i8``   (T, B)
``eps``              ``<f4``   (T, B, latent_dim)
``last_obs``         ``<f4``   (B, obs_dim)
``episode_lengths``  ``<i8``   (k,), k == number of true ``dones``
``truncated``        ``|b1``   (T, B), bytes 0 or 1, true only where ``dones`` is
``final_obs``        ``<f4``   (j, obs_dim), j == number of true ``truncated``
===================  ========  =========================

Schema 2 added ``truncated`` and ``final_obs`` (episodes ended by a time limit, bootstrapped by
the learner); a schema-1 message is refused as ``schema_version``.

Decoding
--------
:func:`decode_rollout` never builds arbitrary Python objects from the network: it uses
``msgpack.unpackb`` with ``raw=False``, ``strict_map_key=True``, an ``ext_hook`` that rejects every
extension type, and small ``max_*_len`` limits, and turns each ``data`` blob into an array with
``np.frombuffer`` of the fixed dtype. The decoded arrays are **copies** (writable, own their
memory, native byte order), so the Rollout does not keep the received buffer alive.

Every check that fails raises :class:`WireError` whose ``reason`` is one of
:data:`REJECT_REASONS`. The checks run in this order, so a message with several faults reports
the first one:

1. ``oversize``: the buffer is longer than ``spec.max_bytes``.
2. ``garbage``: msgpack cannot unpack it (truncated, trailing bytes, over a length limit, bad
   UTF-8, non-str map key, an oversized extension), or the top level is not a map.
3. ``schema_version``: ``schema`` missing, not an int, or not :data:`SCHEMA_VERSION`.
4. ``keys``: missing or extra keys at the top level, in ``arrays`` or in an array entry, or
   ``kind`` is not ``"rollout"``.
5. ``types``: ``actor``/``version`` not int (bool does not count as int), ``arrays`` or one of its
   entries not a map, ``dtype`` not str, ``shape`` not a list of non-negative ints, ``data`` not
   bin, or any value decoded from a msgpack extension type (timestamps included).
6. ``dtype``: a ``dtype`` string other than the fixed one, or a ``dones`` or ``truncated`` byte
   other than 0/1.
7. ``shape``: ``len(data) != prod(shape) * itemsize``, wrong number of dimensions, shapes that
   disagree with each other or with the :class:`WireSpec`, T outside ``[1, max_horizon]``, B
   outside ``[1, max_envs]``, k different from the number of true ``dones``, a ``truncated``
   step that ``dones`` does not mark, or j different from the number of true ``truncated``.
8. ``nonfinite``: NaN or inf in a float array.
   ``implausible``: a finite value no rollout of the task can hold (observations far outside the
   task's region, absurd actions, log-probabilities or epsilons; bounds in :class:`WireSpec`).
9. ``unknown_actor``: ``actor`` outside ``[0, num_actors)``.
10. ``bad_version``: ``version < 0`` or ``version > current_version``.
11. ``bad_window``: a ``window_idx`` outside ``[0, num_windows)`` (``-1``, a prior-coded
    episode, is valid when ``WireSpec.prior_codes``; ``-2``, a between-coded one, when
    ``WireSpec.between_codes``) or an episode length below 1.
"""

from __future__ import annotations

import math
import operator
import threading
from dataclasses import dataclass, fields
from typing import Any

import msgpack
import numpy as np

from common.trajectory import Rollout

__all__ = [
    "SCHEMA_VERSION", "KIND_ROLLOUT", "REJECT_REASONS", "ARRAY_DTYPES", "WireError", "WireSpec",
    "encode_rollout", "decode_rollout", "RejectCounter",
]

SCHEMA_VERSION = 2
KIND_ROLLOUT = "rollout"

REJECT_REASONS = ("oversize", "garbage", "schema_version", "keys", "types", "dtype", "shape",
                  "nonfinite", "implausible", "unknown_actor", "bad_version", "bad_window")

#: Fixed wire dtype of every Rollout array field, in message order.
ARRAY_DTYPES: dict[str, str] = {
    "obs": "<f4",
    "actions": "<f4",
    "logp": "<f4",
    "dones": "|b1",
    "window_idx": "<i8",
    "eps": "<f4",
    "last_obs": "<f4",
    "episode_lengths": "<i8",
    "truncated": "|b1",
    "final_obs": "<f4",
}
_FLOAT_FIELDS = tuple(k for k, v in ARRAY_DTYPES.items() if v == "<f4")
_TOP_KEYS = frozenset(("schema", "kind", "actor", "version", "arrays"))
_ARRAY_KEYS = frozenset(ARRAY_DTYPES)
_ENTRY_KEYS = frozenset(("dtype", "shape", "data"))

# msgpack length limits for decoding. Strings are keys, the kind and dtype strings; arrays are
# shapes (at most 3 dims); maps have at most 10 entries; bin is bounded by spec.max_bytes.
_MAX_STR_LEN = 64
_MAX_ARRAY_LEN = 8
_MAX_MAP_LEN = 16
_MAX_EXT_LEN = 16


class WireError(ValueError):
    """A received message was rejected. ``reason`` is one of :data:`REJECT_REASONS`."""

    def __init__(self, reason: str, message: str) -> None:
        if reason not in REJECT_REASONS:
            raise ValueError(f"unknown reject reason {reason!r}; expected one of {REJECT_REASONS}")
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.detail = message


@dataclass(frozen=True, kw_only=True)
class WireSpec:
    """What the learner expects of incoming rollouts."""

    obs_dim: int
    """Observation size (last dimension of ``obs`` and ``last_obs``)."""
    act_dim: int
    """Action size (last dimension of ``actions``)."""
    latent_dim: int
    """Latent size (last dimension of ``eps``)."""
    num_actors: int
    """Valid actor indices are ``0 .. num_actors - 1``."""
    num_windows: int
    """Number of expert windows; valid ``window_idx`` values are ``0 .. num_windows - 1``."""
    max_horizon: int = 100_000
    """Largest accepted T (steps per rollout)."""
    max_envs: int = 65_536
    """Largest accepted B (environments per rollout)."""
    max_bytes: int = 64 * 2**20
    """Largest accepted message, in bytes."""
    # plausibility: finite values a rollout of this task cannot hold (inf = no bound)
    obs_abs_max: float = math.inf
    """Largest accepted |value| in ``obs`` and ``last_obs``."""
    action_abs_max: float = math.inf
    """Largest accepted |value| in ``actions`` (raw policy samples)."""
    logp_min: float = -math.inf
    """Smallest accepted behaviour log-probability."""
    logp_max: float = math.inf
    """Largest accepted behaviour log-probability."""
    eps_abs_max: float = math.inf
    """Largest accepted |value| of the standard-normal ``eps``."""
    prior_codes: bool = False
    """Whether ``window_idx`` may be ``PRIOR_WINDOW`` (-1): episodes coded from the prior
    (``prior_episodes`` > 0)."""
    between_codes: bool = False
    """Whether ``window_idx`` may be ``BETWEEN_WINDOW`` (-2): episodes coded between two
    demonstrations (``between_episodes`` > 0)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("bool", bool):
                if not isinstance(v, bool):
                    raise TypeError(f"WireSpec.{f.name} must be a bool, got {v!r}")
                continue
            if f.type in ("float", float):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
                    raise TypeError(f"WireSpec.{f.name} must be a number, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"WireSpec.{f.name} must be an int, got {type(v).__name__}")
            if v < 1:
                raise ValueError(f"WireSpec.{f.name} must be >= 1, got {v}")
        if not (self.obs_abs_max > 0 and self.action_abs_max > 0 and self.eps_abs_max > 0
                and self.logp_min < self.logp_max):
            raise ValueError(f"WireSpec: empty plausibility bounds ({self.obs_abs_max}, {self.action_abs_max}, "
                             f"[{self.logp_min}, {self.logp_max}], {self.eps_abs_max})")


class _ExtTypeRejected(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


def _reject_ext(code: int, data: bytes) -> Any:
    raise _ExtTypeRejected(code)


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _as_int(x: Any, name: str) -> int:
    if isinstance(x, (bool, np.bool_)):
        raise TypeError(f"Rollout.{name} must be an int, got bool")
    try:
        return operator.index(x)
    except TypeError:
        raise TypeError(f"Rollout.{name} must be an int, got {type(x).__name__}") from None


def _wire_array(name: str, arr: Any) -> dict[str, Any]:
    a = np.asarray(arr)
    want = np.dtype(ARRAY_DTYPES[name])
    kind = a.dtype.kind
    if want.kind == "f":
        ok = kind in "fiub"
    elif want.kind == "b":
        ok = kind == "b"
    else:
        ok = kind in "iub" and np.can_cast(a.dtype, want, "safe")
    if not ok:
        raise TypeError(f"Rollout.{name} has dtype {a.dtype}, which cannot be sent as {want.str}")
    a = np.ascontiguousarray(a, dtype=want)
    return {"dtype": want.str, "shape": [int(s) for s in a.shape], "data": a.tobytes(order="C")}


def encode_rollout(r: Rollout) -> bytes:
    """Pack ``r`` into one schema-:data:`SCHEMA_VERSION` message (see the module docstring).

    Arrays are converted to their fixed wire dtype (float arrays of another precision are cast to
    float32, integer arrays are widened to int64); a dtype that cannot be represented raises
    TypeError. Values are not range-checked here: that is the receiver's job.
    """
    if not isinstance(r, Rollout):
        raise TypeError(f"encode_rollout expects a Rollout, got {type(r).__name__}")
    if np.ndim(r.episode_lengths) != 1:
        raise ValueError(f"Rollout.episode_lengths must be 1-D, got shape {np.shape(r.episode_lengths)}")
    msg = {
        "schema": SCHEMA_VERSION,
        "kind": KIND_ROLLOUT,
        "actor": _as_int(r.actor, "actor"),
        "version": _as_int(r.version, "version"),
        "arrays": {name: _wire_array(name, getattr(r, name)) for name in ARRAY_DTYPES},
    }
    return msgpack.packb(msg, use_bin_type=True)


def _nbytes(buf: Any) -> int:
    if isinstance(buf, (bytes, bytearray)):
        return len(buf)
    if isinstance(buf, memoryview):
        return buf.nbytes
    raise TypeError(f"decode_rollout expects bytes, got {type(buf).__name__}")


def _unpack(buf: Any, spec: WireSpec) -> dict:
    try:
        obj = msgpack.unpackb(
            buf, raw=False, strict_map_key=True, use_list=True, ext_hook=_reject_ext,
            max_str_len=_MAX_STR_LEN, max_bin_len=spec.max_bytes, max_array_len=_MAX_ARRAY_LEN,
            max_map_len=_MAX_MAP_LEN, max_ext_len=_MAX_EXT_LEN,
        )
    except _ExtTypeRejected as e:
        raise WireError("types", f"msgpack extension type {e.code} is not allowed") from None
    except Exception as e:  # msgpack raises ValueError subclasses, UnicodeDecodeError, ...
        raise WireError("garbage", f"cannot unpack message: {type(e).__name__}: {e}") from None
    if not isinstance(obj, dict):
        raise WireError("garbage", f"top level must be a map, got {type(obj).__name__}")
    return obj


def _check_keys(where: str, got: dict, want: frozenset) -> None:
    keys = set(got)
    if keys != want:
        missing = sorted(want - keys)
        extra = sorted(map(repr, keys - want))
        raise WireError("keys", f"{where}: missing keys {missing}, unexpected keys [{', '.join(extra)}]")


def _type_name(x: Any) -> str:
    return type(x).__name__


def decode_rollout(buf: bytes, spec: WireSpec, *, current_version: int) -> Rollout:
    """Validate and unpack one message into a :class:`Rollout`; raises :class:`WireError`.

    ``current_version`` is the learner's policy version; a message from a newer version is
    rejected. The checks and their order are listed in the module docstring.
    """
    if not isinstance(spec, WireSpec):
        raise TypeError(f"spec must be a WireSpec, got {_type_name(spec)}")
    if not _is_int(current_version) or current_version < 0:
        raise ValueError(f"current_version must be an int >= 0, got {current_version!r}")

    # 1. oversize
    n = _nbytes(buf)
    if n > spec.max_bytes:
        raise WireError("oversize", f"message is {n} bytes, limit is {spec.max_bytes}")

    # 2. garbage
    msg = _unpack(buf, spec)

    # 3. schema_version
    if "schema" not in msg:
        raise WireError("schema_version", "message has no 'schema' key")
    schema = msg["schema"]
    if not _is_int(schema) or schema != SCHEMA_VERSION:
        raise WireError("schema_version", f"schema is {schema!r}, this build reads {SCHEMA_VERSION}")

    # 4. keys
    _check_keys("message", msg, _TOP_KEYS)
    if msg["kind"] != KIND_ROLLOUT:
        raise WireError("keys", f"kind is {msg['kind']!r}, expected {KIND_ROLLOUT!r}")
    arrays = msg["arrays"]
    if isinstance(arrays, dict):
        _check_keys("arrays", arrays, _ARRAY_KEYS)
        for name in ARRAY_DTYPES:
            if isinstance(arrays[name], dict):
                _check_keys(f"arrays.{name}", arrays[name], _ENTRY_KEYS)

    # 5. types
    actor, version = msg["actor"], msg["version"]
    if not _is_int(actor):
        raise WireError("types", f"actor must be an int, got {_type_name(actor)}")
    if not _is_int(version):
        raise WireError("types", f"version must be an int, got {_type_name(version)}")
    if not isinstance(arrays, dict):
        raise WireError("types", f"arrays must be a map, got {_type_name(arrays)}")
    for name in ARRAY_DTYPES:
        entry = arrays[name]
        if not isinstance(entry, dict):
            raise WireError("types", f"arrays.{name} must be a map, got {_type_name(entry)}")
        if not isinstance(entry["dtype"], str):
            raise WireError("types", f"arrays.{name}.dtype must be a str, got {_type_name(entry['dtype'])}")
        shape = entry["shape"]
        if not isinstance(shape, list) or not all(_is_int(s) and s >= 0 for s in shape):
            raise WireError("types", f"arrays.{name}.shape must be a list of non-negative ints, got {shape!r}")
        if not isinstance(entry["data"], bytes):
            raise WireError("types", f"arrays.{name}.data must be bin, got {_type_name(entry['data'])}")

    # 6. dtype
    for name, want in ARRAY_DTYPES.items():
        got = arrays[name]["dtype"]
        if got != want:
            raise WireError("dtype", f"arrays.{name}.dtype is {got!r}, expected {want!r}")
    for name in ("dones", "truncated"):
        flag_bytes = np.frombuffer(arrays[name]["data"], dtype=np.uint8)
        if flag_bytes.size and int(flag_bytes.max()) > 1:
            raise WireError("dtype", f"arrays.{name}.data holds bytes other than 0 and 1")

    # 7. shape
    for name, want in ARRAY_DTYPES.items():
        shape, data = arrays[name]["shape"], arrays[name]["data"]
        need = math.prod(shape) * np.dtype(want).itemsize
        if len(data) != need:
            raise WireError("shape", f"arrays.{name}.data is {len(data)} bytes, shape {shape} "
                                     f"of {want} needs {need}")
    obs_shape = arrays["obs"]["shape"]
    if len(obs_shape) != 3:
        raise WireError("shape", f"obs must have 3 dimensions (T, B, obs_dim), got shape {obs_shape}")
    T, B = obs_shape[0], obs_shape[1]
    if not 1 <= T <= spec.max_horizon:
        raise WireError("shape", f"horizon T={T} is outside [1, {spec.max_horizon}]")
    if not 1 <= B <= spec.max_envs:
        raise WireError("shape", f"number of envs B={B} is outside [1, {spec.max_envs}]")
    expect = {
        "obs": [T, B, spec.obs_dim], "actions": [T, B, spec.act_dim], "logp": [T, B],
        "dones": [T, B], "window_idx": [T, B], "eps": [T, B, spec.latent_dim],
        "last_obs": [B, spec.obs_dim], "truncated": [T, B],
    }
    for name, want_shape in expect.items():
        if arrays[name]["shape"] != want_shape:
            raise WireError("shape", f"arrays.{name} has shape {arrays[name]['shape']}, "
                                     f"expected {want_shape}")
    if len(arrays["episode_lengths"]["shape"]) != 1:
        raise WireError("shape", f"episode_lengths must be 1-D, got shape {arrays['episode_lengths']['shape']}")
    final_shape = arrays["final_obs"]["shape"]
    if len(final_shape) != 2 or final_shape[1] != spec.obs_dim:
        raise WireError("shape", f"arrays.final_obs has shape {final_shape}, expected [j, {spec.obs_dim}]")

    # decode: copies in native byte order (writable, independent of buf)
    out: dict[str, np.ndarray] = {}
    for name, want in ARRAY_DTYPES.items():
        dt = np.dtype(want)
        view = np.frombuffer(arrays[name]["data"], dtype=dt).reshape(arrays[name]["shape"])
        out[name] = view.astype(dt.newbyteorder("="), copy=True)
    k, ended = out["episode_lengths"].shape[0], int(out["dones"].sum())
    if k != ended:
        raise WireError("shape", f"episode_lengths has {k} entries but dones marks {ended} episode ends")
    if np.any(out["truncated"] & ~out["dones"]):
        raise WireError("shape", "truncated marks a step that dones does not")
    j, cut = out["final_obs"].shape[0], int(out["truncated"].sum())
    if j != cut:
        raise WireError("shape", f"final_obs has {j} rows but truncated marks {cut} steps")

    # 8. nonfinite
    for name in _FLOAT_FIELDS:
        if not np.isfinite(out[name]).all():
            raise WireError("nonfinite", f"arrays.{name} contains NaN or inf")

    # 8b. implausible: finite, but outside what any rollout of this task can hold
    for name, lo, hi in (("obs", -spec.obs_abs_max, spec.obs_abs_max),
                         ("last_obs", -spec.obs_abs_max, spec.obs_abs_max),
                         ("final_obs", -spec.obs_abs_max, spec.obs_abs_max),
                         ("actions", -spec.action_abs_max, spec.action_abs_max),
                         ("logp", spec.logp_min, spec.logp_max),
                         ("eps", -spec.eps_abs_max, spec.eps_abs_max)):
        a = out[name]
        if a.size and (float(a.min()) < lo or float(a.max()) > hi):
            raise WireError("implausible", f"arrays.{name} spans [{float(a.min()):.4g}, {float(a.max()):.4g}], "
                                           f"plausible is [{lo:.4g}, {hi:.4g}]")

    # 9. unknown_actor
    if not 0 <= actor < spec.num_actors:
        raise WireError("unknown_actor", f"actor {actor} is outside [0, {spec.num_actors})")

    # 10. bad_version
    if not 0 <= version <= current_version:
        raise WireError("bad_version", f"version {version} is outside [0, {current_version}]")

    # 11. bad_window
    w = out["window_idx"]
    marks = [m for m, ok in ((-2, spec.between_codes), (-1, spec.prior_codes)) if ok]
    neg = w[w < 0]
    if w.size and (int(w.max()) >= spec.num_windows or (neg.size and not np.isin(neg, marks).all())):
        valid = ", ".join([*map(str, marks), f"[0, {spec.num_windows})"])
        raise WireError("bad_window", f"window_idx spans [{int(w.min())}, {int(w.max())}], valid is {valid}")
    lens = out["episode_lengths"]
    if lens.size and int(lens.min()) < 1:
        raise WireError("bad_window", f"episode_lengths contains {int(lens.min())}, must be >= 1")

    try:
        return Rollout(actor=actor, version=version, **out)
    except ValueError as e:  # cannot happen after the checks above; kept as a last guard
        raise WireError("shape", str(e)) from None


class RejectCounter:
    """Thread-safe count of rejected messages per reason (every reason starts at 0); ``reasons``
    defaults to the decoder's :data:`REJECT_REASONS`."""

    def __init__(self, reasons: tuple[str, ...] = REJECT_REASONS) -> None:
        self._lock = threading.Lock()
        self._counts = dict.fromkeys(reasons, 0)

    def add(self, reason: str) -> None:
        if reason not in self._counts:
            raise ValueError(f"unknown reject reason {reason!r}; expected one of {tuple(self._counts)}")
        with self._lock:
            self._counts[reason] += 1

    def counts(self) -> dict[str, int]:
        """A snapshot: reason -> count, for every reason in the counter's order."""
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())
