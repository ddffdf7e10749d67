"""Bench helpers that decide what a number means (the timings themselves are never asserted)."""

from __future__ import annotations

import queue

import numpy as np

from learner.tools.bench import _env_alone_worker


class _Recorder:
    def __init__(self):
        self.actions = []

    def step(self, a):
        self.actions.append(np.array(a))
        return None, np.zeros(len(a), dtype=bool)

    def reset(self, mask=None):
        pass


class _Spec:
    act_low, act_high = (-1.0, -2.0), (1.0, 2.0)

    def __init__(self):
        self.env = _Recorder()

    def make_vec_env(self, n, rng):
        return self.env


def test_env_alone_steps_random_actions_in_the_bounds_or_zeros_as_the_task_asks():
    for mode in ("random", "zeros"):
        spec, q = _Spec(), queue.Queue()
        _env_alone_worker(spec, 3, 0.05, 0, q, mode)
        acts = np.concatenate(spec.env.actions)
        assert q.get() > 0 and acts.shape[1] == 2 and len(acts) >= 3
        if mode == "zeros":
            assert np.all(acts == 0)
        else:
            assert np.all(np.abs(acts[:, 0]) <= 1) and np.all(np.abs(acts[:, 1]) <= 2)
            assert acts[:, 1].std() > 0.5          # spread over the wider axis's bounds
