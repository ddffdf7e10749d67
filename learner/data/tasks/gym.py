"""Task ``gym[:ID]``: any Gymnasium environment with a Box action, imitated from recorded
demonstrations.

- ``env = "gym:ID"`` names the environment (keyword arguments from ``env_kwargs``, a JSON object;
  the time limit from ``max_steps``); ``env = "gym"`` alone takes all three from the Minari
  dataset that ``demos`` names, which records its environment's spec.
- ``demos`` is a local Minari dataset id, a Minari dataset directory, or an ``.npz`` of
  ``observations`` (N_total, obs_dim) flattened as the environment's (see ``common/gym_env.py``),
  ``actions`` (N_total - N, act_dim) and ``lengths`` (observations per episode, T_i + 1) or
  ``offsets`` (N + 1), with optional ``modes`` / ``mode_names`` for evaluation and ``seeds`` (the
  reset seed of each episode: R-MSE rollouts then start where the demonstration did).
- The states the discriminator and encoder see are the recorded observations; a share
  (``heldout_fraction``) of the episodes is held out for evaluation. The corrective term moves
  position histories, which a Gymnasium observation is not: ``corrective_coef > 0`` is refused.

Other Gymnasium tasks (``maze3``) build on :func:`build_gym_task` with their own environment,
expert, labeller and figure.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from common.config import ConfigError, TrainConfig
from common.demos import DemoFileError, ExpertSet
from common.gym_env import GymEnvError, GymSpec, probe_gym_spec
from learner.data.task import Task, heldout_split

#: Modules that register the ids of well-known environment packages (imported before make).
REGISTERING_PACKAGES = {"PointMaze": "gymnasium_robotics", "AntMaze": "gymnasium_robotics",
                        "Adroit": "gymnasium_robotics", "Fetch": "gymnasium_robotics",
                        "FrankaKitchen": "gymnasium_robotics", "highway": "highway_env",
                        "merge": "highway_env", "roundabout": "highway_env", "intersection": "highway_env",
                        "mmgail/highway-fast": "common.highway"}


@dataclass(frozen=True)
class Recorded:
    """Demonstration episodes of an environment, flattened (what every source is read into)."""
    observations: tuple[np.ndarray, ...]   # (T_i + 1, obs_dim)
    actions: tuple[np.ndarray, ...]        # (T_i, act_dim)
    modes: np.ndarray | None
    mode_names: tuple[str, ...] | None
    source: str
    seeds: np.ndarray | None = None        # reset seed of each episode, where known
    env_id: str | None = None
    env_kwargs: dict | None = None
    max_steps: int | None = None


@dataclass(frozen=True)
class GymTaskInfo:
    """What evaluation needs to know of a Gymnasium task beyond its spec."""
    label: Callable[[np.ndarray], int] | None = None
    """positions (T, dim), NaN rows ignored -> mode index, or -1 for none (None: no labeller)."""
    mode_names: tuple[str, ...] | None = None
    path_tolerance: float | None = None
    """A sample is precise when its path is within this distance of a held-out demonstration's
    (the symmetric mean nearest-point distance, in the environment's units); None: S-MSE style
    precision on normalized positions (``eval_precision_mse``)."""
    heldout_seeds: np.ndarray | None = None
    """Reset seed of each held-out episode (R-MSE rollouts start where it started)."""
    draw_background: Callable | None = None
    """``draw_background(ax)`` draws the environment under the figures (maze3: the walls)."""
    position_label: str = "position"
    positions: Callable[[np.ndarray], np.ndarray] | None = None
    """One episode's observations (T + 1, obs_dim) -> its positions (T + 1, dim), where a task's
    position is not a set of columns (highway-styles: dead-reckoned); None: the spec's columns."""
    judge: Callable | None = None
    """``judge(observations, ended, heldout) -> Judgement``: a task's own mode and precision rule for
    rollouts (observations of each, whether each ended before the time limit); it replaces the
    labeller and the path or MSE rule (highway-styles: driving statistics)."""
    figures: Callable | None = None
    """``figures(out_dir, observations, labels, names, title) -> [paths]``: a task's own figures of
    rollouts, drawn beside the generic ones."""
    expert: Callable | None = None
    """``expert(per_mode, seed) -> Recorded``: fresh episodes of the expert that recorded the run's
    demonstrations, which ``mmgail eval`` judges as it judges the prior samples (the precision and
    shares the expert itself reaches under the task's rule); None where the task has no expert or
    the demonstrations came from a file."""

    def episode_positions(self, spec: GymSpec, observations: np.ndarray) -> np.ndarray:
        """Positions of one episode's observations (finite rows only)."""
        return spec.positions(observations) if self.positions is None else self.positions(observations)


@dataclass(frozen=True)
class Judgement:
    """A task's verdict on K rollouts (see :attr:`GymTaskInfo.judge`)."""
    labels: np.ndarray          # (K,) mode index, -1 = none
    precise: np.ndarray         # (K,) bool
    distance: np.ndarray        # (K,) how far each is from what its mode's demonstrations do (task's units)
    rule: str                   # the precision rule, in words
    extra: dict                 # more results (JSON data), merged into the evaluation
    success: np.ndarray | None = None
    """(K,) bool, the task's success where the environment reports none (highway: no crash, on the road)."""


def register_module(env_id: str) -> str | None:
    for prefix, module in REGISTERING_PACKAGES.items():
        if env_id.startswith(prefix):
            return module
    return None


def env_kwargs(cfg: TrainConfig) -> dict:
    return json.loads(cfg.env_kwargs) if cfg.env_kwargs else {}


def run_name(cfg: TrainConfig) -> str:
    return "gym-" + (cfg.env.partition(":")[2] or Path(cfg.demos).name or "dataset")


# ---------------------------------------------------------------------------------------------
# demonstration sources
# ---------------------------------------------------------------------------------------------


def read_demos(ref: str, *, min_length: int, obs_keys: Sequence[str] | None = None) -> Recorded:
    """Demonstrations from a Minari dataset (id or directory) or an ``.npz`` (format above);
    every problem is a one-line :class:`DemoFileError`."""
    if ref.endswith(".npz"):
        return _read_npz(ref, min_length=min_length)
    from learner.data.minari_io import read_minari
    rec = read_minari(ref, min_length=min_length, obs_keys=obs_keys)
    return Recorded(observations=rec.observations, actions=rec.actions, modes=rec.modes,
                    mode_names=rec.mode_names, source=f"minari dataset '{rec.source}'", env_id=rec.env_id,
                    env_kwargs=rec.env_kwargs, max_steps=rec.max_episode_steps)


def _read_npz(path: str, *, min_length: int) -> Recorded:
    def fail(msg: str) -> DemoFileError:
        return DemoFileError(f"{path}: {msg}")
    if not os.path.isfile(path):
        raise fail("file not found")
    if not zipfile.is_zipfile(path):
        raise fail("not an .npz file (np.savez writes one)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except Exception as exc:      # corrupt members, object arrays (need pickle)
        raise fail(f"cannot be read without pickle or is corrupt ({type(exc).__name__})") from None
    for key in ("observations", "actions"):
        if key not in arrays:
            raise fail(f"key '{key}': missing (required)")
        a = arrays[key]
        if a.ndim != 2 or a.dtype.kind not in "fiu" or a.shape[1] < 1:
            raise fail(f"key '{key}': must be a 2-D numeric array (rows, dim), got {a.dtype} {a.shape}")
    obs, act = arrays["observations"].astype(np.float64), arrays["actions"].astype(np.float64)
    if "lengths" in arrays:
        lengths = arrays["lengths"]
        if lengths.ndim != 1 or lengths.dtype.kind not in "iu" or lengths.size < 1:
            raise fail(f"key 'lengths': must be a non-empty 1-D integer array, got {lengths.dtype} {lengths.shape}")
        offsets = np.concatenate([[0], np.cumsum(lengths)])
    elif "offsets" in arrays:
        offsets = arrays["offsets"]
        if offsets.ndim != 1 or offsets.dtype.kind not in "iu" or offsets.size < 2 or offsets[0] != 0 \
                or np.any(np.diff(offsets) < 0):
            raise fail("key 'offsets': must be a non-decreasing 1-D integer array that starts at 0")
    else:
        raise fail("key 'lengths': missing: one of 'lengths' or 'offsets' is required")
    offsets = offsets.astype(np.int64)
    n = len(offsets) - 1
    if int(offsets[-1]) != len(obs):
        raise fail(f"key 'lengths': episodes hold {int(offsets[-1])} observations, 'observations' has {len(obs)} rows")
    if len(act) != len(obs) - n:
        raise fail(f"key 'actions': expected {len(obs) - n} rows (one fewer than observations per episode), "
                   f"got {len(act)}")
    steps = np.diff(offsets) - 1
    short = np.flatnonzero(steps < min_length)
    if short.size:
        k = int(short[0])
        raise fail(f"episode {k} has {int(steps[k])} steps, fewer than min_length {min_length}")
    for key, a in (("observations", obs), ("actions", act)):
        bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
        if bad.size:
            raise fail(f"key '{key}': row {int(bad[0])}: non-finite value (NaN or inf)")
    a_off = offsets - np.arange(n + 1)
    modes = arrays.get("modes")
    if modes is not None and (modes.ndim != 1 or modes.dtype.kind not in "iu" or len(modes) != n or
                              (modes.size and modes.min() < 0)):
        raise fail(f"key 'modes': must be {n} non-negative integers (one per episode), got {modes.dtype} {modes.shape}")
    names = arrays.get("mode_names")
    if names is not None and (names.dtype.kind not in "US" or names.ndim != 1):
        raise fail(f"key 'mode_names': must be a 1-D string array, got {names.dtype} {names.shape}")
    seeds = arrays.get("seeds")
    if seeds is not None and (seeds.shape != (n,) or seeds.dtype.kind not in "iu"):
        raise fail(f"key 'seeds': must be {n} integers (the reset seed of each episode), got {seeds.dtype} {seeds.shape}")
    return Recorded(observations=tuple(obs[offsets[i]:offsets[i + 1]] for i in range(n)),
                    actions=tuple(act[a_off[i]:a_off[i + 1]] for i in range(n)),
                    modes=None if modes is None else modes.astype(np.int64),
                    mode_names=None if names is None else tuple(str(v) for v in names.tolist()), source=path,
                    seeds=None if seeds is None else seeds.astype(np.int64))


def save_npz(rec: Recorded, path) -> None:
    """Write ``rec`` in the ``.npz`` format that ``demos`` reads (atomically; seeds kept)."""
    import io

    from common.atomic import atomic_write_bytes
    arrays = {"observations": np.concatenate(rec.observations), "actions": np.concatenate(rec.actions),
              "lengths": np.array([len(o) for o in rec.observations], dtype=np.int64)}
    if rec.modes is not None:
        arrays["modes"] = rec.modes
    if rec.mode_names is not None:
        arrays["mode_names"] = np.array(rec.mode_names, dtype=str)
    if rec.seeds is not None:
        arrays["seeds"] = rec.seeds
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


# ---------------------------------------------------------------------------------------------
# building the task
# ---------------------------------------------------------------------------------------------


def expert_set(rec: Recorded, spec: GymSpec, idx: np.ndarray, name: str, info: GymTaskInfo | None = None) -> ExpertSet:
    """Episodes ``idx`` of ``rec`` as an ExpertSet: observations as the states, the task's
    positions (for evaluation and figures), the actions."""
    idx = np.asarray(idx, dtype=np.int64)
    obs = tuple(rec.observations[i] for i in idx)
    info = info or GymTaskInfo()
    try:
        return ExpertSet(positions=tuple(info.episode_positions(spec, o) for o in obs), actions=tuple(rec.actions[i] for i in idx),
                         modes=None if rec.modes is None else rec.modes[idx], mode_names=rec.mode_names,
                         env=spec.name, source=f"{name}:{rec.source}", observations=obs)
    except ValueError as exc:
        raise DemoFileError(f"{rec.source}: {exc}") from None


def check_fits(rec: Recorded, spec: GymSpec) -> None:
    """A one-line DemoFileError when the demonstrations' sizes are not the environment's."""
    od, ad = rec.observations[0].shape[1], rec.actions[0].shape[1]
    if (od, ad) != (spec.obs_dim, spec.act_dim):
        raise DemoFileError(f"{rec.source}: observations have {od} values and actions {ad} per step; the "
                            f"environment {spec.name} has {spec.obs_dim} and {spec.act_dim}")


def check_config(cfg: TrainConfig, spec) -> None:
    if cfg.corrective_coef > 0:
        raise ConfigError(f"corrective_coef={cfg.corrective_coef}: the corrective term moves position histories, and "
                          f"the observation of {spec.name} is not one; set corrective_coef=0")


def probe(name: str, env_id: str, kwargs: dict, max_steps: int | None, module: str = "", **layout) -> GymSpec:
    try:
        return probe_gym_spec(name=name, env_id=env_id, kwargs=kwargs, max_steps=max_steps,
                              register=module or register_module(env_id), **layout)
    except GymEnvError as exc:
        raise ConfigError(str(exc)) from None


def build_gym_task(cfg: TrainConfig, spec: GymSpec, train: Recorded, heldout: Recorded | None, *,
                   info: GymTaskInfo | None = None) -> Task:
    """The Task of a Gymnasium environment: ``heldout`` None holds out a share of ``train``."""
    check_config(cfg, spec)
    check_fits(train, spec)
    n = len(train.observations)
    info = info or GymTaskInfo(mode_names=train.mode_names)
    if heldout is None:
        tr, ho = heldout_split(n, cfg, train.source)
        held_set = expert_set(train, spec, ho, "heldout", info)
        seeds = None if train.seeds is None else train.seeds[ho]
    else:
        check_fits(heldout, spec)
        tr = np.arange(n)
        held_set = expert_set(heldout, spec, np.arange(len(heldout.observations)), "heldout", info)
        seeds = heldout.seeds
    info = GymTaskInfo(**{**info.__dict__, "heldout_seeds": seeds})
    return Task(spec=spec, train=expert_set(train, spec, tr, "train", info), heldout=held_set, gym=info)


def load(cfg: TrainConfig, run_dir=None, *, log=print, must_have_manifold: bool = False) -> Task:
    if not cfg.demos:
        raise ConfigError(f"env={cfg.env!r} needs demonstrations: --demos DATASET (a local Minari dataset id or "
                          "directory, or an .npz of observations, actions and lengths)")
    rec = read_demos(cfg.demos, min_length=cfg.window)
    _, _, env_id = cfg.env.partition(":")
    if env_id:
        kwargs, max_steps = env_kwargs(cfg), cfg.max_steps or rec.max_steps
        if not cfg.env_kwargs and rec.env_id == env_id and rec.env_kwargs:
            kwargs = rec.env_kwargs
    else:
        if rec.env_id is None:
            raise ConfigError(f"{rec.source} records no environment; name it with --env gym:ID")
        env_id, kwargs = rec.env_id, (env_kwargs(cfg) if cfg.env_kwargs else (rec.env_kwargs or {}))
        max_steps = cfg.max_steps or rec.max_steps
    spec = probe(cfg.env if ":" in cfg.env else f"gym:{env_id}", env_id, kwargs, max_steps or None, cfg.env_module)
    log(f"environment gym:{env_id} ({spec.obs_dim} observation values, {spec.act_dim} action values, "
        f"time limit {spec.max_steps} steps); demonstrations from {rec.source}")
    return build_gym_task(cfg, spec, rec, None)
