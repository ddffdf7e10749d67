"""Expert sampling on the learner: windows, window pairs, expert (s, a) batches and whole-trajectory
batches, drawn from :class:`common.expert_arrays.ExpertArrays` with a generator of its own."""

from __future__ import annotations

import numpy as np

from common.expert_arrays import CODE_WINDOWS, ExpertArrays, code_features


class ExpertSampler:
    """Random draws from :class:`ExpertArrays` with a generator of its own."""

    def __init__(self, arrays: ExpertArrays, rng: np.random.Generator, weighting: str = "windows",
                 episode_code: str = "window") -> None:
        if weighting not in ("windows", "trajectories"):
            raise ValueError(f"weighting={weighting!r}: expected 'windows' or 'trajectories'")
        if episode_code not in CODE_WINDOWS:
            raise ValueError(f"episode_code={episode_code!r}: expected one of {sorted(CODE_WINDOWS)}")
        self.x = arrays
        self.code_per = CODE_WINDOWS[episode_code]
        self.rng = rng
        self.by_trajectory = weighting == "trajectories"
        self._lengths = np.diff(arrays.step_offsets)
        self._nwin = np.diff(arrays.window_offsets)
        self._joined: np.ndarray | None = None     # see window_features

    def window_features(self, idx: np.ndarray) -> np.ndarray:
        """:meth:`ExpertArrays.window_features` (the same array), made for the learner's bulk
        draws (~20,000 windows an update): one gather from a joined (s, a) copy of the expert
        steps by a table of each window's first row, built on first use (for circle ~45 MB, on
        the learner only; actors keep the plain method)."""
        if self._joined is None:
            x = self.x
            self._joined = np.concatenate([x.states, x.actions], axis=1)
            dtype = np.int32 if len(x.states) < 2**31 - x.window else np.int64
            self._first_row = x.window_rows(np.arange(x.num_windows)).astype(dtype)
            self._steps = np.arange(x.window, dtype=dtype)
        idx = self.x.checked_window_index(idx)
        rows = self._first_row[idx][:, None] + self._steps[None, :]
        return self._joined[rows].reshape(len(idx), self.x.window_dim)

    def code_features(self, idx: np.ndarray) -> np.ndarray:
        """The encoder's input for the code of each window ``idx``: its features (n, window_dim)
        under ``episode_code = "window"``, or those of its demonstration's address windows
        (n, 8, window_dim) under ``"demonstration"``."""
        return code_features(self.x, idx, self.code_per, self.window_features)

    def windows(self, n: int) -> np.ndarray:
        """n window indices, uniform over all windows (weighting 'windows'), or a trajectory
        uniformly and then a window in it (weighting 'trajectories')."""
        if self.by_trajectory:
            return self._window_in(self.rng.integers(0, self.x.num_trajectories, size=n))
        return self.rng.integers(0, self.x.num_windows, size=n)

    def _window_in(self, traj: np.ndarray) -> np.ndarray:
        return self.x.window_offsets[traj] + (self.rng.random(len(traj)) * self._nwin[traj]).astype(np.int64)

    def pairs(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """n window pairs: the first half from the same trajectory (Y=0), the rest from two
        different trajectories (Y=1). Returns (idx1, idx2, Y)."""
        i1, i2, y = self.pairs_batch(1, n)
        return i1[0], i2[0], y[0]

    def pairs_batch(self, k: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``k`` independent sets of :meth:`pairs` (n each) in one draw: (idx1, idx2, Y), each (k, n),
        every row half same-trajectory pairs (Y=0) then different-trajectory pairs (Y=1)."""
        n_same = n // 2
        n_diff = n - n_same
        N = self.x.num_trajectories
        if N < 2:
            raise ValueError("contrastive pairs need at least 2 expert trajectories")
        t_same = self.rng.integers(0, N, size=k * n_same)
        t1 = self.rng.integers(0, N, size=k * n_diff)
        t2 = (t1 + self.rng.integers(1, N, size=k * n_diff)) % N  # never equal to t1
        same = self._window_in(t_same).reshape(k, n_same)
        idx1 = np.concatenate([same, self._window_in(t1).reshape(k, n_diff)], axis=1)
        idx2 = np.concatenate([self._window_in(t_same).reshape(k, n_same), self._window_in(t2).reshape(k, n_diff)],
                              axis=1)
        y = np.broadcast_to(np.concatenate([np.zeros(n_same), np.ones(n_diff)]).astype(np.float32), (k, n)).copy()
        return idx1, idx2, y

    def expert_steps(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """n expert (s, a) rows and, for each, a window of the SAME trajectory for its z.
        Returns (states, actions, window indices)."""
        rows = self.rng.integers(0, len(self.x.states), size=n)
        traj = np.searchsorted(self.x.step_offsets, rows, side="right") - 1
        return self.x.states[rows], self.x.actions[rows], self._window_in(traj)

    def trajectory_steps(self, n_windows: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """n windows and, for each, ``steps`` rows drawn uniformly (with replacement) from the
        whole trajectory it was cut from: an unbiased estimate of the trajectory-mean NLL.
        Returns (window indices (n,), rows (n, steps))."""
        idx = self.windows(n_windows)
        traj = self.x.window_trajectory(idx)
        offs = (self.rng.random((n_windows, steps)) * self._lengths[traj][:, None]).astype(np.int64)
        return idx, self.x.step_offsets[traj][:, None] + offs
