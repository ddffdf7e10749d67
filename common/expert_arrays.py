"""The flat, read-only view of an expert set that actors and learner share.

All expert steps are kept in two flat arrays (``states``, ``actions``) with per-trajectory
offsets. A *window* is ``window`` consecutive (s, a) steps of one trajectory; windows are
numbered globally (``0 .. num_windows-1``), so an actor can name the window its episode's z
came from with one integer and the learner can rebuild it exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.config import ConfigError
from common.demos import ExpertSet


@dataclass(frozen=True)
class ExpertArrays:
    """The flat, read-only view of an expert set that actors and learner share."""

    states: np.ndarray          # (M, obs_dim) float32
    actions: np.ndarray         # (M, act_dim) float32
    step_offsets: np.ndarray    # (N+1,) int64: trajectory i owns rows [o[i], o[i+1])
    window_offsets: np.ndarray  # (N+1,) int64: trajectory i owns windows [w[i], w[i+1])
    window: int

    @property
    def num_trajectories(self) -> int:
        return len(self.step_offsets) - 1

    @property
    def num_windows(self) -> int:
        return int(self.window_offsets[-1])

    def touch(self) -> int:
        """Read one byte of every memory page of the arrays, so that a process mapping them from
        Ray's shared object store has them all resident at once (an actor otherwise maps them a
        page at a time as its random windows reach them, and its RSS creeps up for half an hour,
        by up to their size per actor). Returns the bytes touched."""
        page = 4096
        for a in (self.states, self.actions, self.step_offsets, self.window_offsets):
            flat = a.reshape(-1).view(np.uint8)
            int(flat[::page].sum())
        return self.nbytes

    @property
    def nbytes(self) -> int:
        """Bytes of its arrays (what it occupies in Ray's object store)."""
        return sum(a.nbytes for a in (self.states, self.actions, self.step_offsets, self.window_offsets))

    @property
    def window_dim(self) -> int:
        return self.window * (self.states.shape[1] + self.actions.shape[1])

    def window_trajectory(self, idx: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.window_offsets, idx, side="right") - 1

    def window_rows(self, idx: np.ndarray) -> np.ndarray:
        """First flat step row of each window."""
        traj = self.window_trajectory(idx)
        return self.step_offsets[traj] + (idx - self.window_offsets[traj])

    def padded_trajectories(self, traj: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Whole trajectories ``traj``, zero-padded to the longest: states (n, L, obs_dim),
        actions (n, L, act_dim) float32, lengths (n,) int64."""
        traj = np.asarray(traj, dtype=np.int64)
        lens = self.step_offsets[traj + 1] - self.step_offsets[traj]
        L = int(lens.max())
        rows = self.step_offsets[traj][:, None] + np.minimum(np.arange(L)[None, :], lens[:, None] - 1)
        mask = (np.arange(L)[None, :] < lens[:, None])[..., None]
        obs = np.where(mask, self.states[rows], 0.0).astype(np.float32)
        act = np.where(mask, self.actions[rows], 0.0).astype(np.float32)
        return obs, act, lens

    def checked_window_index(self, idx: np.ndarray) -> np.ndarray:
        """``idx`` as int64, or IndexError if any window index is outside [0, num_windows)."""
        idx = np.asarray(idx, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_windows):
            raise IndexError(f"window index out of range [0, {self.num_windows})")
        return idx

    def window_features(self, idx: np.ndarray) -> np.ndarray:
        """(n, window*(obs_dim+act_dim)) float32, steps in time order, each step [s, a]."""
        idx = self.checked_window_index(idx)
        rows = self.window_rows(idx)[:, None] + np.arange(self.window)[None, :]
        feats = np.concatenate([self.states[rows], self.actions[rows]], axis=-1)
        return feats.reshape(len(idx), -1)


ADDRESS_WINDOWS = 8   # windows per demonstration in its address code (``address_windows``)


def address_windows(arrays: ExpertArrays, per: int = ADDRESS_WINDOWS) -> np.ndarray:
    """(N, per) int64: ``per`` windows of each demonstration, evenly spaced from its first window
    to its last (repeated where a demonstration has fewer windows than ``per``)."""
    first = arrays.window_offsets[:-1].astype(np.float64)
    last = arrays.window_offsets[1:].astype(np.float64) - 1.0
    frac = np.linspace(0.0, 1.0, per)[None, :]
    return np.rint(first[:, None] + frac * (last - first)[:, None]).astype(np.int64)


CODE_WINDOWS = {"window": 1, "demonstration": ADDRESS_WINDOWS}
"""Windows whose posteriors make one code, by ``episode_code``."""


def code_windows(arrays: ExpertArrays, idx: np.ndarray, per: int) -> np.ndarray:
    """(n, per) int64: the windows whose posteriors make the code of each window ``idx``: the
    window itself (``per`` = 1), or its demonstration's :func:`address_windows`."""
    idx = arrays.checked_window_index(idx)
    if per == 1:
        return idx[:, None]
    return address_windows(arrays, per)[arrays.window_trajectory(idx)]


def code_features(arrays: ExpertArrays, idx: np.ndarray, per: int, features=None) -> np.ndarray:
    """The encoder's input for the code of each window ``idx``: its features (n, window_dim)
    when ``per`` = 1, else those of its :func:`code_windows` (n, per, window_dim). ``features``
    maps window indices to their features (the arrays' own method by default)."""
    features = features or arrays.window_features
    if per == 1:
        return features(idx)
    sets = code_windows(arrays, idx, per)
    return features(sets.reshape(-1)).reshape(len(sets), per, arrays.window_dim)


def demonstration_codes(encode_mean, arrays: ExpertArrays, per: int = ADDRESS_WINDOWS) -> np.ndarray:
    """(N, latent) float64: each demonstration's address code, the mean over
    :func:`address_windows` of the encoder's mean code. ``encode_mean`` maps window indices (n,)
    to the encoder's means (n, latent). One window is a poor address where the modes' first
    windows look alike (modes that start near each other); the whole path tells them apart."""
    idx = address_windows(arrays, per)
    mu = np.asarray(encode_mean(idx.reshape(-1)), dtype=np.float64)
    return mu.reshape(idx.shape[0], idx.shape[1], -1).mean(axis=1)


def nearest_demonstration(z: np.ndarray, demo_codes: np.ndarray) -> np.ndarray:
    """``start_from_code``'s rule, shared by the actors and evaluation: for each code in ``z``
    (n, latent), the demonstration whose address code (``demo_codes`` (N, latent), from
    :func:`demonstration_codes`) is nearest."""
    z = np.asarray(z, dtype=np.float64)
    codes = np.asarray(demo_codes, dtype=np.float64)
    return ((z[:, None, :] - codes[None, :, :]) ** 2).sum(-1).argmin(axis=1)


def episode_constant_columns(arrays: ExpertArrays) -> tuple[int, ...]:
    """The observation columns that are constant within every demonstration but not the same in
    all of them: episode context (a goal drawn at reset, say) that the policy observes at every
    step. ``encoder_constants = "hide"`` keeps them out of the encoder's windows, so that a code
    describes how a demonstration behaves and not which episode it came from."""
    s = arrays.states
    if s.shape[0] == 0:
        return ()
    starts = arrays.step_offsets[:-1]
    first = s[starts]                                            # (N, obs_dim) each demo's first row
    owner = np.repeat(np.arange(arrays.num_trajectories), np.diff(arrays.step_offsets))
    within = np.all(s == first[owner], axis=0)                   # constant inside every demonstration
    between = np.any(first != first[:1], axis=0)                 # and not one value for all of them
    return tuple(int(c) for c in np.flatnonzero(within & between))


def build_expert_arrays(demos: ExpertSet, *, window: int, history: int) -> ExpertArrays:
    lengths = []
    states, actions = [], []
    acts = demos.action_arrays()
    for i in range(demos.num_trajectories):
        s = demos.states(i, history)
        a = acts[i]
        if len(s) < window:
            raise ConfigError(f"window={window}: trajectory {i} of {demos.source} has only {len(s)} steps; "
                              "the encoder window must fit in every trajectory (lower window)")
        states.append(s)
        actions.append(a)
        lengths.append(len(s))
    lengths = np.asarray(lengths, dtype=np.int64)
    step_offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    window_offsets = np.concatenate([[0], np.cumsum(lengths - window + 1)]).astype(np.int64)
    return ExpertArrays(
        states=np.ascontiguousarray(np.concatenate(states), dtype=np.float32),
        actions=np.ascontiguousarray(np.concatenate(actions), dtype=np.float32),
        step_offsets=step_offsets, window_offsets=window_offsets, window=window)
