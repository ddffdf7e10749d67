"""Usage: python docs/probes/demonstration_codes.py RUN_DIR  (a run on a labelled task or .npz)

Where each mode's held-out demonstrations sit in the latent under their demonstration codes (the
mean of the encoder's mean codes, and of its log-variances, over 8 windows spread along each one,
as ``episode_code = "demonstration"`` pools them): per mode, the codes' centre, their spread (sd
per axis) and the pooled posterior's sd. Modes whose centres are closer than the posterior's sd
overlap (a code drawn from q cannot say its mode); a posterior sd far below the spread between
modes leaves gaps that no episode's code is drawn from."""
import sys
import numpy as np
import torch
from learner.eval import evaluate as E
from common.expert_arrays import build_expert_arrays, demonstration_codes

torch.set_num_threads(1)
run = E.load_run(sys.argv[1])
held, _, _, _ = E.heldout_references(run, None)
arr = build_expert_arrays(held, window=run.cfg.window, history=run.task.spec.history)
means = demonstration_codes(lambda i: E.encode_windows(run.nets, arr, np.asarray(i))[0], arr)
logvars = demonstration_codes(lambda i: E.encode_windows(run.nets, arr, np.asarray(i))[1], arr)
for k, name in enumerate(held.mode_names):
    ids = np.flatnonzero(held.modes == k)
    print(f"{name}: {len(ids)} held-out demonstrations; centre {means[ids].mean(0).round(2)}, "
          f"sd of the codes {means[ids].std(0).round(3)}, pooled posterior sd "
          f"{np.exp(0.5 * logvars[ids]).mean(0).round(3)}")
