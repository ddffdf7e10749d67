"""How the policy's behaviour changes along a straight line in the latent space between two modes.

For every pair of modes (a, b), K codes are spaced evenly on the segment from mode a's mean code
to mode b's (the encoder means of held-out windows; mode labels are used here only). Each code
is rolled out, and two things are measured along the segment:

- **progress**: the rollout's relative distance to the two end rollouts,
  ``d(x_k, x_0) / (d(x_k, x_0) + d(x_k, x_K))`` with ``d`` the time-aligned MSE of normalized
  positions: 0 at mode a's end, 1 at mode b's. Every task has it.
- **features** the task defines (``interpolation_features`` in its module): circle the fitted
  radius and centre, traffic the exit heading, motion the stride speed (from the
  cadence and the hip's swing), the cadence and the swing.

From each sequence come ``monotone`` (no step against the direction of the whole change beyond
2 % of it) and ``largest_step_share``: the largest change between neighbouring codes as a share of
the whole change (1.0 is a switch in one step; 1 / (K - 1) is an even blend).
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

MONOTONE_SLACK = 0.02
"""A step against the direction of the whole change of up to this share of it still counts as monotone."""


def segment(za: np.ndarray, zb: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(alphas, codes) of ``k`` evenly spaced codes from ``za`` to ``zb``, both ends included."""
    if k < 2:
        raise ValueError(f"an interpolation needs at least 2 codes, got {k}")
    alpha = np.linspace(0.0, 1.0, k)
    return alpha, (1.0 - alpha)[:, None] * np.asarray(za)[None] + alpha[:, None] * np.asarray(zb)[None]


def smoothness(values: Sequence[float]) -> dict:
    """Monotonicity and the largest neighbour step (as a share of the whole change) of a sequence."""
    v = np.asarray(values, dtype=np.float64)
    if v.size < 2 or not np.all(np.isfinite(v)):
        return {"change": None, "largest_step_share": None, "monotone": False}
    change = float(v[-1] - v[0])
    steps = np.diff(v)
    if abs(change) < 1e-12:
        return {"change": 0.0, "largest_step_share": None, "monotone": bool(np.all(steps == 0))}
    along = steps * np.sign(change)
    return {"change": change, "largest_step_share": float(np.max(np.abs(steps)) / abs(change)),
            "monotone": bool(np.all(along >= -MONOTONE_SLACK * abs(change)))}


def relative_progress(trajectories: np.ndarray) -> np.ndarray:
    """Each trajectory's relative distance to the first and the last: d0 / (d0 + d1), with d the
    time-aligned mean squared distance of the (T, d) points. 0 for the first, 1 for the last."""
    x = np.asarray(trajectories, dtype=np.float64)
    d0 = ((x - x[0]) ** 2).sum(-1).mean(-1)
    d1 = ((x - x[-1]) ** 2).sum(-1).mean(-1)
    total = d0 + d1
    return np.where(total > 0, d0 / np.where(total > 0, total, 1.0), 0.0)


def mode_pairs(names: Sequence[str], present: Sequence[int]) -> list[tuple[int, int]]:
    """Every unordered pair of the modes present, in label order."""
    ms = sorted(int(m) for m in present)
    return [(a, b) for i, a in enumerate(ms) for b in ms[i + 1:]]


def interpolate_pairs(means: np.ndarray, wmodes: np.ndarray, names: Sequence[str], *, k: int,
                      rollout: Callable[[np.ndarray], np.ndarray],
                      normalize: Callable[[np.ndarray], np.ndarray],
                      features: Callable[[np.ndarray], dict[str, float]] | None) -> list[dict]:
    """One record per pair of modes: codes, progress, the task's features and their smoothness.

    ``rollout(z)`` returns (K, T, d) raw positions for K codes, ``normalize`` maps them to the
    evaluation's normalized units, ``features`` maps one raw (T, d) trajectory to named values."""
    out = []
    for a, b in mode_pairs(names, np.unique(wmodes)):
        za, zb = means[wmodes == a].mean(0), means[wmodes == b].mean(0)
        alpha, z = segment(za, zb, k)
        pos = rollout(z)
        progress = relative_progress(normalize(pos))
        rec = {"from": names[a], "to": names[b], "alpha": alpha.tolist(), "z": z.tolist(),
               "progress": progress.tolist(), "progress_smoothness": smoothness(progress)}
        if features is not None:
            per = [features(p) for p in pos]
            feats = {name: [f[name] for f in per] for name in per[0]}
            rec["features"] = feats
            rec["feature_smoothness"] = {name: smoothness(v) for name, v in feats.items()}
        rec["_positions"] = pos          # for the figure; dropped before the JSON
        out.append(rec)
    return out


def summary(pairs: list[dict], primary: str | Callable[[dict], str] | None) -> dict:
    """The worst pair: the largest step share and whether every pair is monotone, on the task's
    primary feature where it has one and it changes between the two modes, else on progress.
    ``primary`` is a feature name, or a function of a pair's features that names one."""
    worst, all_mono, used = 0.0, True, []
    for p in pairs:
        name = primary(p["features"]) if callable(primary) and "features" in p else primary
        s = p.get("feature_smoothness", {}).get(name) if name else None
        if s is None or s["largest_step_share"] is None:
            s, name = p["progress_smoothness"], "progress"
        used.append(name)
        worst = max(worst, s["largest_step_share"] if s["largest_step_share"] is not None else 1.0)
        all_mono = all_mono and s["monotone"]
    return {"pairs": len(pairs), "largest_step_share": worst if pairs else None, "monotone": all_mono,
            "measured_on": used}
