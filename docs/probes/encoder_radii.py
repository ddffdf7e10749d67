"""Usage: python docs/probes/encoder_radii.py RUN_DIR OUT.json  (a circle run)

Probe: does the trained encoder map circles of intermediate radius (never demonstrated) to codes
between the small and large circles' codes, smoothly? If so it can judge in-between rollouts."""
import json, sys
import numpy as np, torch
from learner.eval import evaluate as E
from learner.data.tasks import circle, scripted
from common.expert_arrays import build_expert_arrays

run = E.load_run(sys.argv[1]); cfg = run.cfg
radii = np.round(np.linspace(0.1, 0.4, 13), 4)
out = {}
codes = {}
for chunk in range(0, len(radii), 3):
    rs = list(radii[chunk:chunk + 3]) + [0.4] * (3 - len(radii[chunk:chunk + 3]))
    circle.PATHS = tuple(((0.0, r), r, 1.0) for r in rs)
    demos = scripted.generate_experts(circle, per_mode=16, seed=chunk)
    arrays = build_expert_arrays(demos, window=cfg.window, history=run.task.spec.history)
    idx = np.arange(arrays.num_windows)
    with torch.no_grad():
        mu, logvar = E.encode_windows(run.nets, arrays, idx)
    wmode = demos.modes[np.searchsorted(arrays.window_offsets, idx, side="right") - 1]
    for m, r in enumerate(rs[:len(radii[chunk:chunk + 3])]):
        codes[float(r)] = mu[wmode == m]
a, b = codes[0.1].mean(0), codes[0.4].mean(0)
d = b - a
for r in radii:
    c = codes[float(r)]
    t = ((c - a) @ d) / (d @ d)             # projection of each window's code on the segment
    perp = np.linalg.norm((c - a) - t[:, None] * d[None], axis=1)
    out[float(r)] = {"mean_code": c.mean(0).round(3).tolist(), "t_median": float(np.median(t)),
                     "t_p10": float(np.percentile(t, 10)), "t_p90": float(np.percentile(t, 90)),
                     "perp_median": float(np.median(perp)), "sd": float(c.std(0).mean())}
    print(f"r={r:.3f} t median {np.median(t):+.2f} [p10 {np.percentile(t,10):+.2f}, p90 {np.percentile(t,90):+.2f}] "
          f"off-segment {np.median(perp):.2f} sd {c.std(0).mean():.2f} mean {c.mean(0).round(2)}")
json.dump({"run": sys.argv[1], "iteration": run.iteration, "by_radius": out}, open(sys.argv[2], "w"), indent=1)
