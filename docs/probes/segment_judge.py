"""Usage: python docs/probes/segment_judge.py RUN_DIR  (a circle run that `mmgail eval` has scored)

Along eval's small -> large segment: each code's rollout (deterministic, from the first held-out
start), its fitted radius, and the encoder's mean code of its windows projected on the segment."""
import json, sys
import numpy as np, torch
from learner.eval import evaluate as E
from learner.data.task import task_module
from common.envs import KinematicVecEnv
from common.demos import ExpertSet
from common.expert_arrays import build_expert_arrays

run = E.load_run(sys.argv[1]); spec = run.task.spec
ev = json.load(open(f"{sys.argv[1]}/eval.json"))
feat = task_module(run.cfg.env).interpolation_features
held, gts, low, high = E.heldout_references(run, None)
start = np.asarray(held.positions[0][0], dtype=np.float64)
pair = next(p for p in ev["interpolation_pairs"] if p["from"] == "small_ccw" and p["to"] == "large_ccw")
za, zb = np.asarray(pair["z"][0]), np.asarray(pair["z"][-1])
alpha = np.linspace(0, 1, 21)
Z = torch.as_tensor(za[None] * (1 - alpha[:, None]) + zb[None] * alpha[:, None], dtype=torch.float32)
K, T = len(alpha), spec.max_steps
env = KinematicVecEnv(spec, K, np.random.default_rng(0))
obs = env.reset(starts=np.repeat(start[None], K, axis=0))
pos = np.empty((K, T + 1, spec.dim)); pos[:, 0] = env.position
acts = np.empty((K, T, spec.dim))
rng = np.random.default_rng(0)
with torch.no_grad():
    for t in range(T):
        a = run.nets.policy.act(torch.from_numpy(obs), Z, deterministic=True, rng=rng)
        acts[:, t] = spec.effective_action(a.numpy().astype(np.float64))
        obs, done = env.step(a.numpy().astype(np.float64)); pos[:, t + 1] = env.position
demos = ExpertSet(positions=tuple(pos), actions=tuple(acts), modes=None, mode_names=None, env="circle", source="probe")
arr = build_expert_arrays(demos, window=run.cfg.window, history=spec.history)
d = zb - za
for k in range(K):
    idx = np.arange(arr.window_offsets[k], arr.window_offsets[k + 1])
    with torch.no_grad():
        mu = E.encode_windows(run.nets, arr, idx)[0]
    m = mu.mean(0)
    t_proj = float((m - za) @ d / (d @ d))
    print(f"a={alpha[k]:.2f} radius {feat(pos[k][T // 2:])['radius']:.3f} mean code on segment t={t_proj:+.2f} dist to z {np.linalg.norm(m - Z[k].numpy()):.2f}")
