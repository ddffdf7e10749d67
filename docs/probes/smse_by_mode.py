"""Usage: python docs/probes/smse_by_mode.py RUN_DIR  (a run on a labelled .npz or a built-in task)

Where a run's S-MSE comes from: each held-out trajectory's distance to its nearest prior sample,
as `mmgail eval` computes S-MSE (same seed, same samples), grouped by the trajectory's mode label:
mean, median, largest and each mode's share of the sum, and the eight largest. Prints JSON."""
import json, sys
import numpy as np
from learner.eval import evaluate as E, scores

best_per_gt = []
_mean = scores.MinMseAccumulator.mean


def _recording_mean(self):
    best_per_gt.append(self._best.copy())
    return _mean(self)


scores.MinMseAccumulator.mean = _recording_mean
run = E.load_run(sys.argv[1])
held, gts, low, high = E.heldout_references(run, None)
E._evaluate_points(run, trajectories=None, samples=None, seed=0, figures_dir=None, log=lambda *a: None)
best = best_per_gt[-1] * 1e3            # the S-MSE accumulator is the last one computed
out = {"s_mse_x1e3": float(best.mean())}
for m in np.unique(held.modes):
    b = best[held.modes == m]
    out[held.mode_names[m]] = {"n": int(len(b)), "mean": round(float(b.mean()), 4),
                               "median": round(float(np.median(b)), 4), "max": round(float(b.max()), 3),
                               "share_of_sum": round(float(b.sum() / best.sum()), 3)}
out["largest"] = [[int(i), held.mode_names[held.modes[i]], round(float(best[i]), 3)] for i in np.argsort(-best)[:8]]
print(json.dumps(out, indent=1))
