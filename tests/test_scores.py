import math

import numpy as np
import pytest

from learner.eval import scores
from learner.eval.scores import (
    MinMseAccumulator,
    align,
    min_mse_to_candidates,
    mode_coverage,
    nearest_mode,
    normalize,
    position_bounds,
    r_mse,
    s_mse,
    silhouette,
    trajectory_mse,
)

GT3 = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])


# --------------------------------------------------------------- bounds / normalize


def test_position_bounds_over_all_points():
    a = np.array([[0.0, 5.0], [3.0, -1.0]])
    b = np.array([[-2.0, 2.0], [1.0, 7.0], [0.0, 0.0]])
    low, high = position_bounds([a, b])
    np.testing.assert_array_equal(low, [-2.0, -1.0])
    np.testing.assert_array_equal(high, [3.0, 7.0])


def test_normalize_known_bounds_and_zero_range():
    low = np.array([0.0, 10.0])
    high = np.array([2.0, 10.0])  # second dim has zero range -> divide by 1
    x = np.array([[1.0, 10.0], [2.0, 12.0], [0.0, 9.0]])
    np.testing.assert_allclose(normalize(x, low, high), [[0.5, 0.0], [1.0, 2.0], [0.0, -1.0]])


def test_denormalize_hand_values_and_round_trip():
    from learner.eval.scores import denormalize
    low, high = np.array([0.0, 10.0]), np.array([2.0, 10.0])
    np.testing.assert_allclose(denormalize(np.array([[0.5, 0.0], [1.0, 2.0]]), low, high), [[1.0, 10.0], [2.0, 12.0]])
    x = np.random.default_rng(3).normal(size=(2, 5, 2))
    np.testing.assert_allclose(denormalize(normalize(x, low, high), low, high), x)
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        denormalize(np.zeros((3, 3)), low, high)


def test_normalize_maps_expert_set_to_unit_box_and_batches():
    rng = np.random.default_rng(0)
    trajs = [rng.normal(size=(int(t), 3)) * [1, 10, 100] for t in (4, 7, 5)]
    low, high = position_bounds(trajs)
    allp = np.concatenate([normalize(t, low, high) for t in trajs])
    np.testing.assert_allclose(allp.min(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(allp.max(axis=0), 1.0, atol=1e-12)
    batch = np.stack([trajs[0], trajs[0]])
    np.testing.assert_allclose(normalize(batch, low, high)[1], normalize(trajs[0], low, high))


def test_normalize_bad_shapes():
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        normalize(np.zeros((3, 3)), np.zeros(2), np.ones(2))
    with pytest.raises(ValueError):
        normalize(np.zeros((3, 2)), np.zeros(2), np.ones(3))
    with pytest.raises(ValueError):
        normalize(np.zeros((3, 2)), np.ones(2), np.zeros(2))
    with pytest.raises(ValueError):
        position_bounds([])
    with pytest.raises(ValueError):
        position_bounds([np.zeros((2, 2)), np.zeros((2, 3))])


# --------------------------------------------------------------- align / mse


def test_align_truncate_and_pad():
    g = np.array([[0.0, 0.0], [1.0, 1.0]])
    np.testing.assert_array_equal(align(g, 4), [[0, 0], [1, 1], [1, 1], [1, 1]])
    np.testing.assert_array_equal(align(g, 1), [[0, 0]])
    np.testing.assert_array_equal(align(g, 2), g)
    with pytest.raises(ValueError):
        align(g, 0)
    with pytest.raises(ValueError):
        align(np.zeros(3), 2)


def test_trajectory_mse_same_length_by_hand():
    gen = np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]])
    # every y differs by 1 -> 3 squared errors of 1 over 6 entries
    assert trajectory_mse(GT3, gen) == pytest.approx(0.5)


def test_trajectory_mse_pad_with_last_point_by_hand():
    gen = np.array([[0.0, 0.0], [2.0, 0.0]])  # stopped early: -> (0,0),(2,0),(2,0)
    # diffs: (0,0), (1,0), (0,0) -> 1 / 6
    assert trajectory_mse(GT3, gen) == pytest.approx(1.0 / 6.0)


def test_trajectory_mse_truncate_by_hand():
    gen = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 2.0], [9.0, 9.0], [9.0, 9.0]])
    # only the first 3 points count: diffs (0,0),(0,0),(0,2) -> 4 / 6
    assert trajectory_mse(GT3, gen) == pytest.approx(2.0 / 3.0)


def test_trajectory_mse_is_not_symmetric_in_length():
    short = np.array([[0.0, 0.0]])
    # gt=short: only the first point of GT3 counts -> 0
    assert trajectory_mse(short, GT3) == 0.0
    # gt=GT3: short is padded -> diffs (0,0),(1,0),(2,0) -> 5 / 6
    assert trajectory_mse(GT3, short) == pytest.approx(5.0 / 6.0)


def test_trajectory_mse_bad_inputs():
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        trajectory_mse(GT3, np.zeros((3, 3)))
    with pytest.raises(ValueError):
        trajectory_mse(GT3, np.zeros((0, 2)))
    with pytest.raises(ValueError):
        trajectory_mse(np.zeros(3), GT3)
    with pytest.raises(ValueError, match="non-finite"):
        trajectory_mse(GT3, np.full((3, 2), np.nan))


# --------------------------------------------------------------- r_mse / s_mse

GT_A = np.array([[0.0], [0.0], [0.0]])
CANDS_A = np.array(
    [
        [[1.0], [1.0], [1.0]],  # 1
        [[0.0], [0.0], [3.0]],  # 9/3 = 3
        [[0.5], [0.5], [0.5]],  # 0.25  <- closest
    ]
)
GT_B = np.array([[1.0], [2.0], [3.0]])
CANDS_B = [
    np.array([[1.0], [2.0], [5.0]]),  # 4/3
    np.array([[1.0], [3.0]]),  # padded 1,3,3 -> 1/3  <- closest
    np.array([[2.0], [3.0], [4.0], [5.0]]),  # truncated 2,3,4 -> 1
]


def test_min_mse_to_candidates_array_and_list():
    assert min_mse_to_candidates(GT_A, CANDS_A) == (pytest.approx(0.25), 2)
    val, idx = min_mse_to_candidates(GT_B, CANDS_B)
    assert idx == 1 and val == pytest.approx(1.0 / 3.0)
    # agrees with trajectory_mse one by one
    for gt, cands in ((GT_A, list(CANDS_A)), (GT_B, CANDS_B)):
        each = [trajectory_mse(gt, c) for c in cands]
        assert min_mse_to_candidates(gt, cands) == (pytest.approx(min(each)), int(np.argmin(each)))


def test_min_mse_ties_go_to_lowest_index():
    cands = np.stack([GT3 + 1, GT3, GT3])
    assert min_mse_to_candidates(GT3, cands) == (0.0, 1)


def test_r_mse_hand_example_and_s_mse_same_formula():
    expected = (0.25 + 1.0 / 3.0) / 2.0  # 7/24
    assert r_mse([GT_A, GT_B], [CANDS_A, CANDS_B]) == pytest.approx(expected)
    assert s_mse([GT_A, GT_B], [CANDS_A, CANDS_B]) == pytest.approx(expected)


def test_r_mse_bad_inputs():
    with pytest.raises(ValueError, match="2 trajectories"):
        r_mse([GT_A, GT_B], [CANDS_A])
    with pytest.raises(ValueError, match=r"\(3, 3, 2\)"):
        r_mse([GT_A], [np.zeros((3, 3, 2))])
    with pytest.raises(ValueError):
        r_mse([GT_A], [np.zeros((3, 3))])
    with pytest.raises(ValueError):
        r_mse([], [])
    with pytest.raises(ValueError):
        min_mse_to_candidates(GT_A, np.zeros((0, 3, 1)))


def test_chunked_paths_match(monkeypatch):
    rng = np.random.default_rng(1)
    gt = rng.random((6, 2))
    cands = rng.random((9, 8, 2))
    ref = min_mse_to_candidates(gt, cands)
    monkeypatch.setattr(scores, "_CHUNK_ELEMENTS", 1)
    assert min_mse_to_candidates(gt, cands) == ref


# --------------------------------------------------------------- accumulator


def _random_problem(seed=2, n=5, k=7):
    rng = np.random.default_rng(seed)
    gts = [rng.random((int(rng.integers(3, 9)), 2)) for _ in range(n)]
    recons = [[rng.random((int(rng.integers(1, 11)), 2)) for _ in range(k)] for _ in range(n)]
    return gts, recons


def test_accumulator_matches_r_mse_in_chunks():
    gts, recons = _random_problem()
    n, k = len(gts), len(recons[0])
    pairs = [(i, j) for j in range(k) for i in range(n)]  # per-gt order = candidate order
    acc = MinMseAccumulator(gts)
    assert len(acc) == n
    for s in range(0, len(pairs), 4):
        chunk = pairs[s : s + 4]
        acc.update(np.array([i for i, _ in chunk]), [recons[i][j] for i, j in chunk])
    assert acc.mean() == pytest.approx(r_mse(gts, recons))
    for i in range(n):
        val, idx = min_mse_to_candidates(gts[i], recons[i])
        assert acc.values()[i] == pytest.approx(val)
        assert acc.best_indices()[i] == idx
    np.testing.assert_array_equal(acc.counts(), np.full(n, k))


def test_accumulator_array_batches_any_order():
    rng = np.random.default_rng(3)
    gts = [rng.random((5, 3)) for _ in range(4)]
    gen = rng.random((4, 6, 4, 3))  # 6 candidates per gt, 4 points (padded to 5)
    acc = MinMseAccumulator(gts)
    order = rng.permutation(24)
    gi, ci = order // 6, order % 6
    for s in range(0, 24, 5):
        acc.update(gi[s : s + 5], gen[gi[s : s + 5], ci[s : s + 5]])
    assert acc.mean() == pytest.approx(r_mse(gts, list(gen)))


def test_accumulator_validation_and_missing():
    acc = MinMseAccumulator([GT3, GT3])
    acc.update(np.array([0]), GT3[None])
    assert np.isinf(acc.values()[1])
    with pytest.raises(ValueError, match="no candidate"):
        acc.mean()
    with pytest.raises(ValueError, match=r"\(2, 3, 2\)"):
        acc.update(np.array([0]), np.zeros((2, 3, 2)))
    with pytest.raises(ValueError):
        acc.update(np.array([2]), np.zeros((1, 3, 2)))
    with pytest.raises(ValueError):
        acc.update(np.array([0]), np.zeros((1, 3, 5)))
    with pytest.raises(ValueError):
        acc.update(np.array([0.0]), np.zeros((1, 3, 2)))
    acc.update(np.array([], dtype=int), np.zeros((0, 3, 2)))
    acc.update(np.array([1, 1]), np.stack([GT3 + 1.0, GT3 + 0.5]))
    assert acc.values()[1] == pytest.approx(0.25)
    assert acc.best_indices()[1] == 1
    assert acc.mean() == pytest.approx(0.125)


# --------------------------------------------------------------- modes


def _line(y, t=6, x0=0.0):
    return np.stack([np.linspace(x0, 1.0, t), np.full(t, y)], axis=1)


def test_nearest_mode_obvious_toy():
    refs = [_line(0.0), _line(0.1, t=8), _line(5.0), _line(5.2, t=4), _line(10.0)]
    ref_modes = np.array([0, 0, 1, 1, 2])
    samples = [_line(0.3), _line(4.6, t=3), _line(9.0, t=10), _line(0.05, t=2), _line(5.1)]
    np.testing.assert_array_equal(nearest_mode(samples, refs, ref_modes), [0, 1, 2, 0, 1])
    # array input and tiny chunks give the same answer
    same = np.stack([_line(0.3), _line(5.1)])
    np.testing.assert_array_equal(nearest_mode(same, refs, ref_modes), [0, 1])


def test_nearest_mode_matches_bruteforce(monkeypatch):
    rng = np.random.default_rng(4)
    refs = [rng.random((int(rng.integers(2, 7)), 2)) for _ in range(12)]
    modes = rng.integers(0, 3, size=12)
    samples = [rng.random((int(rng.integers(1, 8)), 2)) for _ in range(15)]
    brute = [modes[int(np.argmin([trajectory_mse(r, s) for r in refs]))] for s in samples]
    np.testing.assert_array_equal(nearest_mode(samples, refs, modes), brute)
    monkeypatch.setattr(scores, "_CHUNK_ELEMENTS", 1)
    np.testing.assert_array_equal(nearest_mode(samples, refs, modes), brute)


def test_nearest_mode_bad_inputs():
    refs = [_line(0.0), _line(1.0)]
    with pytest.raises(ValueError, match=r"\(3,\)"):
        nearest_mode([_line(0.0)], refs, np.array([0, 1, 2]))
    with pytest.raises(ValueError):
        nearest_mode([np.zeros((3, 3))], refs, np.array([0, 1]))
    with pytest.raises(ValueError):
        nearest_mode([_line(0.0)], refs, np.array([0.0, 1.0]))


def test_mode_coverage_shares_sum_to_one():
    cov = mode_coverage(np.array([0, 0, 1, 2]), 4)
    assert cov == [0.5, 0.25, 0.25, 0.0]
    assert math.isclose(sum(cov), 1.0)
    rng = np.random.default_rng(5)
    cov = mode_coverage(rng.integers(0, 3, size=257), 3)
    assert len(cov) == 3 and math.isclose(sum(cov), 1.0)
    with pytest.raises(ValueError):
        mode_coverage(np.array([0, 3]), 3)
    with pytest.raises(ValueError):
        mode_coverage(np.array([], dtype=int), 3)
    with pytest.raises(ValueError):
        mode_coverage(np.array([[0, 1]]), 3)


# --------------------------------------------------------------- silhouette


def _naive_silhouette(x, labels):
    n = len(x)
    s = np.zeros(n)
    for i in range(n):
        same = [j for j in range(n) if labels[j] == labels[i] and j != i]
        if not same:
            continue
        a = np.mean([np.linalg.norm(x[i] - x[j]) for j in same])
        b = min(
            np.mean([np.linalg.norm(x[i] - x[j]) for j in range(n) if labels[j] == other])
            for other in set(labels.tolist()) - {labels[i]}
        )
        s[i] = (b - a) / max(a, b) if max(a, b) > 0 else 0.0
    return float(np.mean(s))


def test_silhouette_hand_example_four_points():
    pts = np.array([[0.0, 0.0], [0.0, 1.0], [4.0, 0.0], [4.0, 1.0]])
    labels = np.array([0, 0, 1, 1])
    # every point: a = 1, b = (4 + sqrt(17)) / 2 -> s = 1 - a / b
    expected = 1.0 - 2.0 / (4.0 + math.sqrt(17.0))
    assert silhouette(pts, labels) == pytest.approx(expected, rel=1e-12)


def test_silhouette_singleton_gets_zero():
    pts = np.array([[0.0], [1.0], [5.0]])
    # s = 0.8 (a=1, b=5), 0.75 (a=1, b=4), 0 (singleton)
    assert silhouette(pts, np.array(["a", "a", "b"])) == pytest.approx((0.8 + 0.75) / 3)


def test_silhouette_matches_naive_on_random(monkeypatch):
    rng = np.random.default_rng(6)
    x = rng.normal(size=(40, 3))
    labels = rng.integers(0, 3, size=40)
    x[labels == 1] += 1.5
    ref = _naive_silhouette(x, labels)
    assert silhouette(x, labels) == pytest.approx(ref, rel=1e-10, abs=1e-12)
    monkeypatch.setattr(scores, "_CHUNK_ELEMENTS", 50)  # force many row chunks
    assert silhouette(x, labels) == pytest.approx(ref, rel=1e-10, abs=1e-12)


def test_silhouette_large_n_and_errors():
    rng = np.random.default_rng(7)
    labels = rng.integers(0, 4, size=3000)
    x = rng.normal(size=(3000, 2)) + labels[:, None] * 3.0
    val = silhouette(x, labels)
    assert 0.0 < val <= 1.0
    with pytest.raises(ValueError, match="2 distinct"):
        silhouette(x, np.zeros(3000, dtype=int))
    with pytest.raises(ValueError, match=r"\(3000,\)"):
        silhouette(x, labels[:10])
    with pytest.raises(ValueError):
        silhouette(x[:, 0], labels)


def test_precision_hand_made_trajectories():
    refs = [np.zeros((4, 2)), np.ones((4, 2))]
    samples = [np.zeros((4, 2)) + 0.01,          # MSE 1e-4 to ref 0: precise
               np.ones((4, 2)) - 0.02,           # MSE 4e-4 to ref 1: precise
               np.full((4, 2), 0.5),             # half way between the two: MSE 0.25 to both
               np.zeros((2, 2))]                 # stops early: padded with its last point, MSE 0
    assert scores.precision(samples, refs, 1e-3) == pytest.approx(3 / 4)
    assert scores.precision(samples, refs, 1e-4) == pytest.approx(1 / 4)   # strict: 1e-4 is not < 1e-4
    idx, mse = scores.nearest_reference(samples, refs)
    assert list(idx) == [0, 1, 0, 0]             # the tie at 0.5 goes to the lowest index
    assert mse == pytest.approx([1e-4, 4e-4, 0.25, 0.0])
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="threshold"):
            scores.precision(samples, refs, bad)


def test_precision_by_mode_hand_made():
    modes = np.array([0, 0, 0, 2, 2])
    mse = np.array([1e-4, 5e-3, 2e-4, 9e-4, 1e-3])
    # mode 0: two of three below 1e-3; mode 1: no sample; mode 2: 9e-4 < 1e-3, 1e-3 is not
    assert scores.precision_by_mode(modes, mse, 1e-3, 3) == [pytest.approx(2 / 3), None, pytest.approx(0.5)]
    with pytest.raises(ValueError, match="shape"):
        scores.precision_by_mode(modes, mse[:4], 1e-3, 3)
    with pytest.raises(ValueError, match="threshold"):
        scores.precision_by_mode(modes, mse, 0.0, 3)
    with pytest.raises(ValueError, match="range"):
        scores.precision_by_mode(modes, mse, 1e-3, 2)


def test_path_distance_against_a_naive_double_loop():
    from learner.eval.scores import path_distance
    rng = np.random.default_rng(4)
    a, b = rng.standard_normal((7, 2)), rng.standard_normal((11, 2))

    def one_way(p, q):
        return sum(min(float(np.hypot(*(x - y))) for y in q) for x in p) / len(p)
    assert path_distance(a, b) == pytest.approx(max(one_way(a, b), one_way(b, a)), rel=1e-12)
    assert path_distance(a, b) == pytest.approx(path_distance(b, a), rel=1e-12)
    # the same path travelled at another speed, and NaN padding, cost nothing
    line = np.linspace([0.0, 0.0], [1.0, 0.0], 5)
    slow = np.concatenate([np.repeat(line, 2, axis=0), np.full((3, 2), np.nan)])
    assert path_distance(line, slow) == 0.0
    # a parallel path 0.25 away
    assert path_distance(line, line + [0.0, 0.25]) == pytest.approx(0.25)
    with pytest.raises(ValueError):
        path_distance(np.full((3, 2), np.nan), line)


def test_resample_by_hand():
    from learner.eval.scores import resample
    t = np.array([[0.0, 0.0], [1.0, 2.0], [2.0, 4.0]])
    np.testing.assert_allclose(resample(t, 5), [[0, 0], [0.5, 1], [1, 2], [1.5, 3], [2, 4]])


def test_kmeans_and_clusters_find_three_groups():
    from learner.eval.scores import cluster_trajectories, kmeans
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(c, 0.05, (20, 2)) for c in ((0, 0), (3, 0), (0, 3))])
    labels, inertia = kmeans(x, 3, np.random.default_rng(1))
    assert sorted(np.bincount(labels).tolist()) == [20, 20, 20] and inertia < 60 * 2 * 0.05 ** 2 * 2
    t = np.linspace(0, 1, 40)[:, None]
    shapes = [np.hstack([t, 0 * t]), np.hstack([t, t]), np.hstack([t, -t])]
    trajs = [s + rng.normal(0, 0.01, s.shape) for s in shapes for _ in range(8)]
    c = cluster_trajectories(trajs)
    assert c["k"] == 3 and c["silhouette"] > 0.8
    assert [len(set(c["labels"][i * 8:(i + 1) * 8])) for i in range(3)] == [1, 1, 1]


def test_departures_and_the_runaway_report_against_hand_values():
    from learner.eval.scores import departures, runaway_report
    ref = np.zeros((5, 2))
    on = np.zeros((5, 2))
    off = np.zeros((5, 2))
    off[3:, 0] = 0.2                     # leaves at step 3: squared error (0.04 + 0) / 2 = 0.02
    short = np.array([[0.0, 0.0], [0.0, 0.1]])   # padded with its last point: error 0.005 from step 1
    first, errors = departures([on, off, short], [ref], np.zeros(3, dtype=int), 0.01)
    assert first.tolist() == [-1, 3, -1]
    np.testing.assert_allclose(errors[1], [0, 0, 0, 0.02, 0.02])
    np.testing.assert_allclose(errors[2], [0, 0.005, 0.005, 0.005, 0.005])
    mse = np.array([0.0, 0.008, 0.004])
    rep = runaway_report([on, off, short], [ref], np.zeros(3, dtype=int), mse, 0.006,
                         np.array([[0.1, 0.0], [3.0, 4.0], [0.0, 1.0]]))
    assert rep["imprecise"] == 1 and rep["samples"] == 3
    assert rep["departure_fraction_quartiles"] == [0.75, 0.75, 0.75]        # step 3 of 4
    assert rep["z_norm_quartiles_imprecise"] == [5.0, 5.0, 5.0]
    assert rep["z_norm_quartiles_precise"] == [0.325, 0.55, 0.775]          # |z| 0.1 and 1.0
    assert rep["early_error_quartiles"][1] == pytest.approx(0.0)               # steps 0-1: on the path
    assert rep["late_error_quartiles"][1] == pytest.approx((0 + 0.02 + 0.02) / 3 / 0.006, abs=1e-4)


def test_reference_scores_and_heldout_self_precision_against_naive_loops():
    from common.demos import ExpertSet
    from learner.eval.reference import heldout_self_precision, score_reference
    rng = np.random.default_rng(5)
    held = ExpertSet(positions=tuple(rng.normal(size=(n, 2)).cumsum(0) * 0.1 for n in (6, 9, 7)), actions=None,
                     modes=np.array([0, 1, 1]), mode_names=("a", "b"), env="custom", source="held")
    ref = ExpertSet(positions=tuple(rng.normal(size=(n, 2)).cumsum(0) * 0.1 for n in (8, 5, 10, 4)), actions=None,
                    modes=None, mode_names=None, env="custom", source="ref")
    low, high = np.array([-1.0, -1.0]), np.array([1.0, 3.0])
    gts = [(p - low) / (high - low) for p in held.positions]
    got = score_reference(ref, held, gts, low, high, samples=3, threshold=2e-3, source="x")

    def fit(q, length):               # cut, or pad with the last point
        return q[:length] if len(q) >= length else np.vstack([q, np.repeat(q[-1:], length - len(q), 0)])

    def moved(r, start, length):      # translated to the start, normalized, fitted to the length
        return fit((np.asarray(r) - r[0] + start - low) / (high - low), length)
    s = [min(np.mean((g - moved(r, h[0], len(g))) ** 2) for r in ref.positions[:3])
         for g, h in zip(gts, held.positions)]
    assert got["s_mse_x1e3"] == pytest.approx(1e3 * np.mean(s), rel=1e-12)
    near = []
    for i in range(3):      # the held-out lengths differ: the sample keeps its whole length
        cand = moved(ref.positions[i], held.positions[i][0], len(ref.positions[i]))
        errs = [np.mean((g - fit(cand, len(g))) ** 2) for g in gts]
        near.append((int(np.argmin(errs)), min(errs)))
    assert got["precision"] == pytest.approx(np.mean([e < 2e-3 for _, e in near]))
    shares = np.bincount([held.modes[j] for j, _ in near], minlength=2) / 3
    assert got["mode_coverage"] == {"a": shares[0], "b": shares[1]}
    # own starts (start_from_code runs): the samples keep their start and length; S-MSE as before
    own = score_reference(ref, held, gts, low, high, samples=3, threshold=2e-3, source="x", own_starts=True)
    mine = [(np.asarray(r) - low) / (high - low) for r in ref.positions[:3]]
    errs = [[np.mean((g - fit(c, len(g))) ** 2) for g in gts] for c in mine]
    assert own["precision"] == pytest.approx(np.mean([min(e) < 2e-3 for e in errs]))
    assert own["s_mse_x1e3"] == got["s_mse_x1e3"]
    assert own["mode_coverage"]["a"] == pytest.approx(np.mean([held.modes[int(np.argmin(e))] == 0 for e in errs]))
    # the held-out set scored against itself: every trajectory, translated to its own start, is exact
    same = score_reference(held, held, gts, low, high, samples=3, threshold=1e-12, source="x")
    assert same["s_mse_x1e3"] == pytest.approx(0.0, abs=1e-20) and same["precision"] == 1.0
    # held-out self precision by hand: [0, 0], [0, 0.1] and [1, 1] (1-D, two points each)
    g3 = [np.array([[0.0], [0.0]]), np.array([[0.0], [0.1]]), np.array([[1.0], [1.0]])]
    # nearest others: 0 -> 1: (0 + 0.01) / 2 = 0.005; 1 -> 0: 0.005; 2 -> 1: (1 + 0.81) / 2 = 0.905
    hs = heldout_self_precision(g3, threshold=0.01)
    assert hs["share"] == pytest.approx(2 / 3) and hs["median_mse"] == pytest.approx(0.005)


def test_reference_precision_keeps_the_whole_sample_where_lengths_differ():
    """Two held-out trajectories from one start, a short one going up and a long one going right.
    A copy of the long one, scored for the short one's start, matches the long one exactly when it
    keeps its length; cut to the short one's length it would match neither."""
    from common.demos import ExpertSet
    from learner.eval.reference import score_reference
    up = np.array([[0.0, 0.0], [0.0, 0.1], [0.0, 0.2]])
    right = np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.0], [0.3, 0.0], [0.4, 0.0], [0.5, 0.0]])
    held = ExpertSet(positions=(up, right), actions=None, modes=np.array([0, 1]), mode_names=("up", "right"),
                     env="custom", source="held")
    ref = ExpertSet(positions=(right, up), actions=None, modes=None, mode_names=None, env="custom", source="ref")
    low, high = np.array([0.0, 0.0]), np.array([1.0, 1.0])
    gts = [p.copy() for p in held.positions]
    got = score_reference(ref, held, gts, low, high, samples=2, threshold=1e-6, source="x")
    assert got["precision"] == 1.0 and got["mode_coverage"] == {"up": 0.5, "right": 0.5}
    # equal lengths: a sample is cut to the length of the trajectory whose start it uses, as before
    held2 = ExpertSet(positions=(right[:3], up), actions=None, modes=np.array([0, 1]), mode_names=("a", "b"),
                      env="custom", source="held")
    got2 = score_reference(ref, held2, [p.copy() for p in held2.positions], low, high, samples=2, threshold=1e-6,
                           source="x")
    assert got2["precision"] == 1.0
