"""Evaluation metrics shared by every model (mmgail and the baselines).

Everything here is plain numpy.  A trajectory is an array of positions with
shape ``(T, d)``.  Positions are normalized per dimension with the min/max of
the expert set (:func:`position_bounds`, :func:`normalize`); the MSE
functions expect inputs that are already normalized.

MSE between a ground-truth trajectory ``gt`` (``T`` points) and a generated
one ``gen`` is the mean over steps and dimensions of
``(gt - align(gen, T)) ** 2``, where :func:`align` truncates ``gen`` to ``T``
points or pads it with its last point (a rollout that stopped early).

* R-MSE (:func:`r_mse`): for each held-out trajectory the closest of its own
  reconstructions, averaged over trajectories.
* S-MSE (:func:`s_mse`): the same formula applied to samples drawn from the
  prior and rolled out from each trajectory's start.
* :class:`MinMseAccumulator`: the same running minimum, fed in chunks.
* :func:`nearest_mode` / :func:`mode_coverage`: which expert mode each
  sample is closest to, and the share of samples per mode.
* :func:`precision`: the share of samples within an MSE threshold of some
  reference trajectory.
* :func:`silhouette`: mean silhouette coefficient of encoder means by mode.

Invalid inputs (wrong rank, mismatched shapes or dimensions, empty sets,
non-finite values) raise ``ValueError`` naming the argument and its shape.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from common.clusters import best_kmeans, kmeans, silhouette  # noqa: F401  (part of this module's API)

__all__ = [
    "position_bounds",
    "normalize",
    "denormalize",
    "align",
    "trajectory_mse",
    "min_mse_to_candidates",
    "r_mse",
    "s_mse",
    "nearest_reference",
    "nearest_mode",
    "precision",
    "mode_coverage",
    "silhouette",
    "MinMseAccumulator",
]

# Upper bound on the size (in float64 elements) of temporary difference
# arrays built by the vectorized code paths (~32 MiB).
_CHUNK_ELEMENTS = 4_000_000


# ---------------------------------------------------------------------------
# validation helpers
# ---------------------------------------------------------------------------


def _check_finite(arr: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values (shape {arr.shape})")


def _as_traj(x, name: str, dim: int | None = None, *, finite: bool = True) -> np.ndarray:
    """Return ``x`` as a float64 ``(T, d)`` array with ``T >= 1`` (and finite values, unless
    ``finite=False``)."""
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} is not a numeric array: {exc}") from None
    if arr.ndim != 2:
        raise ValueError(f"{name} must have shape (T, d), got shape {arr.shape}")
    if arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"{name} must have at least one point and one dimension, got shape {arr.shape}")
    if dim is not None and arr.shape[1] != dim:
        raise ValueError(f"{name} has {arr.shape[1]} dimensions, expected {dim} (shape {arr.shape})")
    if finite:
        _check_finite(arr, name)
    return arr


def as_trajectory_list(trajs, name: str, dim: int | None = None, *, finite: bool = True) -> list[np.ndarray]:
    """Validate a non-empty sequence of ``(T_i, d)`` trajectories sharing ``d`` (a list of arrays or
    one ``(N, T, d)`` array); float64 copies. Errors name ``name`` and the offending shape."""
    if isinstance(trajs, np.ndarray) and not (trajs.dtype == object and trajs.ndim == 1):
        if trajs.ndim != 3:
            raise ValueError(f"{name} must be a sequence of (T, d) arrays or a (N, T, d) array, got shape {trajs.shape}")
        trajs = list(trajs)
    else:
        try:
            trajs = list(trajs)
        except TypeError:
            raise ValueError(f"{name} must be a sequence of (T, d) arrays") from None
    if not trajs:
        raise ValueError(f"{name} is empty")
    out = []
    for i, t in enumerate(trajs):
        arr = _as_traj(t, f"{name}[{i}]", dim, finite=finite)
        if dim is None:
            dim = arr.shape[1]
        out.append(arr)
    return out


def _batch_align(gens: np.ndarray, length: int) -> np.ndarray:
    """Align a ``(B, T', d)`` batch to ``length`` points (truncate or pad)."""
    t = gens.shape[1]
    if t >= length:
        return gens[:, :length]
    pad = np.repeat(gens[:, -1:], length - t, axis=1)
    return np.concatenate([gens, pad], axis=1)


def _aligned_stack(cands, length: int, dim: int, name: str) -> np.ndarray:
    """Turn candidates into a ``(K, length, dim)`` array.

    ``cands`` is either a ``(K, T', dim)`` array or a non-empty sequence of
    ``(T'_k, dim)`` arrays (lengths may differ).
    """
    if isinstance(cands, np.ndarray) and cands.dtype != object:
        arr = np.asarray(cands, dtype=np.float64)
        if arr.ndim != 3:
            raise ValueError(f"{name} must have shape (K, T, d), got shape {arr.shape}")
        if arr.shape[0] < 1 or arr.shape[1] < 1:
            raise ValueError(f"{name} must hold at least one candidate with at least one point, got shape {arr.shape}")
        if arr.shape[2] != dim:
            raise ValueError(f"{name} has {arr.shape[2]} dimensions, expected {dim} (shape {arr.shape})")
        _check_finite(arr, name)
        return _batch_align(arr, length)
    items = as_trajectory_list(cands, name, dim)
    return np.stack([_batch_align(c[None], length)[0] for c in items])


def _mse_to_batch(gt: np.ndarray, batch: np.ndarray) -> np.ndarray:
    """MSE of ``gt`` (T, d) against each of an aligned ``(K, T, d)`` batch."""
    k, t, d = batch.shape
    out = np.empty(k, dtype=np.float64)
    step = max(1, _CHUNK_ELEMENTS // max(1, t * d))
    for s in range(0, k, step):
        diff = batch[s : s + step] - gt[None]
        out[s : s + step] = np.mean(diff * diff, axis=(1, 2))
    return out


# ---------------------------------------------------------------------------
# normalization and alignment
# ---------------------------------------------------------------------------


def position_bounds(trajs: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension min and max over every point of ``trajs``.

    ``trajs`` is a non-empty sequence of ``(T_i, d)`` arrays (or one
    ``(N, T, d)`` array).  Returns ``(low, high)``, each of shape ``(d,)``.
    """
    items = as_trajectory_list(trajs, "trajs")
    low = np.min([t.min(axis=0) for t in items], axis=0)
    high = np.max([t.max(axis=0) for t in items], axis=0)
    return low, high


def _bounds(low, high) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(low, dtype=np.float64)
    hi = np.asarray(high, dtype=np.float64)
    if lo.ndim != 1 or hi.shape != lo.shape or lo.size < 1:
        raise ValueError(f"low and high must be 1-D arrays of equal length, got shapes {lo.shape} and {hi.shape}")
    _check_finite(lo, "low")
    _check_finite(hi, "high")
    if np.any(hi < lo):
        raise ValueError(f"high must be >= low in every dimension (low={lo}, high={hi})")
    return lo, hi


def normalize(traj, low, high) -> np.ndarray:
    """Map positions to ``(x - low) / (high - low)`` per dimension.

    A dimension with zero range is divided by 1 instead.  ``traj`` may have
    any leading shape as long as its last axis has ``d == len(low)`` entries
    (``(T, d)`` for one trajectory, ``(K, T, d)`` for a batch).
    """
    lo, hi = _bounds(low, high)
    arr = np.asarray(traj, dtype=np.float64)
    if arr.ndim < 1 or arr.shape[-1] != lo.shape[0]:
        raise ValueError(f"traj must end with a dimension of size {lo.shape[0]} to match low/high, got shape {arr.shape}")
    span = hi - lo
    span = np.where(span == 0, 1.0, span)
    return (arr - lo) / span


def denormalize(traj, low, high) -> np.ndarray:
    """The inverse of :func:`normalize`: ``x * (high - low) + low`` per dimension (a dimension
    with zero range is multiplied by 1)."""
    lo, hi = _bounds(low, high)
    arr = np.asarray(traj, dtype=np.float64)
    if arr.ndim < 1 or arr.shape[-1] != lo.shape[0]:
        raise ValueError(f"traj must end with a dimension of size {lo.shape[0]} to match low/high, got shape {arr.shape}")
    span = hi - lo
    return arr * np.where(span == 0, 1.0, span) + lo


def ragged(trajs: Sequence[np.ndarray]) -> bool:
    """Whether the trajectories differ in length."""
    return len({len(t) for t in trajs}) > 1


def align(gen: np.ndarray, length: int) -> np.ndarray:
    """Truncate ``gen`` (T', d) to ``length`` points, or pad it with its last point."""
    arr = _as_traj(gen, "gen")
    if isinstance(length, bool) or int(length) != length or int(length) < 1:
        raise ValueError(f"length must be a positive integer, got {length!r}")
    return _batch_align(arr[None], int(length))[0]


# ---------------------------------------------------------------------------
# MSE metrics
# ---------------------------------------------------------------------------


def trajectory_mse(gt, gen) -> float:
    """Mean over steps and dimensions of ``(gt - align(gen, len(gt))) ** 2``."""
    g = _as_traj(gt, "gt")
    x = _as_traj(gen, "gen", g.shape[1])
    diff = g - _batch_align(x[None], g.shape[0])[0]
    return float(np.mean(diff * diff))


def min_mse_to_candidates(gt, cands) -> tuple[float, int]:
    """MSE to the closest candidate and that candidate's index.

    ``cands`` is a ``(K, T', d)`` array or a sequence of ``(T'_k, d)``
    arrays.  Ties go to the lowest index.
    """
    g = _as_traj(gt, "gt")
    batch = _aligned_stack(cands, g.shape[0], g.shape[1], "cands")
    mses = _mse_to_batch(g, batch)
    idx = int(np.argmin(mses))
    return float(mses[idx]), idx


def _mean_min_mse(gts, cand_sets, gts_name: str, cands_name: str) -> float:
    g_list = as_trajectory_list(gts, gts_name)
    try:
        n_sets = len(cand_sets)
    except TypeError:
        raise ValueError(f"{cands_name} must be a sequence with one candidate set per trajectory") from None
    if n_sets != len(g_list):
        raise ValueError(f"{cands_name} has {n_sets} candidate sets but {gts_name} has {len(g_list)} trajectories")
    total = 0.0
    for i, g in enumerate(g_list):
        batch = _aligned_stack(cand_sets[i], g.shape[0], g.shape[1], f"{cands_name}[{i}]")
        total += float(np.min(_mse_to_batch(g, batch)))
    return total / len(g_list)


def r_mse(gts: Sequence[np.ndarray], recons: Sequence[np.ndarray]) -> float:
    """Reconstruction MSE.

    For each ground truth ``gts[i]`` (T_i, d), the smallest MSE among its own
    reconstructions ``recons[i]`` (K, T', d); the mean over ``i``.
    """
    return _mean_min_mse(gts, recons, "gts", "recons")


def s_mse(gts: Sequence[np.ndarray], samples_per_gt: Sequence[np.ndarray]) -> float:
    """Sampling MSE: same formula as :func:`r_mse`.

    ``samples_per_gt[i]`` (K, T', d) are trajectories generated from prior
    samples z ~ N(0, I), rolled out from the start of ``gts[i]``.
    """
    return _mean_min_mse(gts, samples_per_gt, "gts", "samples_per_gt")


class MinMseAccumulator:
    """Running minimum MSE for ``N`` ground-truth trajectories.

    Candidates are fed in chunks with :meth:`update`; the result matches
    :func:`r_mse` / :func:`s_mse` on the same candidates.

    >>> acc = MinMseAccumulator(gts)                 # doctest: +SKIP
    >>> acc.update(np.array([0, 0, 1]), gen_batch)   # doctest: +SKIP
    >>> acc.mean()                                   # doctest: +SKIP
    """

    def __init__(self, gts: Sequence[np.ndarray]):
        self._gts = as_trajectory_list(gts, "gts")
        self._dim = self._gts[0].shape[1]
        n = len(self._gts)
        self._best = np.full(n, np.inf)
        self._best_index = np.full(n, -1, dtype=np.int64)
        self._counts = np.zeros(n, dtype=np.int64)
        # group ground truths by length so each group is one stacked array
        lengths = np.array([g.shape[0] for g in self._gts])
        self._length_of = lengths
        self._stack: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for length in np.unique(lengths):
            members = np.flatnonzero(lengths == length)
            pos = np.full(n, -1, dtype=np.int64)
            pos[members] = np.arange(len(members))
            self._stack[int(length)] = (np.stack([self._gts[m] for m in members]), pos)

    def __len__(self) -> int:
        return len(self._gts)

    def update(self, gt_index, generated) -> None:
        """Feed ``generated[b]`` as a candidate for ground truth ``gt_index[b]``.

        ``gt_index`` is a ``(B,)`` integer array; ``generated`` is a
        ``(B, T', d)`` array or a sequence of ``B`` arrays ``(T'_b, d)``.
        """
        idx = np.asarray(gt_index)
        if idx.ndim != 1:
            raise ValueError(f"gt_index must have shape (B,), got shape {idx.shape}")
        if idx.size and not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"gt_index must hold integers, got dtype {idx.dtype}")
        idx = idx.astype(np.int64)
        n = len(self._gts)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise ValueError(f"gt_index values must lie in [0, {n}), got range [{idx.min()}, {idx.max()}]")

        if isinstance(generated, np.ndarray) and generated.dtype != object:
            gen = np.asarray(generated, dtype=np.float64)
            if gen.ndim != 3 or gen.shape[0] != idx.shape[0] or gen.shape[2] != self._dim or gen.shape[1] < 1:
                raise ValueError(
                    f"generated must have shape (B={idx.shape[0]}, T, d={self._dim}) with T >= 1, got shape {gen.shape}"
                )
            _check_finite(gen, "generated")
            items = None
        else:
            if len(generated) != idx.shape[0]:
                raise ValueError(f"generated has {len(generated)} trajectories but gt_index has {idx.shape[0]} entries")
            if idx.shape[0] == 0:
                return
            items = as_trajectory_list(generated, "generated", self._dim)
            gen = None
        if idx.shape[0] == 0:
            return

        # order in which candidates arrive, per ground truth (for best_index)
        ordinal = np.empty(idx.shape[0], dtype=np.int64)
        seen: dict[int, int] = {}
        for b, i in enumerate(idx.tolist()):
            c = seen.get(i, int(self._counts[i]))
            ordinal[b] = c
            seen[i] = c + 1

        mses = np.empty(idx.shape[0], dtype=np.float64)
        lengths = self._length_of[idx]
        for length in np.unique(lengths):
            length = int(length)
            sel = np.flatnonzero(lengths == length)
            stacked, pos = self._stack[length]
            target = stacked[pos[idx[sel]]]
            if gen is not None:
                cand = _batch_align(gen[sel], length)
            else:
                cand = np.stack([_batch_align(items[b][None], length)[0] for b in sel])
            step = max(1, _CHUNK_ELEMENTS // max(1, length * self._dim))
            for s in range(0, len(sel), step):
                diff = cand[s : s + step] - target[s : s + step]
                mses[sel[s : s + step]] = np.mean(diff * diff, axis=(1, 2))

        # sequential min per entry keeps "first candidate wins" on ties
        for b in range(idx.shape[0]):
            i = idx[b]
            if mses[b] < self._best[i]:
                self._best[i] = mses[b]
                self._best_index[i] = ordinal[b]
        np.add.at(self._counts, idx, 1)

    def values(self) -> np.ndarray:
        """Running min MSE per ground truth (``inf`` where none was fed yet)."""
        return self._best.copy()

    def best_indices(self) -> np.ndarray:
        """For each ground truth, the position (in feed order) of its best candidate; -1 if none."""
        return self._best_index.copy()

    def counts(self) -> np.ndarray:
        """Number of candidates fed per ground truth."""
        return self._counts.copy()

    def mean(self) -> float:
        """Mean of :meth:`values`; ``ValueError`` if some ground truth has no candidate."""
        missing = np.flatnonzero(self._counts == 0)
        if missing.size:
            raise ValueError(
                f"{missing.size} of {len(self._gts)} ground truths have no candidate yet (first: {missing[:5].tolist()})"
            )
        return float(np.mean(self._best))


# ---------------------------------------------------------------------------
# modes
# ---------------------------------------------------------------------------


def nearest_reference(samples: Sequence[np.ndarray], refs: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """For each sample, the closest reference trajectory and its MSE.

    Closeness is ``trajectory_mse(ref, sample)`` (the sample is aligned to
    the reference's length).  Ties go to the lowest reference index.
    Returns ``(index, mse)``, each of shape ``(S,)``.
    """
    ref_list = as_trajectory_list(refs, "refs")
    dim = ref_list[0].shape[1]
    sample_list = as_trajectory_list(samples, "samples", dim)
    n_s = len(sample_list)

    best = np.full(n_s, np.inf)
    best_ref = np.zeros(n_s, dtype=np.int64)
    ref_lengths = np.array([r.shape[0] for r in ref_list])
    for length in np.unique(ref_lengths):
        length = int(length)
        members = np.flatnonzero(ref_lengths == length)
        r = np.stack([ref_list[m] for m in members])  # (J, L, d)
        s = np.stack([_batch_align(x[None], length)[0] for x in sample_list])  # (S, L, d)
        step = max(1, _CHUNK_ELEMENTS // max(1, len(members) * length * dim))
        for a in range(0, n_s, step):
            diff = s[a : a + step, None] - r[None]  # (c, J, L, d)
            m = np.mean(diff * diff, axis=(2, 3))  # (c, J)
            j = np.argmin(m, axis=1)
            val = m[np.arange(m.shape[0]), j]
            cand_ref = members[j]
            cur = best[a : a + step]
            cur_ref = best_ref[a : a + step]
            better = (val < cur) | ((val == cur) & (cand_ref < cur_ref))
            best[a : a + step] = np.where(better, val, cur)
            best_ref[a : a + step] = np.where(better, cand_ref, cur_ref)
    return best_ref, best


def nearest_mode(samples: Sequence[np.ndarray], refs: Sequence[np.ndarray], ref_modes) -> np.ndarray:
    """Mode of the closest reference trajectory (:func:`nearest_reference`) for each sample.
    Returns an ``(S,)`` integer array."""
    modes = _check_modes(ref_modes, len(as_trajectory_list(refs, "refs")))
    return modes[nearest_reference(samples, refs)[0]].astype(np.int64)


def _check_modes(ref_modes, n_refs: int) -> np.ndarray:
    modes = np.asarray(ref_modes)
    if modes.ndim != 1 or modes.shape[0] != n_refs:
        raise ValueError(f"ref_modes must have shape ({n_refs},), got shape {modes.shape}")
    if not np.issubdtype(modes.dtype, np.integer):
        raise ValueError(f"ref_modes must hold integers, got dtype {modes.dtype}")
    return modes


def precision(samples: Sequence[np.ndarray], refs: Sequence[np.ndarray], threshold: float) -> float:
    """Share of samples whose MSE to the closest reference trajectory is below ``threshold``
    (a generated trajectory that reproduces SOME demonstration counts; one between the
    demonstrated modes does not)."""
    if not (np.isfinite(threshold) and threshold > 0):
        raise ValueError(f"threshold must be a positive finite number, got {threshold!r}")
    _, mse = nearest_reference(samples, refs)
    return float(np.mean(mse < threshold))


def precision_by_mode(sample_modes, mse, threshold: float, num_modes: int) -> list[float | None]:
    """Per mode m: the share of the samples assigned to m (their closest reference is of mode m)
    whose MSE to that reference is below ``threshold``; None for a mode with no sample. Says
    WHICH mode is drawn imprecisely when :func:`precision` is low."""
    if not (np.isfinite(threshold) and threshold > 0):
        raise ValueError(f"threshold must be a positive finite number, got {threshold!r}")
    shares = mode_coverage(sample_modes, num_modes)          # validates the modes
    m, err = np.asarray(sample_modes), np.asarray(mse, dtype=np.float64)
    if err.shape != m.shape:
        raise ValueError(f"mse must have the shape of sample_modes {m.shape}, got {err.shape}")
    return [None if shares[k] == 0 else float(np.mean(err[m == k] < threshold)) for k in range(len(shares))]


def mode_coverage(sample_modes, num_modes: int) -> list[float]:
    """Share of samples per mode (length ``num_modes``, sums to 1)."""
    if isinstance(num_modes, bool) or int(num_modes) != num_modes or int(num_modes) < 1:
        raise ValueError(f"num_modes must be a positive integer, got {num_modes!r}")
    num_modes = int(num_modes)
    m = np.asarray(sample_modes)
    if m.ndim != 1 or m.shape[0] == 0:
        raise ValueError(f"sample_modes must be a non-empty 1-D array, got shape {m.shape}")
    if not np.issubdtype(m.dtype, np.integer):
        raise ValueError(f"sample_modes must hold integers, got dtype {m.dtype}")
    if m.min() < 0 or m.max() >= num_modes:
        raise ValueError(f"sample_modes values must lie in [0, {num_modes}), got range [{m.min()}, {m.max()}]")
    counts = np.bincount(m, minlength=num_modes)
    return [float(c) / m.shape[0] for c in counts]


# ---------------------------------------------------------------------------
# latent separation
# ---------------------------------------------------------------------------


def path_distance(a, b) -> float:
    """Symmetric mean nearest-point distance between two paths (T_a, d) and (T_b, d): the mean,
    over the points of each path, of the euclidean distance to the nearest point of the other,
    the larger of the two means. It ignores timing (a slower pass along the same path is at 0)
    and NaN rows (padding after an episode's end)."""
    pa = np.asarray(a, dtype=np.float64)
    pb = np.asarray(b, dtype=np.float64)
    if pa.ndim != 2 or pb.ndim != 2 or pa.shape[1] != pb.shape[1]:
        raise ValueError(f"paths must be (T, d) with the same d, got shapes {pa.shape} and {pb.shape}")
    pa = pa[np.all(np.isfinite(pa), axis=1)]
    pb = pb[np.all(np.isfinite(pb), axis=1)]
    if not len(pa) or not len(pb):
        raise ValueError("path_distance: a path has no finite point")
    d = np.sqrt(((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1))
    return float(max(d.min(axis=1).mean(), d.min(axis=0).mean()))


# ---------------------------------------------------------------------------
# clusters of unlabeled trajectories (a user's data without mode labels)
# ---------------------------------------------------------------------------

def resample(traj, points: int) -> np.ndarray:
    """A (T, d) trajectory at ``points`` evenly spaced times (linear interpolation), (points, d)."""
    t = _as_traj(traj, "traj")
    if points < 2:
        raise ValueError(f"points must be >= 2, got {points}")
    src = np.linspace(0.0, 1.0, len(t)) if len(t) > 1 else np.zeros(1)
    dst = np.linspace(0.0, 1.0, points)
    return np.stack([np.interp(dst, src, t[:, j]) for j in range(t.shape[1])], axis=1)


def cluster_trajectories(trajs: Sequence[np.ndarray], *, k_max: int = 8, points: int = 32,
                         seed: int = 0) -> dict:
    """Group unlabeled trajectories: each resampled to ``points`` times and flattened, k-means for
    k = 2 .. k_max, the k with the largest silhouette kept. Returns labels, k and silhouette (k = 1
    and silhouette None when there are fewer than 3 trajectories)."""
    feats = np.stack([resample(t, points).reshape(-1) for t in trajs])
    n = len(feats)
    if n < 3:
        return {"labels": np.zeros(n, dtype=np.int64), "k": 1, "silhouette": None}
    best = best_kmeans(feats, k_max, np.random.default_rng([seed, 31]))
    if best is None:
        return {"labels": np.zeros(n, dtype=np.int64), "k": 1, "silhouette": None}
    return {"labels": best[0], "k": best[1], "silhouette": float(best[2])}


def departures(samples: Sequence[np.ndarray], refs: Sequence[np.ndarray], nearest: np.ndarray,
               threshold: float) -> tuple[np.ndarray, list[np.ndarray]]:
    """Where each sample leaves its nearest reference: the first time step at which the squared
    error (mean over the dimensions) to ``refs[nearest[i]]``, time-aligned to the reference's
    length, exceeds ``threshold`` (-1 if it never does), and the per-step errors themselves."""
    ref_list = as_trajectory_list(refs, "refs")
    sample_list = as_trajectory_list(samples, "samples", ref_list[0].shape[1])
    nearest = np.asarray(nearest, dtype=np.int64)
    if nearest.shape != (len(sample_list),):
        raise ValueError(f"nearest must have one index per sample ({len(sample_list)}), got shape {nearest.shape}")
    first = np.full(len(sample_list), -1, dtype=np.int64)
    errors = []
    for i, (s, j) in enumerate(zip(sample_list, nearest)):
        r = ref_list[int(j)]
        e = np.mean((align(s, len(r)) - r) ** 2, axis=1)
        over = np.flatnonzero(e > threshold)
        if over.size:
            first[i] = int(over[0])
        errors.append(e)
    return first, errors


def runaway_report(samples: Sequence[np.ndarray], refs: Sequence[np.ndarray], nearest: np.ndarray,
                   nearest_mse: np.ndarray, threshold: float, z: np.ndarray) -> dict:
    """How the imprecise samples (MSE to the nearest reference >= ``threshold``) go wrong, for the
    question "where do bad samples leave the path": the share of the path travelled when each
    first leaves it (quartiles), whether the error grows (its mean over the first and the last
    half of the path, in units of ``threshold``) and whether they come from the prior's tails
    (|z| quartiles, beside the precise samples')."""
    nearest_mse = np.asarray(nearest_mse, dtype=np.float64)
    bad = nearest_mse >= threshold
    first, errors = departures(samples, refs, nearest, threshold)
    lengths = np.array([len(e) for e in errors])
    znorm = np.linalg.norm(np.asarray(z, dtype=np.float64), axis=1)

    def q(v):
        return [round(float(x), 4) for x in np.quantile(v, [0.25, 0.5, 0.75])] if len(v) else None
    early = np.array([e[: max(1, len(e) // 2)].mean() for e in errors]) / threshold
    late = np.array([e[len(e) // 2:].mean() for e in errors]) / threshold
    return {"imprecise": int(bad.sum()), "samples": int(len(bad)),
            "departure_fraction_quartiles": q(first[bad] / np.maximum(lengths[bad] - 1, 1)),
            "early_error_quartiles": q(early[bad]), "late_error_quartiles": q(late[bad]),
            "z_norm_quartiles_imprecise": q(znorm[bad]), "z_norm_quartiles_precise": q(znorm[~bad]),
            "mse_quartiles_imprecise": q(nearest_mse[bad])}
