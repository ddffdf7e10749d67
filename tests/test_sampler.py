import numpy as np
import pytest

from common.demos import ExpertSet
from learner.data.task import generate_experts
from common.expert_arrays import build_expert_arrays
from learner.algo.sampler import ExpertSampler


def _toy_set(lengths=(7, 5, 9)):
    pos = []
    for i, L in enumerate(lengths):
        t = np.arange(L, dtype=np.float64)
        pos.append(np.stack([t + 100 * i, -t], axis=1))
    return ExpertSet(positions=tuple(pos), actions=None, modes=np.arange(len(lengths)),
                     mode_names=tuple(f"m{i}" for i in range(len(lengths))), env="custom", source="toy")


def test_window_numbering_and_features():
    es = _toy_set()
    x = build_expert_arrays(es, window=3, history=2)
    # steps per trajectory = points - 1: 6, 4, 8 -> windows 4, 2, 6
    assert list(x.step_offsets) == [0, 6, 10, 18]
    assert list(x.window_offsets) == [0, 4, 6, 12]
    assert x.num_windows == 12
    # window 5 is trajectory 1, start step 1
    assert x.window_trajectory(np.array([0, 3, 4, 5, 6, 11])).tolist() == [0, 0, 1, 1, 2, 2]
    f = x.window_features(np.array([5]))[0].reshape(3, -1)   # per step: state(2 points x 2) + action(2)
    # trajectory 1 positions: (100 + t, -t); state at step k (history 2) = [p_{k-1}, p_k]
    for j, k in enumerate([1, 2, 3]):
        expect_state = [100 + k - 1, -(k - 1), 100 + k, -k]
        np.testing.assert_allclose(f[j, :4], expect_state)
        np.testing.assert_allclose(f[j, 4:], [1.0, -1.0])  # displacement action
    with pytest.raises(IndexError):
        x.window_features(np.array([12]))


def test_sampler_window_features_equal_the_arrays():
    """The learner's gather (joined copy, first-row table) gives the arrays' features exactly,
    for every window of a ragged set, repeated and shuffled indices included, and the same error."""
    x = build_expert_arrays(_toy_set((7, 5, 9, 4)), window=3, history=2)
    s = ExpertSampler(x, np.random.default_rng(0))
    idx = np.concatenate([np.arange(x.num_windows), np.random.default_rng(1).integers(0, x.num_windows, 50)])
    got = s.window_features(idx)
    assert got.dtype == np.float32 and got.shape == (len(idx), x.window_dim)
    np.testing.assert_array_equal(got, x.window_features(idx))
    assert s.window_features(np.array([], dtype=np.int64)).shape == (0, x.window_dim)
    for bad in ([x.num_windows], [-1]):
        with pytest.raises(IndexError):
            s.window_features(np.array(bad))


def test_too_short_trajectory_is_an_error():
    es = _toy_set(lengths=(7, 3))
    with pytest.raises(ValueError, match="trajectory 1"):
        build_expert_arrays(es, window=3, history=2)


def test_pair_labels_match_trajectories():
    es = generate_experts("circle", per_mode=8, seed=0)
    x = build_expert_arrays(es, window=4, history=5)
    s = ExpertSampler(x, np.random.default_rng(0))
    i1, i2, y = s.pairs(400)
    t1, t2 = x.window_trajectory(i1), x.window_trajectory(i2)
    assert y.sum() == 200
    np.testing.assert_array_equal(y == 1, t1 != t2)
    assert np.all(i1[y == 0] >= 0) and np.all(i2 < x.num_windows)


def test_expert_steps_windows_come_from_same_trajectory():
    es = _toy_set()
    x = build_expert_arrays(es, window=3, history=2)
    s = ExpertSampler(x, np.random.default_rng(1))
    states, actions, win = s.expert_steps(300)
    # trajectory i has x coordinates 100*i + t, so the state tells the trajectory
    traj_of_state = (states[:, -2] // 100).astype(int)
    np.testing.assert_array_equal(traj_of_state, x.window_trajectory(win))


def test_trajectory_steps_cover_whole_trajectory():
    es = _toy_set()
    x = build_expert_arrays(es, window=3, history=2)
    s = ExpertSampler(x, np.random.default_rng(2))
    idx, rows = s.trajectory_steps(200, 30)
    traj = x.window_trajectory(idx)
    lo, hi = x.step_offsets[traj][:, None], x.step_offsets[traj + 1][:, None]
    assert np.all((rows >= lo) & (rows < hi))
    # rows reach outside the window itself (whole trajectory, not just the window)
    start = x.window_rows(idx)[:, None]
    assert np.any((rows < start) | (rows >= start + 3))
    # every step of trajectory 2 gets drawn
    t2 = rows[traj == 2].ravel()
    assert set(t2.tolist()) == set(range(10, 18))


def test_pairs_batch_rows_are_independent_pair_sets():
    demos = generate_experts("circle", 6, 0)
    arrays = build_expert_arrays(demos, window=4, history=5)
    s = ExpertSampler(arrays, np.random.default_rng(3))
    i1, i2, y = s.pairs_batch(5, 10)
    assert i1.shape == i2.shape == y.shape == (5, 10)
    t1, t2 = arrays.window_trajectory(i1), arrays.window_trajectory(i2)
    assert (y[:, :5] == 0).all() and (y[:, 5:] == 1).all()
    assert (t1[:, :5] == t2[:, :5]).all() and (t1[:, 5:] != t2[:, 5:]).all()
    assert len({tuple(r) for r in i1}) == 5          # each step gets its own draw
    # one set drawn by pairs() is the same stream as a batch of one
    a = ExpertSampler(arrays, np.random.default_rng(9)).pairs(10)
    b = ExpertSampler(arrays, np.random.default_rng(9)).pairs_batch(1, 10)
    for x, z in zip(a, b):
        np.testing.assert_array_equal(x, z[0])


def test_trajectory_weighting_gives_each_demonstration_the_same_share():
    """A long and a short demonstration: windows alike draw them ~ by length; 'trajectories' half
    and half, and the window stays inside the chosen trajectory."""
    from common.expert_arrays import build_expert_arrays
    from learner.algo.sampler import ExpertSampler
    long_, short = np.cumsum(np.ones((91, 2)), 0), np.cumsum(np.ones((11, 2)), 0)
    es = ExpertSet(positions=(long_, short), actions=None, modes=None, mode_names=None, env="custom", source="t")
    x = build_expert_arrays(es, window=4, history=2)         # 87 and 7 windows
    by_win = ExpertSampler(x, np.random.default_rng(0)).windows(20000)
    by_traj = ExpertSampler(x, np.random.default_rng(0), "trajectories").windows(20000)
    share = lambda idx: float(np.mean(x.window_trajectory(idx) == 1))   # noqa: E731
    assert abs(share(by_win) - 7 / 94) < 0.01 and abs(share(by_traj) - 0.5) < 0.02
    assert by_traj.min() >= 0 and by_traj.max() < x.num_windows
    with pytest.raises(ValueError):
        ExpertSampler(x, np.random.default_rng(0), "episodes")
