"""The blend term: centres found by k-means of encoder means, and its loss against a naive loop."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from common.clusters import best_kmeans
from common.config import TrainConfig
from common.expert_arrays import build_expert_arrays
from learner.algo.sampler import ExpertSampler
from learner.algo.terms import StepContext
from learner.data.task import generate_experts
from learner.data.tasks.circle import spec as circle_spec
from tests.learner_helper import Learner


def _learner(**kw):
    cfg = TrainConfig(demos_per_mode=8, seed=2, **kw)
    es = generate_experts("circle", per_mode=8, seed=1)
    spec = circle_spec()
    arrays = build_expert_arrays(es, window=cfg.window, history=spec.history)
    return Learner(cfg, spec, arrays), arrays


def test_best_kmeans_finds_three_separated_groups():
    rng = np.random.default_rng(0)
    centres = np.array([[-2.0, 0.0], [2.0, 0.0], [0.0, 3.0]])
    x = np.concatenate([c + 0.1 * rng.standard_normal((30, 2)) for c in centres])
    labels, k, sil = best_kmeans(x, 6, np.random.default_rng(1))
    assert k == 3 and sil > 0.8
    for g in range(3):      # each group is one of the true ones
        assert len(np.unique(labels[g * 30:(g + 1) * 30])) == 1
    assert best_kmeans(x[:2], 6, np.random.default_rng(1)) is None


def test_blend_term_is_off_by_default_and_on_with_a_weight():
    learner, _ = _learner()
    assert "blend" not in [t.name for t in learner.terms]
    learner, _ = _learner(blend_coef=0.5)
    assert "blend" in [t.name for t in learner.terms]


def test_blend_centres_are_the_kmeans_centres_of_encoder_means():
    learner, arrays = _learner(blend_coef=1.0)
    term = next(t for t in learner.terms if t.name == "blend")
    term.refresh(learner.nets, ExpertSampler(arrays, np.random.default_rng(4)))
    # the same draws by hand
    s = ExpertSampler(arrays, np.random.default_rng(4))
    with torch.no_grad():
        mu = learner.nets.encoder(torch.from_numpy(s.window_features(s.windows(term.CENTRE_WINDOWS))))[0].double().numpy()
    labels, k, _ = best_kmeans(mu, term.MAX_MODES, s.rng, restarts=2)
    assert term.k == k >= 2
    np.testing.assert_allclose(term.centres, np.stack([mu[labels == j].mean(0) for j in range(k)]), atol=1e-6)
    before = term.centres.copy()        # kept until REFRESH_EVERY calls have passed
    with torch.no_grad():
        learner.nets.encoder.net[-1].bias.add_(1.0)     # the encoder changes; the centres wait
    for _ in range(term.REFRESH_EVERY - 1):
        term.refresh(learner.nets, s)
        np.testing.assert_array_equal(term.centres, before)
    term.refresh(learner.nets, s)
    assert not np.allclose(term.centres, before)


def test_blend_loss_against_a_naive_loop():
    learner, arrays = _learner(blend_coef=2.0, blend_pairs=5)
    term = next(t for t in learner.terms if t.name == "blend")
    term.centres = np.array([[-1.0, 0.5], [0.8, 0.9], [0.3, -1.2]], dtype=np.float32)
    term.k = 3
    draw = term.draw(ExpertSampler(arrays, np.random.default_rng(0)), torch.Generator().manual_seed(0), 2)[1]
    nets = learner.nets
    ctx = StepContext(nets=nets, expert_states=torch.from_numpy(arrays.states),
                      expert_actions=torch.from_numpy(arrays.actions))
    with torch.no_grad():
        obs, z = term.policy_rows(draw, None, ctx)
        loss, stats = term.loss(draw, None, nets.policy.head(obs, z), ctx)
        total, n = 0.0, 0
        for p in range(5):
            ca, cb = draw["ends"][0, p].double(), draw["ends"][1, p].double()
            assert not torch.equal(ca, cb)          # two different centres
            assert any(torch.allclose(ca.float(), torch.from_numpy(c)) for c in term.centres)
            a = float(draw["alpha"][p, 0])
            assert 0.0 <= a <= 1.0
            for j in range(term.STATES):
                s = torch.from_numpy(arrays.states[int(draw["rows"][p, j])])[None]
                mu = lambda code: nets.policy.head(s, code.float()[None])[0].double()   # noqa: E731
                target = (1 - a) * mu(ca) + a * mu(cb)
                total += float(((mu((1 - a) * ca + a * cb) - target) ** 2).sum())
                n += 1
    assert stats["loss/blend"].item() == pytest.approx(total / n, rel=1e-4)
    assert loss.item() == pytest.approx(2.0 * total / n, rel=1e-4)


def test_blend_trains_the_policy_only_and_steps_lower_it():
    learner, arrays = _learner(blend_coef=1.0, vae_coef=0.0, sia_coef=0.0, mmd_coef=0.0, corrective_coef=0.0)
    assert [t.name for t in learner.terms] == ["blend"]
    loss, _ = learner.representation_loss()
    loss.backward()
    assert all(p.grad is None or not p.grad.any() for p in learner.nets.encoder.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in learner.nets.policy.parameters())
    term = learner.terms[0]
    term.refresh = lambda nets, sampler: None          # fixed centres, far apart
    term.centres, term.k = np.array([[-2.0, 0.0], [2.0, 0.5], [0.0, -2.5]], dtype=np.float32), 3
    torch.manual_seed(0)
    with torch.no_grad():                               # a policy far from linear in z
        for prm in learner.nets.policy.parameters():
            prm.mul_(2.0)
    opt = torch.optim.Adam(learner.nets.policy.parameters(), lr=1e-3)
    seen = []
    for _ in range(80):
        loss, st = learner.representation_loss()
        seen.append(float(st["loss/blend"]))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert np.mean(seen[-10:]) < 0.3 * np.mean(seen[:10])


def test_blend_on_rollout_states_reads_the_minibatch_and_falls_back_to_experts():
    learner, arrays = _learner(blend_coef=1.0, blend_pairs=3, blend_states="rollouts")
    term = next(t for t in learner.terms if t.name == "blend")
    term.centres, term.k = np.array([[-1.0, 0.0], [1.0, 0.0]], dtype=np.float32), 2
    draw = term.draw(ExpertSampler(arrays, np.random.default_rng(0)), torch.Generator().manual_seed(3), 1)[0]
    obs = torch.randn(10, arrays.states.shape[1])
    ctx = StepContext(nets=learner.nets, expert_states=torch.from_numpy(arrays.states),
                      expert_actions=torch.from_numpy(arrays.actions), ppo_obs=obs)
    states, codes = term.policy_rows(draw, None, ctx)
    want = obs[(draw["where"] * 10).long()]
    torch.testing.assert_close(states, want.repeat(3, 1))
    assert codes.shape == (3 * 3 * term.STATES, 2)
    ctx.ppo_obs = None          # no minibatch (the representation step): expert states
    states, _ = term.policy_rows(draw, None, ctx)
    torch.testing.assert_close(states, torch.from_numpy(arrays.states)[draw["rows"].reshape(-1)].repeat(3, 1))
