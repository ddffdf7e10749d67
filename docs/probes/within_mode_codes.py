"""Usage: python docs/probes/within_mode_codes.py RUN_DIR MODE  (a run on a labelled .npz)

Does the code carry the variation inside one mode (scale, speed) and does the policy follow it?
For MODE's held-out trajectories: the spread of their address codes (the mean code of 8 windows,
as start_from_code uses), how well a linear map of that code predicts where each trajectory is
at the shortest one's last step (R^2 per axis), and, rolled out from each trajectory's own start
with its own address code (deterministic), the spread of the rollouts' displacement against the
trajectories'. Last, the noise a single window's code carries: the posterior's sd and the sd of
the window means along one demonstration (median over the mode's demonstrations)."""
import sys
import numpy as np
from learner.eval import evaluate as E, scores
from common.expert_arrays import build_expert_arrays, demonstration_codes

run = E.load_run(sys.argv[1]); mode = sys.argv[2]
held, gts, low, high = E.heldout_references(run, None)
k = list(held.mode_names).index(mode)
ids = np.flatnonzero(held.modes == k)
arr = build_expert_arrays(held, window=run.cfg.window, history=run.task.spec.history)
codes = demonstration_codes(lambda i: E.encode_windows(run.nets, arr, np.asarray(i))[0], arr)[ids]
L = min(len(gts[i]) for i in ids)
disp = np.stack([gts[i][L - 1] - gts[i][0] for i in ids])
X = np.c_[codes, np.ones(len(ids))]
coef, *_ = np.linalg.lstsq(X, disp, rcond=None)
r2 = 1 - ((disp - X @ coef) ** 2).sum(0) / ((disp - disp.mean(0)) ** 2).sum(0)
starts = np.stack([held.positions[i][0] for i in ids])
pos = scores.normalize(E.rollout_positions(run.nets, run.task.spec, codes.astype(np.float32), starts, L - 1,
                                           deterministic=True, rng=np.random.default_rng(0)), low, high)
roll = pos[:, L - 1] - pos[:, 0]
windows = [np.arange(arr.window_offsets[i], arr.window_offsets[i + 1]) for i in ids]
_, logvar = E.encode_windows(run.nets, arr, np.concatenate(windows))
along = np.median([np.asarray(E.encode_windows(run.nets, arr, w)[0]).std(0) for w in windows], 0)
print(f"{mode}: {len(ids)} held-out trajectories; address-code sd {codes.std(0).round(3)}; "
      f"R^2 of the displacement at step {L - 1} on the code {r2.round(3)}")
print(f"  displacement sd: data {disp.std(0).round(3)}, rollouts {roll.std(0).round(3)}; correlation "
      f"{[round(float(np.corrcoef(disp[:, j], roll[:, j])[0, 1]), 3) for j in range(disp.shape[1])]}")
print(f"  one window's code: posterior sd {np.median(np.exp(0.5 * np.asarray(logvar)), 0).round(3)}, "
      f"sd of the window means along one demonstration {along.round(3)}")
