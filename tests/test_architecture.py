"""Invariants of the learner's structure that the README states: the model registry, the batched
joint step, gradients of the PPO term into the encoder, and the direction of imports."""

from __future__ import annotations

import ast
import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from common.config import TrainConfig
from common.expert_arrays import build_expert_arrays
from common.gaussian import mmd2, reparameterize
from common.models import MODEL_NAMES, REGISTRY, model_spec
from learner.algo import losses
from tests.learner_helper import Learner
from learner.algo.terms import StepContext
from learner.data.task import load_task

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(env="circle", demos_per_mode=8, actors=2, horizon=16, minibatch=16, disc_minibatch=32,
             vae_windows=4, vae_steps=3, sia_pairs=6, eval_trajectories=3, eval_samples=2, metrics_port=-1)


def _learner(model: str = "ours", **over) -> Learner:
    cfg = TrainConfig(**{**SMALL, "model": model, **over})
    task = load_task(cfg)
    expert = build_expert_arrays(task.train, window=cfg.window, history=task.spec.history)
    return Learner(cfg, task.spec, expert)


def _ppo_minibatch(learner: Learner, n: int = 12, seed: int = 3):
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, learner.expert.num_windows, size=n)
    windows = torch.from_numpy(learner.expert.window_features(idx))
    eps = torch.from_numpy(rng.standard_normal((n, learner.cfg.latent_dim)).astype(np.float32))
    obs = torch.from_numpy(learner.expert.states[rng.integers(0, len(learner.expert.states), size=n)])
    acts = torch.from_numpy(rng.standard_normal((n, learner.spec.act_dim)).astype(np.float32))
    return windows, eps, obs, acts


def _grads(learner: Learner) -> dict[str, torch.Tensor]:
    return {k: (p.grad.clone() if p.grad is not None else torch.zeros_like(p))
            for k, p in learner.nets.named_parameters()}


def test_batched_joint_step_equals_separate_passes():
    """The joint step's single encoder pass and single policy pass, split by name, give the same
    loss and gradients as one pass per user computed by hand from the same draws."""
    learner = _learner("ours")
    nets, cfg = learner.nets, learner.cfg
    windows, eps, obs, acts = _ppo_minibatch(learner)
    draws = learner.draw_joint(1)[0]
    assert set(draws) == {"cvae", "contrastive", "mmd", "corrective"}

    def surrogate(z, mean):       # any differentiable use of the PPO rows' codes and means
        return (mean * torch.linspace(-1, 1, mean.shape[-1])).sum() + 0.1 * z.pow(2).sum()

    rep, stats, z, mean = learner.joint_forward(draws, {"windows": windows, "eps": eps, "obs": obs})
    total_batched = rep + surrogate(z, mean)
    nets.zero_grad(set_to_none=True)
    total_batched.backward()
    g_batched = _grads(learner)

    # the same draws, each network pass on its own
    S, A = torch.from_numpy(learner.expert.states), torch.from_numpy(learner.expert.actions)
    cv, co = draws["cvae"], draws["contrastive"]
    mu_p, lv_p = nets.encoder(windows)
    z_sep = reparameterize(mu_p, lv_p, eps)
    mean_sep = nets.policy.head(obs, z_sep)
    vmu, vlv = nets.encoder(cv["windows"])
    vz = reparameterize(vmu, vlv, cv["noise"])
    rows = cv["rows"]
    flat = rows.reshape(-1)
    vmean = nets.policy.head(S[flat], vz.repeat_interleave(rows.shape[1], dim=0))
    logp = losses.gaussian_log_prob(nets.policy.act_norm(A[flat]), vmean, nets.policy.clamped_log_std())
    cvae, _ = losses.cvae_loss(logp.view(rows.shape), vmu, vlv, cfg.kl_coef)
    m1, _ = nets.encoder(co["windows"][:cfg.sia_pairs])
    m2, _ = nets.encoder(co["windows"][cfg.sia_pairs:])
    sia = losses.contrastive_loss(m1, m2, co["y"], cfg.sia_margin)
    mm = draws["mmd"]
    mmd = mmd2(nets.encoder(mm["windows"])[0], mm["prior"])          # mmd_codes = "means"
    # the corrective term's own encoder and policy passes (its arithmetic: tests/test_corrective.py)
    term = next(t for t in learner.terms if t.name == "corrective")
    ctx = StepContext(nets=nets, expert_states=S, expert_actions=A)
    cr = draws["corrective"]
    c_enc = nets.encoder(cr["windows"])
    c_obs, c_z = term.policy_rows(cr, c_enc, ctx)
    corrective, _ = term.loss(cr, c_enc, nets.policy.head(c_obs, c_z), ctx)   # weighted
    total_sep = (cfg.vae_coef * cvae + cfg.sia_coef * sia + cfg.mmd_coef * mmd + corrective
                 + surrogate(z_sep, mean_sep))
    nets.zero_grad(set_to_none=True)
    total_sep.backward()
    g_sep = _grads(learner)

    assert set(stats) == {"loss/cvae_nll", "loss/cvae_kl", "loss/contrastive", "loss/mmd", "loss/corrective_nll"}
    torch.testing.assert_close(total_batched, total_sep, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(z, z_sep, rtol=1e-6, atol=1e-6)
    for k in g_sep:
        torch.testing.assert_close(g_batched[k], g_sep[k], rtol=1e-6, atol=1e-6, msg=lambda m, k=k: f"{k}: {m}")
    assert any(g.abs().sum() > 0 for k, g in g_sep.items() if k.startswith("encoder."))


def _ppo_only_encoder_grad(model: str) -> float:
    """Gradient norm reaching the window encoder from the PPO surrogate alone (terms off)."""
    learner = _learner(model, vae_coef=0.0, sia_coef=0.0, info_coef=0.0, mmd_coef=0.0, corrective_coef=0.0)
    assert learner.terms == ()
    windows, eps, obs, acts = _ppo_minibatch(learner)
    assert learner.draw_joint(1) == [{}]
    rep, stats, z, mean = learner.joint_forward({}, {"windows": windows, "eps": eps, "obs": obs})
    assert stats == {} and float(rep) == 0.0
    log_std = learner.nets.policy.clamped_log_std()
    logp_new = losses.gaussian_log_prob(learner.nets.policy.act_norm(acts), mean, log_std)
    adv = torch.linspace(-1.0, 1.0, len(acts))
    pg, _ = losses.ppo_clip_loss(logp_new, logp_new.detach() - 0.05, adv, 0.2)
    learner.nets.zero_grad(set_to_none=True)
    pg.backward()
    return float(sum(p.grad.norm() for p in learner.nets.encoder.parameters() if p.grad is not None))


def test_ppo_term_trains_the_encoder_when_codes_come_from_it():
    assert _ppo_only_encoder_grad("ours") > 0.0
    # control: with codes from the prior the encoder is not in the PPO graph at all
    assert _ppo_only_encoder_grad("gail") == 0.0


def test_reward_through_the_discriminator_is_finite_and_increasing_in_the_logit():
    learner = _learner("ours")
    logits = torch.tensor([-1e4, -30.0, 0.0, 30.0, 60.0, 1e4])
    r = losses.reward_from_logits(logits)
    assert torch.isfinite(r).all() and (r[1:] > r[:-1]).all()
    # and the reward parts of the registry use it: gail_reward == softplus(D's logit)
    from learner.algo.adversarial import RewardInputs
    n = 5
    obs = torch.from_numpy(learner.expert.states[:n])
    act = torch.from_numpy(learner.expert.actions[:n])
    z = torch.zeros(n, learner.cfg.latent_dim)
    with torch.no_grad():
        got, _ = learner.reward(learner.nets, RewardInputs(obs=obs, actions=act, z=z, disc_z=z,
                                                           policy_windows=lambda: None))
        lg, _ = learner.nets.disc.logits_expert_is_high(obs, act, z, sample=False)
    torch.testing.assert_close(got, torch.nn.functional.softplus(lg))


@pytest.mark.parametrize("model", MODEL_NAMES)
def test_every_registry_entry_builds_trains_one_step_and_checkpoints(model, tmp_path):
    from learner.eval.evaluate import load_run
    from learner.runtime.trainer import train
    spec = model_spec(model)
    cfg = TrainConfig(**{**SMALL, "model": model, "runtime": "inline", "iterations": 1, "bc_iterations": 1,
                         "cvae_bc_iterations": 1, "checkpoint_every": 1, "blend_coef": 0.5})   # blend: off by default
    assert cfg.total_iterations == 1
    metrics = train(cfg, tmp_path / model, log=lambda m: None)
    assert metrics["iteration"] == 1 and np.isfinite(metrics["loss/total"])
    run = load_run(tmp_path / model)
    assert run.iteration == 1 and run.nets.spec is spec
    for name in spec.extra_nets:
        assert any(k.startswith(f"{name}.") for k in run.nets.state_dict())
    assert set(run.nets.used_modules()) == set(spec.trained)
    term_keys = {"cvae": "loss/cvae_nll", "contrastive": "loss/contrastive", "posterior": "loss/posterior_nll",
                 "mmd": "loss/mmd", "corrective": "loss/corrective_nll", "blend": "loss/blend"}
    for term in spec.joint_terms:       # every joint term of the model ran and reported its loss
        assert np.isfinite(metrics[term_keys[term]]), term
    for term in set(term_keys) - set(spec.joint_terms):
        assert term_keys[term] not in metrics, term


def test_registry_entries_are_consistent():
    for name, spec in REGISTRY.items():
        assert spec.name == name
        assert set(spec.joint_params) | set(spec.bc_params) <= {"policy", "encoder"} | set(spec.extra_nets)
        assert set(spec.trained) <= {"policy", "value", "disc", "encoder"} | set(spec.extra_nets)
        assert (spec.trainer == "bc") == (spec.bc_objective is not None)
        assert spec.has_encoder == (spec.codes is not None)


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


LAYERS = ["common", "actors", "learner.algo", "learner.data", "learner.eval", "learner.runtime", "learner.tools"]


def _layer(module: str) -> int | None:
    for i in range(len(LAYERS) - 1, -1, -1):
        if module == LAYERS[i] or module.startswith(LAYERS[i] + "."):
            return i
    return None


def test_imports_point_only_downwards():
    """common <- actors; common <- learner.algo <- data <- eval <- runtime <- tools; actors never
    import the learner, and the learner's layers never import a layer above them."""
    bad = []
    for path in list(ROOT.glob("common/*.py")) + list(ROOT.glob("actors/*.py")) + list(ROOT.glob("learner/**/*.py")):
        mod = ".".join(path.relative_to(ROOT).with_suffix("").parts)
        own = _layer(mod)
        for imp in _imports(path):
            layer = _layer(imp)
            if layer is None:
                continue
            if LAYERS[own] == "actors" and imp.startswith("learner"):
                bad.append((mod, imp))
            elif LAYERS[own] == "common" and layer > 0:
                bad.append((mod, imp))
            elif own >= 2 and (layer > own or LAYERS[layer] == "actors" and LAYERS[own] not in ("learner.runtime", "learner.tools")):
                bad.append((mod, imp))
    assert bad == []


def _model_branches(path: Path) -> list[str]:
    """Comparisons of a ``.model`` / ``model`` value with string constants (a model-name branch)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.Compare):
            continue
        sides = [node.left, *node.comparators]
        names = [s for s in sides if (isinstance(s, ast.Attribute) and s.attr == "model")
                 or (isinstance(s, ast.Name) and s.id == "model")]
        consts = [s for s in sides if isinstance(s, ast.Constant) and isinstance(s.value, str)
                  or isinstance(s, (ast.Tuple, ast.List, ast.Set))]
        if names and consts:
            found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return found


def test_no_model_name_branches_outside_the_registry():
    found = [b for p in list(ROOT.glob("learner/**/*.py")) + list(ROOT.glob("actors/*.py"))
             + [q for q in ROOT.glob("common/*.py") if q.name != "models.py"] for b in _model_branches(p)]
    assert found == []


def _fixed_minibatch(learner: Learner, n: int = 16):
    windows, eps, obs, acts = _ppo_minibatch(learner, n)
    g = torch.Generator().manual_seed(5)
    return {"windows": windows, "eps": eps, "obs": obs, "actions": acts,
            "logp_old": torch.randn(n, generator=g), "adv": torch.randn(n, generator=g),
            "returns": torch.randn(n, generator=g)}


def test_fused_steps_equal_the_plain_ones():
    """torch.compile'd joint and discriminator steps: same losses and gradients (1e-5) on a fixed
    batch as the plain functions, and no silent fallback to the plain path."""
    from learner.algo.fused import Fused
    learner = _learner("ours")
    nets = learner.nets
    draws, mb = learner.draw_joint(1)[0], _fixed_minibatch(learner)
    n = 16
    g = torch.Generator().manual_seed(9)
    expert = {"obs": mb["obs"], "actions": mb["actions"], "z": torch.randn(n, 2, generator=g),
              "noise": torch.randn(n, learner.cfg.vail_dim, generator=g)}
    policy = {"obs": mb["obs"].flip(0), "actions": mb["actions"] * 0.5, "z": torch.randn(n, 2, generator=g),
              "noise": torch.randn(n, learner.cfg.vail_dim, generator=g)}
    beta = torch.tensor(0.3, dtype=torch.float64)

    def run(joint, disc):
        nets.zero_grad(set_to_none=True)
        total, st = joint(draws, mb)
        total.backward()
        d_loss, kl, dst = disc(expert, policy, beta)
        d_loss.backward()
        return total.detach(), d_loss.detach(), {k: float(v) for k, v in {**st, **dst}.items()}, _grads(learner)

    plain = run(learner.minibatch_loss, learner.disc_loss)
    fj, fd = Fused(learner.minibatch_loss, "joint step"), Fused(learner.disc_loss, "discriminator step")
    fused = run(fj, fd)
    assert fj.failed is None and fd.failed is None, (fj.failed, fd.failed)
    torch.testing.assert_close(fused[0], plain[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(fused[1], plain[1], rtol=1e-5, atol=1e-5)
    assert fused[2] == pytest.approx(plain[2], rel=1e-5, abs=1e-5)
    for k, gp in plain[3].items():
        torch.testing.assert_close(fused[3][k], gp, rtol=1e-5, atol=1e-5, msg=lambda m, k=k: f"{k}: {m}")


def test_a_failing_compiler_falls_back_to_the_plain_step(monkeypatch):
    from learner.algo import fused as fz

    def broken(*a, **k):
        raise RuntimeError("no compiler here")

    monkeypatch.setattr(torch, "compile", broken)
    said = []
    f = fz.Fused(lambda x: x * 2, "test step", log=said.append)
    assert float(f(torch.tensor(3.0))) == 6.0 and float(f(torch.tensor(4.0))) == 8.0
    assert f.failed and len(said) == 1 and "no compiler here" in said[0]
    assert fz.should_compile("auto", 499) is False and fz.should_compile("auto", 500) is True
    assert fz.should_compile("on", 1) is True and fz.should_compile("off", 10**6) is False


def test_grouped_clip_equals_clip_grad_norm_per_group():
    from learner.algo.steps import _clip_grads
    torch.manual_seed(0)
    groups = [[torch.nn.Parameter(torch.randn(5, 3)) for _ in range(3)], [torch.nn.Parameter(torch.randn(4))]]
    ref = [[torch.nn.Parameter(p.detach().clone()) for p in g] for g in groups]
    for g, r in zip(groups, ref):
        for p, q in zip(g, r):
            p.grad = torch.randn_like(p) * 3
            q.grad = p.grad.clone()
    got = _clip_grads(groups, 0.5)
    for g, r, norm in zip(groups, ref, got):
        torch.testing.assert_close(norm, torch.nn.utils.clip_grad_norm_(r, 0.5))
        for p, q in zip(g, r):
            torch.testing.assert_close(p.grad, q.grad)
    assert float(got[0]) > 0.5     # it did have to clip


def _adam_pair(lr=1e-3, **kw):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(6, 8), torch.nn.ReLU(), torch.nn.Linear(8, 3))
    twin = copy.deepcopy(net)
    return (net, torch.optim.Adam(net.parameters(), lr=lr, fused=True, **kw),
            twin, torch.optim.Adam(twin.parameters(), lr=lr, fused=True, **kw))


def test_direct_adam_step_is_bitwise_adams_step():
    """adam_step (the fused kernel called directly) against opt.step() on a twin: same weights
    and same optimizer state to the bit over steps with a changing lr (the anneal sets it), and
    the checkpointed state loads into either."""
    from learner.algo.adam import adam_step, clear_grads
    net, opt, twin, ref = _adam_pair(betas=(0.8, 0.95), eps=1e-6, weight_decay=0.01)
    start = [p.detach().clone() for p in net.parameters()]
    calls, step = [], opt.step
    opt.step = lambda *a, **k: (calls.append(1), step(*a, **k))[1]    # noqa: E731
    for i in range(6):
        for p, q in zip(net.parameters(), twin.parameters()):
            p.grad = torch.randn_like(p) * (i + 1)
            q.grad = p.grad.clone()
        for o in (opt, ref):
            o.param_groups[0]["lr"] = 1e-3 * (1 - i / 6)
        adam_step(opt)
        ref.step()
        for p, q in zip(net.parameters(), twin.parameters()):
            assert torch.equal(p, q), f"step {i}"
        for sp, sq in zip(opt.state.values(), ref.state.values()):
            assert all(torch.equal(sp[k], sq[k]) for k in ("exp_avg", "exp_avg_sq", "step"))
    assert all(not torch.equal(p, s) for p, s in zip(net.parameters(), start))   # it did step
    assert float(next(iter(opt.state.values()))["step"]) == 6
    assert len(calls) == 1       # only the first step (which creates the state) went through step()
    del opt.step
    clear_grads(list(net.parameters()))
    assert all(p.grad is None for p in net.parameters())
    ref.load_state_dict(opt.state_dict())          # same state layout as step()'s


def test_direct_adam_step_falls_back_to_step_where_it_does_not_apply():
    """amsgrad, a parameter without a gradient: opt.step() itself (same result as a twin's)."""
    from learner.algo.adam import adam_step
    for kw, drop in (({"amsgrad": True}, False), ({}, True)):
        net, opt, twin, ref = _adam_pair(**kw)
        for _ in range(3):
            for j, (p, q) in enumerate(zip(net.parameters(), twin.parameters())):
                p.grad = None if drop and j == 0 else torch.randn_like(p)
                q.grad = None if p.grad is None else p.grad.clone()
            adam_step(opt)
            ref.step()
        for p, q in zip(net.parameters(), twin.parameters()):
            assert torch.equal(p, q)


def test_an_update_on_absurd_data_skips_its_steps_and_keeps_the_weights_finite():
    """A rollout that slipped past the stream's bounds (here 3e38 in one observation) makes every
    loss non-finite: the learner refuses those steps, counts them, and its weights stay finite."""
    from actors.worker import RolloutWorker
    learner = _learner("ours")
    cfg = learner.cfg
    w = RolloutWorker(spec=learner.spec, expert=learner.expert, num_envs=cfg.actors, latent_dim=cfg.latent_dim,
                      actor_index=0, seed=0)
    w.set_weights(learner.actor_weights(), 0)
    rollouts = w.rollout_split(cfg.horizon, cfg.actors)
    rollouts[0].obs[3, 0, :] = 3e38
    before = {k: v.clone() for k, v in learner.nets.state_dict().items()}
    m = learner.update(rollouts)
    assert m["learner/skipped_steps"] > 0 and learner.skipped_steps == m["learner/skipped_steps"]
    for k, v in learner.nets.state_dict().items():
        assert torch.isfinite(v).all(), k
    # a clean batch afterwards trains normally
    clean = w.rollout_split(cfg.horizon, cfg.actors)
    m2 = learner.update(clean)
    assert m2["learner/skipped_steps"] == 0.0
    assert any(not torch.equal(before[k], v) for k, v in learner.nets.state_dict().items())


def test_non_finite_weights_are_never_checkpointed(tmp_path):
    from learner.data.checkpoint import list_checkpoints
    from learner.runtime.session import NonFiniteWeightsError, TrainingSession
    cfg = TrainConfig(**{**SMALL, "runtime": "inline", "iterations": 2})
    said = []
    s = TrainingSession.open(cfg, tmp_path / "run", resume=False, runtime="inline", log=said.append)
    good = s.checkpoint(1)
    with torch.no_grad():
        s.state.nets.policy.log_std.fill_(float("nan"))
    with pytest.raises(NonFiniteWeightsError, match="policy.log_std"):
        s.checkpoint(2)
    s.finish(2)                               # the final checkpoint is refused too, with a message
    assert list_checkpoints(tmp_path / "run") == [good]
    assert any("non-finite" in m for m in said)


def test_mean_stats_and_finite_check_against_naive_values():
    """Per-key means over the steps that have the key (tensors and floats alike, in float64), and
    the finiteness check of losses and norms."""
    from learner.algo.steps import _finite, _mean_stats
    steps = [{"a": torch.tensor(1.0), "b": torch.tensor(0.1)},
             {"a": torch.tensor(2.5), "c": 4.0},
             {"a": torch.tensor([3.0]), "b": torch.tensor(0.2, dtype=torch.float64), "c": 1}]
    got = _mean_stats(steps)
    assert list(got) == ["a", "b", "c"]
    assert got["a"] == pytest.approx((1.0 + 2.5 + 3.0) / 3, abs=1e-12)
    assert got["b"] == pytest.approx((float(torch.tensor(0.1)) + 0.2) / 2, abs=1e-12)
    assert got["c"] == pytest.approx(2.5, abs=1e-12)
    assert _mean_stats([]) == {}
    assert _finite(torch.tensor(1.0), torch.tensor(-3e38))
    for bad in (float("nan"), float("inf"), -float("inf")):
        assert not _finite(torch.tensor(1.0), torch.tensor(bad))


def test_task_names_appear_only_in_the_registry_and_their_own_modules():
    """A task is one module plus one registry entry: no other code compares with, or branches on, a
    task's name (the paper's per-task numbers in the model registry are data keyed by it)."""
    from common.tasks import REGISTRY
    names = {e.name: e.module for e in REGISTRY.values()}
    allowed = {ROOT / "common" / "tasks.py", ROOT / "common" / "models.py"}
    found = []
    for path in list(ROOT.glob("common/*.py")) + list(ROOT.glob("actors/*.py")) + list(ROOT.glob("learner/**/*.py")):
        if path in allowed:
            continue
        tree = ast.parse(path.read_text())
        keys = {id(n.slice) for n in ast.walk(tree) if isinstance(n, ast.Subscript)}   # a result's JSON keys
        keys |= {id(k) for n in ast.walk(tree) if isinstance(n, ast.Dict) for k in n.keys if k is not None}
        for node in ast.walk(tree):
            if id(node) in keys:
                continue
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in names:
                own = path.parent.name == "tasks" and path.stem == names[node.value]
                if not own:
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.value!r}")
    assert found == []


def test_every_registered_task_has_a_module_with_a_loader():
    import importlib

    from common.tasks import REGISTRY, task_entry
    for entry in REGISTRY.values():
        mod = importlib.import_module(f"learner.data.tasks.{entry.module}")
        assert callable(mod.load), entry.name
    assert task_entry("gym:Pendulum-v1").name == "gym" and task_entry("gym").name == "gym"
    assert task_entry("runs/my.npz").name == "npz"
    with pytest.raises(ValueError, match="not a task"):
        task_entry("gymnasium")
    with pytest.raises(ValueError, match="not a task"):
        task_entry(".npz")
    with pytest.raises(ValueError, match="not a task"):
        task_entry("npz")


def test_sampled_expert_codes_for_the_discriminator():
    """disc_codes = "sampled": an expert step's code is drawn from q(z | window) like the policy's;
    "means" (the default) gives the mean and draws nothing."""
    from types import SimpleNamespace
    from learner.algo.adversarial import EncoderLatent
    mu, logvar = torch.full((4000, 2), 0.5), torch.log(torch.full((4000, 2), 0.09))    # sigma 0.3
    nets = SimpleNamespace(encoder=lambda w: (mu, logvar))
    gen = torch.Generator().manual_seed(0)
    before = gen.get_state()
    assert torch.equal(EncoderLatent().expert_disc_code(nets, lambda: None, 4000, 2, gen), mu)
    assert torch.equal(gen.get_state(), before)
    z = EncoderLatent(sampled_expert_codes=True).expert_disc_code(nets, lambda: None, 4000, 2, gen)
    assert abs(float(z.mean()) - 0.5) < 0.02 and abs(float(z.std()) - 0.3) < 0.02


def test_no_class_is_over_200_lines_but_the_config():
    """The house rule: a class that grows past 200 lines is split (the config dataclass, which is
    one documented field per key, aside)."""
    long = []
    for path in list(ROOT.glob("common/*.py")) + list(ROOT.glob("actors/*.py")) + list(ROOT.glob("learner/**/*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and node.name != "TrainConfig":
                size = node.end_lineno - node.lineno + 1
                if size > 200:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({size} lines)")
    assert long == []
