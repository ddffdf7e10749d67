"""k-means and the silhouette coefficient, in numpy: the evaluation groups unlabeled trajectories
with them, and the learner's blend term finds the modes' centres in the latent space."""

from __future__ import annotations

import numpy as np

_CHUNK_ELEMENTS = 4_000_000


def _check_finite(arr: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values (shape {arr.shape})")


def silhouette(points, labels) -> float:
    """Mean silhouette coefficient with euclidean distances (exact, O(n^2)).

    For point ``i`` with mean intra-cluster distance ``a`` (over the other
    members of its cluster) and smallest mean distance ``b`` to another
    cluster, ``s_i = (b - a) / max(a, b)``; points in singleton clusters get
    0.  Distances are computed in row chunks so ``n`` in the thousands fits
    in a few tens of MiB.  Fewer than two distinct labels -> ``ValueError``.
    """
    x = np.asarray(points, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"points must have shape (n, k) with n, k >= 1, got shape {x.shape}")
    _check_finite(x, "points")
    lab = np.asarray(labels)
    if lab.ndim != 1 or lab.shape[0] != x.shape[0]:
        raise ValueError(f"labels must have shape ({x.shape[0]},), got shape {lab.shape}")
    uniq, inv = np.unique(lab, return_inverse=True)
    inv = inv.reshape(-1)
    n_clusters = uniq.shape[0]
    if n_clusters < 2:
        raise ValueError(f"silhouette needs at least 2 distinct labels, got {n_clusters}")

    n, k = x.shape
    sizes = np.bincount(inv, minlength=n_clusters).astype(np.float64)
    onehot = np.zeros((n, n_clusters), dtype=np.float64)
    onehot[np.arange(n), inv] = 1.0

    scores = np.empty(n, dtype=np.float64)
    step = max(1, _CHUNK_ELEMENTS // max(1, n * k))
    for s in range(0, n, step):
        block = x[s : s + step]
        diff = block[:, None, :] - x[None, :, :]  # (c, n, k)
        dist = np.sqrt(np.sum(diff * diff, axis=2))  # (c, n)
        sums = dist @ onehot  # (c, C): total distance to each cluster
        own = inv[s : s + step]
        rows = np.arange(block.shape[0])
        own_size = sizes[own]
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.where(own_size > 1, sums[rows, own] / np.maximum(own_size - 1, 1), 0.0)
            mean_other = sums / sizes[None, :]
        mean_other[rows, own] = np.inf
        b = np.min(mean_other, axis=1)
        denom = np.maximum(a, b)
        with np.errstate(divide="ignore", invalid="ignore"):
            sc = np.where(denom > 0, (b - a) / np.where(denom > 0, denom, 1.0), 0.0)
        sc[own_size <= 1] = 0.0
        scores[s : s + step] = sc
    return float(np.mean(scores))


def kmeans(x, k: int, rng: np.random.Generator, *, restarts: int = 4, iters: int = 100) -> tuple[np.ndarray, float]:
    """Labels (n,) and inertia of the best of ``restarts`` k-means runs (k-means++ starts, Lloyd steps)."""
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    if not 1 <= k <= n:
        raise ValueError(f"k must be between 1 and the number of points ({n}), got {k}")
    best_labels, best = None, np.inf
    for _ in range(restarts):
        centres = [x[rng.integers(n)]]
        for _ in range(1, k):
            d2 = np.min(((x[:, None] - np.array(centres)[None]) ** 2).sum(-1), axis=1)
            p = d2 / d2.sum() if d2.sum() > 0 else np.full(n, 1.0 / n)
            centres.append(x[rng.choice(n, p=p)])
        c = np.array(centres)
        labels = np.zeros(n, dtype=np.int64)
        for it in range(iters):
            d2 = ((x[:, None] - c[None]) ** 2).sum(-1)
            new = d2.argmin(1)
            if it and np.array_equal(new, labels):
                break
            labels = new
            for j in range(k):
                if np.any(labels == j):
                    c[j] = x[labels == j].mean(0)
        inertia = float(((x - c[labels]) ** 2).sum())
        if inertia < best:
            best_labels, best = labels.copy(), inertia
    return best_labels, best


def best_kmeans(x, k_max: int, rng: np.random.Generator, *, restarts: int = 4
                ) -> tuple[np.ndarray, int, float] | None:
    """k-means for k = 2 .. min(k_max, n - 1), the k with the largest silhouette kept (the first on
    a tie): (labels, k, silhouette), or None when no k gives two groups (fewer than 3 points)."""
    x = np.asarray(x, dtype=np.float64)
    best = None
    for k in range(2, min(k_max, len(x) - 1) + 1):
        labels, _ = kmeans(x, k, rng, restarts=restarts)
        if len(np.unique(labels)) < 2:
            continue
        s = silhouette(x, labels)
        if best is None or s > best[2]:
            best = (labels, k, s)
    return best
