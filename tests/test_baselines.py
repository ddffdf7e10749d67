"""The paper's baselines (bc, cvae-bc, gail, infogail, ours-no-sia) and ``mmgail reproduce``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from actors.worker import RolloutWorker
from common.config import TrainConfig
from common.expert_arrays import build_expert_arrays
from learner.data.task import load_task
from learner.algo.adversarial import policy_windows
from tests.learner_helper import Learner

SMALL = dict(env="traffic", demos_per_mode=16, actors=2, horizon=64, minibatch=32, disc_minibatch=64,
             eval_trajectories=6, eval_samples=6, metrics_port=-1)


def _setup(model: str, **over):
    cfg = TrainConfig(**{**SMALL, "model": model, **over})
    task = load_task(cfg)
    expert = build_expert_arrays(task.train, window=cfg.window, history=task.spec.history)
    return cfg, task, expert, Learner(cfg, task.spec, expert)


def _batch(cfg, task, expert, learner):
    w = RolloutWorker(spec=task.spec, expert=expert, num_envs=cfg.actors * cfg.envs_per_actor,
                      latent_dim=cfg.latent_dim, actor_index=0, seed=0)
    w.set_weights(learner.actor_weights(), learner.version)
    return w, w.rollout_split(cfg.horizon, cfg.actors)


def test_policy_windows_against_a_naive_loop():
    rng = np.random.default_rng(0)
    T, B, od, ad, w = 7, 3, 2, 1, 3
    obs = rng.normal(size=(T, B, od)).astype(np.float32)
    act = rng.normal(size=(T, B, ad)).astype(np.float32)
    dones = np.zeros((T, B), bool)
    dones[2, 0] = dones[4, 1] = dones[5, 1] = True
    got = policy_windows(obs, act, dones, w).reshape(T, B, w, od + ad)
    for b in range(B):
        start = 0
        for t in range(T):
            if t > 0 and dones[t - 1, b]:
                start = t
            for k in range(w):
                src = max(t - (w - 1 - k), start)
                np.testing.assert_array_equal(got[t, b, k], np.concatenate([obs[src, b], act[src, b]]))


@pytest.mark.parametrize("model", ["gail", "infogail"])
def test_prior_latent_models_act_with_z_equal_to_epsilon(model):
    cfg, task, expert, learner = _setup(model)
    w, rollouts = _batch(cfg, task, expert, learner)
    assert "latent.prior" in learner.actor_weights()
    np.testing.assert_array_equal(w._z, w._eps)
    r = rollouts[0]
    z = learner.latent.code(None, torch.from_numpy(r.eps.reshape(-1, cfg.latent_dim)))
    np.testing.assert_array_equal(z.numpy(), r.eps.reshape(-1, cfg.latent_dim))


def test_ours_latent_comes_from_the_encoder():
    cfg, task, expert, learner = _setup("ours")
    w, _ = _batch(cfg, task, expert, learner)
    assert "latent.prior" not in learner.actor_weights()
    assert not np.allclose(w._z, w._eps)


@pytest.mark.parametrize("model", ["gail", "infogail", "ours-no-sia"])
def test_gail_family_updates_move_their_losses(model):
    torch.set_num_threads(1)
    cfg, task, expert, learner = _setup(model, disc_lr=1e-3, disc_epochs=4, lr=1e-3)
    _, batch = _batch(cfg, task, expert, learner)
    first = learner.update(batch)
    for _ in range(5):
        last = learner.update(batch)
    # the discriminator learns to tell this fixed policy batch from the expert
    assert last["disc/loss"] < first["disc/loss"] - 0.01, (first["disc/loss"], last["disc/loss"])
    assert ("loss/contrastive" in last) is False
    if model == "infogail":
        assert "reward/info_mean" in last
        assert last["loss/posterior_nll"] < first["loss/posterior_nll"]
    if model == "ours-no-sia":
        assert "loss/cvae_nll" in last
    if model == "gail":
        assert "loss/cvae_nll" not in last and "loss/posterior_nll" not in last


def test_ours_has_the_contrastive_term():
    cfg, task, expert, learner = _setup("ours")
    _, batch = _batch(cfg, task, expert, learner)
    m = learner.update(batch)
    assert "loss/contrastive" in m and "loss/cvae_nll" in m


@pytest.mark.parametrize("model, steps", [("bc", 150), ("cvae-bc", 25)])
def test_bc_models_reduce_their_nll(model, steps):
    torch.set_num_threads(1)
    cfg, task, expert, learner = _setup(model, cvae_bc_trajectories=8)
    first = np.mean([learner.bc_step()["loss/bc_nll"] for _ in range(3)])
    for _ in range(steps):
        last = learner.bc_step()
    assert last["loss/bc_nll"] < first - 0.3, (first, last["loss/bc_nll"])
    if model == "cvae-bc":
        assert "loss/cvae_kl" in last
    # each model gets the trainer of its registry row, and only that one's method
    from learner.algo.adversarial_trainer import AdversarialTrainer
    from learner.algo.bc import BCTrainer
    assert isinstance(learner.trainer, BCTrainer) and not hasattr(learner.trainer, "update")
    gail = _setup("gail")[3].trainer
    assert isinstance(gail, AdversarialTrainer) and not hasattr(gail, "step")


def test_model_sizes_count_the_models_networks():
    from learner.eval.evaluate import model_size_mb
    sizes = {m: model_size_mb(_setup(m)[3].nets) for m in ("bc", "gail", "infogail", "ours", "cvae-bc")}
    assert sizes["bc"] < sizes["gail"] < sizes["infogail"]
    assert sizes["infogail"] == pytest.approx(sizes["ours"])     # posterior has the encoder's shape
    assert sizes["cvae-bc"] > 4 * sizes["ours"]                  # the GRU encoder dominates
    pol = _setup("bc")[3].nets.policy
    assert sizes["bc"] == pytest.approx(sum(p.numel() * 4 for p in pol.parameters()) / 1e6)


def test_evaluation_without_an_encoder_has_no_r_mse(tmp_path):
    from learner.runtime.offline import train_offline
    from learner.eval.evaluate import evaluate_run, load_run
    cfg = TrainConfig(**{**SMALL, "model": "bc", "bc_iterations": 5, "checkpoint_every": 5})
    train_offline(cfg, tmp_path / "bc", log=lambda m: None)
    res = evaluate_run(load_run(tmp_path / "bc"), log=lambda m: None)
    assert res["r_mse"] is None and res["silhouette"] is None and res["s_mse"] > 0
    assert res["model"] == "bc"


# ---------------------------------------------------------------------------------------------
# reproduce
# ---------------------------------------------------------------------------------------------

FIXED = {
    "env": "circle", "seeds": 2, "summary": {
        "bc": {"r_mse_x1e3": None, "r_mse_x1e3_sd": None, "s_mse_x1e3": 40.0, "s_mse_x1e3_sd": 2.5,
               "min_mode_share": 0.1, "min_mode_share_sd": 0.05, "model_size_mb": 0.0739,
               "paper_r_mse_x1e3": None, "paper_s_mse_x1e3": 41.856, "paper_model_size_mb": 0.07},
        "ours": {"r_mse_x1e3": 0.5, "r_mse_x1e3_sd": 0.25, "s_mse_x1e3": 0.75, "s_mse_x1e3_sd": 0.125,
                 "min_mode_share": 0.2, "min_mode_share_sd": 0.0, "model_size_mb": 0.3471,
                 "paper_r_mse_x1e3": 0.156, "paper_s_mse_x1e3": 0.076, "paper_model_size_mb": 0.282},
    }}


def test_markdown_tables_from_fixed_results(tmp_path):
    from learner.tools.reproduce import markdown_tables
    f = tmp_path / "results.json"
    f.write_text(json.dumps(FIXED))
    md = markdown_tables(json.loads(f.read_text())).splitlines()
    assert "### circle: Table 1, R-MSE (x1e-3), mean ± sd over 2 seed(s)" in md
    assert "| Ours | 0.500 ± 0.250 | 0.156 |" in md
    assert not any(line.startswith("| BC |") for line in md[:6])          # BC has no encoder: not in Table 1
    assert "| BC | 40.000 ± 2.500 | 41.856 | 0.10 ± 0.05 | 0.074 | 0.070 |" in md
    assert "| Ours | 0.750 ± 0.125 | 0.076 | 0.20 ± 0.00 | 0.347 | 0.282 |" in md


def test_summarize_mean_and_sample_sd():
    from learner.tools.reproduce import summarize
    runs = {"ours": [{"r_mse_x1e3": 1.0, "s_mse_x1e3": 2.0, "min_mode_share": 0.1, "silhouette": 0.9,
                      "model_size_mb": 0.3},
                     {"r_mse_x1e3": 3.0, "s_mse_x1e3": 4.0, "min_mode_share": 0.3, "silhouette": 0.7,
                      "model_size_mb": 0.3}]}
    s = summarize("circle", runs)["ours"]
    assert s["r_mse_x1e3"] == 2.0 and s["r_mse_x1e3_sd"] == pytest.approx(np.sqrt(2.0))
    assert s["paper_s_mse_x1e3"] == 0.076


def test_a_diverged_seed_counts_in_the_tables():
    from learner.tools.reproduce import markdown_tables, summarize
    runs = {"ours": [{"r_mse_x1e3": 1.0, "s_mse_x1e3": 2.0, "min_mode_share": 0.1, "model_size_mb": 0.3},
                     {"r_mse_x1e3": float("nan"), "s_mse_x1e3": float("inf"), "min_mode_share": 0.3,
                      "model_size_mb": 0.3},
                     {"r_mse_x1e3": 3.0, "s_mse_x1e3": 4.0, "min_mode_share": 0.2, "model_size_mb": 0.3}]}
    s = summarize("circle", runs)["ours"]
    assert s["seeds"] == 3 and s["r_mse_x1e3_diverged"] == 1 and s["s_mse_x1e3_diverged"] == 1
    assert s["r_mse_x1e3"] == 2.0 and "min_mode_share_diverged" not in s and s["min_mode_share"] == pytest.approx(0.2)
    md = markdown_tables({"env": "circle", "seeds": 3, "summary": {"ours": s}}).splitlines()
    assert "| Ours | diverged on 1 of 3 seed(s); the rest 2.000 ± 1.414 | 0.156 |" in md


def test_reproduce_resumes_after_interruption(tmp_path, monkeypatch):
    from learner.tools import reproduce as rp
    from learner.algo.bc import BCTrainer as L
    sets = [f"{k}={v}" for k, v in SMALL.items() if k != "env"] + ["bc_iterations=30", "checkpoint_every=5",
                                                                   "log_every=1000"]
    out = tmp_path / "rep"
    real = L.step
    calls = {"n": 0}

    def flaky(self):
        calls["n"] += 1
        if calls["n"] == 13:
            raise KeyboardInterrupt
        return real(self)

    monkeypatch.setattr(L, "step", flaky)
    with pytest.raises(KeyboardInterrupt):
        rp.reproduce(env="traffic", seeds=1, out=out, sets=sets, runtime="inline", address=None,
                     models=("bc",), log=lambda m: None)
    assert rp._trained_to(out / "bc-seed0") == 12 and not (out / "bc-seed0" / "eval.json").exists()
    monkeypatch.setattr(L, "step", real)
    logs: list[str] = []
    res = rp.reproduce(env="traffic", seeds=1, out=out, sets=sets, runtime="inline", address=None,
                       models=("bc",), log=logs.append)
    assert any("resuming at 12" in line for line in logs)
    its = [json.loads(x)["iteration"] for x in (out / "bc-seed0" / "metrics.jsonl").read_text().splitlines()]
    assert its == list(range(1, 31))
    assert (out / "results.json").is_file() and "Table 2" in (out / "tables.md").read_text()
    assert res["summary"]["bc"]["s_mse_x1e3"] > 0
    logs.clear()
    rp.reproduce(env="traffic", seeds=1, out=out, sets=sets, runtime="inline", address=None, models=("bc",),
                 log=logs.append)
    assert any("not retrained" in line for line in logs)
    with pytest.raises(Exception, match="other settings"):
        rp.reproduce(env="traffic", seeds=1, out=out, sets=sets + ["bc_lr=0.01"], runtime="inline",
                     address=None, models=("bc",), log=lambda m: None)


def test_infogail_reward_is_gail_reward_plus_weighted_log_posterior():
    from learner.algo import losses
    cfg, task, expert, learner = _setup("infogail", info_coef=0.3)
    _, batch = _batch(cfg, task, expert, learner)
    rs = sorted(batch, key=lambda r: r.actor)
    cat = lambda k: np.concatenate([getattr(r, k) for r in rs], axis=1)  # noqa: E731
    obs, act, eps, dones = cat("obs"), cat("actions"), cat("eps"), cat("dones")
    T, B = dones.shape
    eff = task.spec.effective_action(act.reshape(T * B, -1)).astype(np.float32)
    o = torch.from_numpy(obs.reshape(T * B, -1))
    z = torch.from_numpy(eps.reshape(T * B, -1))             # gail-family: z is epsilon itself
    with torch.no_grad():
        logits, _ = learner.nets.disc.logits_expert_is_high(o, torch.from_numpy(eff), torch.zeros_like(z),
                                                            sample=False)
        d_reward = losses.reward_from_logits(logits)
        mu, logvar = learner.nets.posterior(torch.from_numpy(policy_windows(obs, eff.reshape(T, B, -1), dones,
                                                                            cfg.window)))
        logq = torch.distributions.Normal(mu, (0.5 * logvar).exp()).log_prob(z).sum(-1)
    m = learner.update(batch)
    assert m["reward/info_mean"] == pytest.approx(float(logq.mean()), rel=1e-5, abs=1e-5)
    assert m["reward/mean"] == pytest.approx(float(d_reward.mean() + 0.3 * logq.mean()), rel=1e-5, abs=1e-5)


def test_trajectory_encoder_ignores_padding():
    cfg, task, expert, learner = _setup("cvae-bc")
    traj = np.array([0, 5, 9])
    obs, act, lens = (torch.from_numpy(a) for a in expert.padded_trajectories(traj))
    assert obs.shape[1] == int(lens.max()) and (obs[1, int(lens[1]):] == 0).all()
    enc = learner.nets.traj_encoder
    with torch.no_grad():
        mu, lv = enc(obs, act, lens)
        for i, t in enumerate(traj):
            o1, a1, l1 = (torch.from_numpy(a) for a in expert.padded_trajectories(np.array([t])))
            m1, v1 = enc(o1, a1, l1)
            torch.testing.assert_close(mu[i:i + 1], m1, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(lv[i:i + 1], v1, atol=1e-5, rtol=1e-5)


def test_lr_anneal_scales_every_step_size_linearly_and_only_when_asked():
    """lr_anneal: update k (k = policy version before it) runs with each Adam step size times
    1 - k / iterations; off, the step sizes stay as configured; a resumed learner continues the
    schedule from its version."""
    cfg, task, expert, learner = _setup("ours", iterations=4, lr_anneal=True, lr=2e-4, value_lr=3e-4, disc_lr=5e-4)
    _, batch = _batch(cfg, task, expert, learner)
    seen = []
    for _ in range(3):
        m = learner.update(batch)
        seen.append((m["learner/lr_fraction"], learner.opt_pe.param_groups[0]["lr"],
                     learner.opt_v.param_groups[0]["lr"], learner.opt_d.param_groups[0]["lr"]))
    for k, (frac, lr, vlr, dlr) in enumerate(seen):
        f = 1 - k / 4
        assert frac == pytest.approx(f) and lr == pytest.approx(2e-4 * f)
        assert vlr == pytest.approx(3e-4 * f) and dlr == pytest.approx(5e-4 * f)
    resumed = Learner(cfg, task.spec, expert)
    resumed.load_state_dict(learner.state_dict())
    assert resumed.update(batch)["learner/lr_fraction"] == pytest.approx(1 - 3 / 4)
    cfg2, task2, expert2, plain = _setup("ours", iterations=4, lr=2e-4)
    _, batch2 = _batch(cfg2, task2, expert2, plain)
    for _ in range(2):
        assert plain.update(batch2)["learner/lr_fraction"] == 1.0
    assert plain.opt_pe.param_groups[0]["lr"] == 2e-4 and plain.opt_d.param_groups[0]["lr"] == cfg2.disc_lr


def test_encoder_lr_gives_the_encoder_its_own_step_and_the_anneal_scales_both():
    """encoder_lr > 0: the joint optimizer holds the policy's parameters at lr and every other
    joint parameter (the encoder's) at encoder_lr, together exactly the joint parameters; the
    encoder moves less than at lr in the same update; the anneal scales each group
    from its own base; 0 keeps the one group of before (InfoGAIL's posterior goes with the encoder)."""
    cfg, task, expert, learner = _setup("ours", iterations=4, lr_anneal=True, lr=2e-4, encoder_lr=5e-5)
    groups = learner.opt_pe.param_groups
    assert [g["lr"] for g in groups] == [2e-4, 5e-5]
    policy = {id(p) for p in learner.nets.policy.parameters()}
    assert {id(p) for p in groups[0]["params"]} == policy
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in learner.nets.encoder.parameters()} - policy
    assert sorted(id(p) for g in groups for p in g["params"]) == sorted(id(p) for p in learner.state.params["pe"])
    _, batch = _batch(cfg, task, expert, learner)
    _, _, _, twin = _setup("ours", iterations=4, lr_anneal=True, lr=2e-4)     # one group at 2e-4

    def encoder_move(lrn):
        before = [p.detach().clone() for p in lrn.nets.encoder.parameters()]
        lrn.update(batch)
        return max((p.detach() - b).abs().max().item() for p, b in zip(lrn.nets.encoder.parameters(), before))

    slow, fast = encoder_move(learner), encoder_move(twin)
    assert 0 < slow < fast / 2      # Adam's steps scale with the step size: a quarter of it here
    learner.update(batch)           # the second update runs at 1 - 1/4 of each base
    assert [g["lr"] for g in groups] == [pytest.approx(2e-4 * 0.75), pytest.approx(5e-5 * 0.75)]
    _, _, _, one = _setup("ours", iterations=4, lr=2e-4)
    assert len(one.opt_pe.param_groups) == 1
    _, _, _, info = _setup("infogail", iterations=4, lr=2e-4, encoder_lr=1e-5)
    assert {id(p) for p in info.opt_pe.param_groups[1]["params"]} >= {id(p) for p in info.nets.posterior.parameters()}


def test_weight_average_follows_a_naive_ema_and_eval_loads_it(tmp_path):
    """average_decay d: after each update every policy and encoder parameter's average is
    d * avg + (1 - d) * current (a naive loop over copies reproduces it); the value net and the
    discriminator are not averaged; a resumed learner continues the same average; load_run gives
    the average by default and the current weights with weights="current"."""
    from learner.eval.evaluate import load_run
    from learner.runtime.offline import train_offline
    d = 0.8
    cfg, task, expert, learner = _setup("ours", average_decay=d)
    _, batch = _batch(cfg, task, expert, learner)
    names = [f"{net}.{k}" for net in ("policy", "encoder") for k, _ in getattr(learner.nets, net).named_parameters()]
    live = dict(learner.nets.named_parameters())
    naive = {k: live[k].detach().clone() for k in names}
    for _ in range(3):
        learner.update(batch)
        for k in names:
            naive[k] = d * naive[k] + (1 - d) * live[k].detach()
    avg = learner.average.state_dict()["params"]
    assert sorted(avg) == sorted(names)
    assert not any(k.startswith(("value.", "disc.")) for k in avg)
    for k in names:
        torch.testing.assert_close(avg[k], naive[k], rtol=1e-6, atol=1e-7)
    assert any(not torch.allclose(avg[k], live[k]) for k in names)     # the average lags the weights
    resumed = Learner(cfg, task.spec, expert)
    resumed.load_state_dict(learner.state_dict())
    resumed.update(batch)
    mine = dict(resumed.nets.named_parameters())
    for k in names:
        torch.testing.assert_close(resumed.average.params[k], d * naive[k] + (1 - d) * mine[k].detach(),
                                   rtol=1e-6, atol=1e-7)
    off = _setup("ours")[3]
    assert off.average is None and "average" not in off.state_dict()

    cfg_bc = TrainConfig(**{**SMALL, "model": "bc", "bc_iterations": 6, "checkpoint_every": 6,
                            "average_decay": 0.5})
    train_offline(cfg_bc, tmp_path / "bc", log=lambda m: None)
    run_avg, run_cur = load_run(tmp_path / "bc"), load_run(tmp_path / "bc", weights="current")
    assert run_avg.weights == "average" and run_cur.weights == "current"
    w_avg, w_cur = run_avg.nets.policy.net[0].weight, run_cur.nets.policy.net[0].weight
    assert not torch.allclose(w_avg, w_cur)
    torch.testing.assert_close(run_avg.nets.value.net[0].weight, run_cur.nets.value.net[0].weight)
    with pytest.raises(ValueError, match="weights must be one of"):
        load_run(tmp_path / "bc", weights="best")
