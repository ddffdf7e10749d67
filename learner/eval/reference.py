"""Scoring a set of reference trajectories as if they were a run's prior samples
(``mmgail eval RUN --reference FILE.npz``).

The point of it is a noise floor: draw fresh trajectories from the generator that made the
data (for the suite, ``mmgail demos --suite FAMILY --seed OTHER``) and score them exactly as
the run's samples are scored, against the same held-out trajectories, normalized by the same
box. Each reference trajectory is translated so that it starts where the held-out trajectory
it is scored for starts, as every prior sample of the run does:

- **S-MSE**: for each held-out trajectory, the smallest MSE over the first ``samples``
  reference trajectories (all of them translated to its start), averaged;
- **precision**: reference trajectory i, translated to held-out trajectory i's start, is precise
  when its MSE to the nearest held-out trajectory (over that trajectory's length) is under
  ``eval_precision_mse``; the share per mode is by that nearest trajectory's label. It keeps its
  whole length where the held-out trajectories differ in length, as a run's precision samples
  then do, and is cut to held-out i's length where they are all alike.

The reference order is the file's (the suite's files are already shuffled); no random draws.
"""

from __future__ import annotations

import numpy as np

from common.demos import ExpertSet
from learner.eval import scores


class ReferenceError(ValueError):
    """A reference set that cannot be scored against this run (message says why)."""


def check_reference(reference: ExpertSet, dim: int, samples: int, source: str) -> None:
    """ReferenceError unless ``reference`` has ``dim``-D points and at least ``samples`` trajectories."""
    got = reference.positions[0].shape[1]
    if got != dim:
        raise ReferenceError(f"{source}: its points have {got} dimensions, the run's {dim}")
    if reference.num_trajectories < samples:
        raise ReferenceError(f"{source}: {reference.num_trajectories} trajectories, fewer than the {samples} samples "
                             f"scored per held-out trajectory (give --samples {reference.num_trajectories} or a "
                             "larger file)")


def score_reference(reference: ExpertSet, held: ExpertSet, gts: list[np.ndarray], low, high, *, samples: int,
                    threshold: float, source: str, own_starts: bool = False) -> dict:
    """The reference set's S-MSE, precision and mode shares (see the module docstring). With
    ``own_starts`` (a run with ``start_from_code``) the precision samples keep their own start
    and length, as that run's prior samples start where their code's demonstration starts."""
    check_reference(reference, gts[0].shape[1], samples, source)
    ref = [np.asarray(r, dtype=np.float64) - r[0] for r in reference.positions[:samples]]   # each from its start
    starts = [np.asarray(p[0], dtype=np.float64) for p in held.positions]
    acc = scores.MinMseAccumulator(gts)
    ragged = scores.ragged(gts)
    cover = []
    for i, start in enumerate(starts):
        moved = [scores.normalize(r + start, low, high) for r in ref]
        acc.update(np.full(len(moved), i), moved)
        if i < len(moved) and not own_starts:     # cut to held-out i's length only where every one has it
            cover.append(moved[i] if ragged else scores.align(moved[i], len(gts[i])))
    if own_starts:
        cover = [scores.normalize(r, low, high) for r in reference.positions[:min(samples, len(gts))]]
    nearest, mse = scores.nearest_reference(cover, gts)
    out = {"file": source, "samples": samples, "s_mse_x1e3": acc.mean() * 1e3,
           "precision": float(np.mean(mse < threshold))}
    if held.modes is not None:
        names = list(held.mode_names or [str(m) for m in range(int(held.modes.max()) + 1)])
        cov = scores.mode_coverage(held.modes[nearest].astype(np.int64), len(names))
        out["mode_coverage"] = {names[m]: cov[m] for m in range(len(names))}
        out["min_mode_share"] = min(cov)
    return out


def heldout_self_precision(gts: list[np.ndarray], threshold: float) -> dict:
    """How the precision threshold fits the data: the held-out trajectories scored as samples
    against the other held-out trajectories (each cut or padded as a sample is). A share well
    under 1 says that a sample as good as a demonstration would often count as imprecise."""
    if len(gts) < 2:
        return {"share": None, "median_mse": None}
    best = np.empty(len(gts))
    for i, g in enumerate(gts):
        others = gts[:i] + gts[i + 1:]
        _, m = scores.nearest_reference([g], others)
        best[i] = m[0]
    return {"share": float(np.mean(best < threshold)), "median_mse": float(np.median(best))}
