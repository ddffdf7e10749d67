"""The corrective term: its labels, the expert moves it reads, and its loss against a naive loop."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from common.config import TrainConfig
from learner.data.task import generate_experts
from common.envs import KinematicSpec
from learner.data.tasks.circle import spec as circle_spec
from common.expert_arrays import ExpertArrays, build_expert_arrays
from tests.learner_helper import Learner
from learner.algo.sampler import ExpertSampler
from learner.algo.terms import CorrectiveTerm, StepContext, corrective_actions, expert_moves


def test_corrective_actions_by_rule_hand_values():
    moves = torch.tensor([[3.0, 4.0], [0.0, -0.5], [0.0, 0.0], [2.0, -0.25]])
    direction = corrective_actions(moves, "direction", 1.0)
    torch.testing.assert_close(direction, torch.tensor([[0.6, 0.8], [0.0, -1.0], [1.0, 0.0],
                                                        [2.0 / math.hypot(2, 0.25), -0.25 / math.hypot(2, 0.25)]]))
    disp = corrective_actions(moves, "displacement", 0.5)
    torch.testing.assert_close(disp, torch.tensor([[0.5, 0.5], [0.0, -0.5], [0.0, 0.0], [0.5, -0.25]]))


def test_expert_moves_are_next_minus_current_position_and_the_action_at_the_end():
    es = generate_experts("circle", per_mode=2, seed=5)
    spec = circle_spec()
    arrays = build_expert_arrays(es, window=4, history=spec.history)
    moves = expert_moves(arrays, spec)
    acts = es.action_arrays()
    for i in range(es.num_trajectories):
        p = es.positions[i]
        lo, hi = arrays.step_offsets[i], arrays.step_offsets[i + 1]
        assert hi - lo == len(p) - 1
        # every step but the last: where the demonstration went next (noise included)
        np.testing.assert_allclose(moves[lo:hi - 1], np.diff(p, axis=0)[:-1], atol=1e-6)
        # the last step: speed * a / |a|, the move its action makes without noise
        a = acts[i][-1]
        np.testing.assert_allclose(moves[hi - 1], 0.02 * a / np.linalg.norm(a), atol=1e-6)


def test_corrective_loss_against_a_naive_loop():
    """Shifted (and drifting) histories, codes, labels and NLL recomputed row by row from one draw."""
    cfg = TrainConfig(demos_per_mode=8, corrective_coef=2.5, corrective_scale=1.5, corrective_drift=0.7,
                      corrective_windows=3, corrective_steps=4, seed=2)
    es = generate_experts("circle", per_mode=8, seed=1)
    spec = circle_spec()
    arrays = build_expert_arrays(es, window=cfg.window, history=spec.history)
    learner = Learner(cfg, spec, arrays)
    term = next(t for t in learner.terms if t.name == "corrective")
    draw = term.draw(ExpertSampler(arrays, np.random.default_rng(0)), torch.Generator().manual_seed(0), 2)[1]
    moves = torch.from_numpy(expert_moves(arrays, spec))
    ctx = StepContext(nets=learner.nets, expert_states=torch.from_numpy(arrays.states),
                      expert_actions=torch.from_numpy(arrays.actions))
    nets = learner.nets
    with torch.no_grad():
        enc = nets.encoder(draw["windows"])
        obs, z = term.policy_rows(draw, enc, ctx)
        means = nets.policy.head(obs, z)
        loss, stats = term.loss(draw, enc, means, ctx)
        scale = 1.5 * float(np.linalg.norm(expert_moves(arrays, spec), axis=1).mean())
        log_std = nets.policy.clamped_log_std().double()
        nll, k = 0.0, 0
        for w in range(3):
            zw = enc[0][w] + torch.exp(0.5 * enc[1][w]) * draw["noise"][w]
            for j in range(4):
                row = int(draw["rows"][w, j])
                m = moves[row].double()
                d = draw["offsets"][k].double() * scale
                d = d - (d @ m) / (m @ m) * m                      # across the path only
                v = draw["drift"][k].double() * scale * 0.7 / 1.5
                v = v - (v @ m) / (m @ m) * m
                assert abs(float(d @ m)) < 1e-9 and abs(float(v @ m)) < 1e-9
                s = torch.from_numpy(arrays.states[row]).double().clone()
                for h in range(spec.history):                      # oldest point first
                    s[2 * h: 2 * h + 2] += d - (spec.history - 1 - h) * v
                torch.testing.assert_close(obs[k].double(), s, atol=1e-5, rtol=0)
                torch.testing.assert_close(z[k], zw, atol=1e-6, rtol=0)
                target = (m - d) / (m - d).norm()
                u = nets.policy.act_norm(target.float()).double()
                mu = nets.policy.head(s.float()[None], zw[None])[0].double()
                nll += float(((u - mu) ** 2 / (2 * torch.exp(2 * log_std)) + log_std + 0.5 * math.log(2 * math.pi)).sum())
                k += 1
    assert stats["loss/corrective_nll"].item() == pytest.approx(nll / 12, rel=1e-4)
    assert loss.item() == pytest.approx(2.5 * nll / 12, rel=1e-4)


def test_corrective_codes_do_not_train_the_encoder():
    cfg = TrainConfig(demos_per_mode=8, corrective_coef=1.0, vae_coef=0.0, sia_coef=0.0, mmd_coef=0.0)
    es = generate_experts("circle", per_mode=8, seed=1)
    arrays = build_expert_arrays(es, window=cfg.window, history=5)
    learner = Learner(cfg, circle_spec(), arrays)
    assert [t.name for t in learner.terms] == ["corrective"]
    loss, _ = learner.representation_loss()
    loss.backward()
    assert all(p.grad is None or not p.grad.any() for p in learner.nets.encoder.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in learner.nets.policy.parameters())


def test_displacement_tasks_clip_the_corrective_action():
    spec = KinematicSpec(name="custom", dim=3, history=2, action_rule="displacement", speed=1.0, max_action=0.05,
                         max_steps=10, step_noise=0.0, start_noise=0.0, start_center=(0, 0, 0),
                         low=(-1, -1, -1), high=(1, 1, 1))
    cfg = TrainConfig(corrective_coef=1.0)
    states = np.zeros((4, 6), dtype=np.float32)         # two trajectories of 2 steps, history 2, dim 3
    arrays = ExpertArrays(states=states, actions=np.full((4, 3), 0.01, dtype=np.float32),
                          step_offsets=np.array([0, 2, 4]), window_offsets=np.array([0, 2, 4]), window=1)
    term = CorrectiveTerm(cfg, spec, arrays)
    out = corrective_actions(torch.tensor([[0.2, -0.01, -0.3]]), term.rule, term.max_action)
    torch.testing.assert_close(out, torch.tensor([[0.05, -0.01, -0.05]]))


def test_corrective_gain_labels_turn_back_by_a_share_of_the_offset():
    """With gain g the label is the unit vector of m - g * delta (the term's NLL from it), and at
    offsets of several steps it turns away from the path far less than the one-step label."""
    es = generate_experts("circle", per_mode=4, seed=1)
    spec = circle_spec()
    arrays = build_expert_arrays(es, window=4, history=spec.history)
    ctx = StepContext(nets=None, expert_states=torch.from_numpy(arrays.states),
                      expert_actions=torch.from_numpy(arrays.actions))
    cos = {}
    for g in (1.0, 0.2):
        cfg = TrainConfig(demos_per_mode=4, corrective_coef=1.0, corrective_scale=6.0, corrective_gain=g,
                          corrective_windows=3, corrective_steps=4, seed=2)
        learner = Learner(cfg, spec, arrays)
        term = next(t for t in learner.terms if t.name == "corrective")
        draw = term.draw(ExpertSampler(arrays, np.random.default_rng(0)), torch.Generator().manual_seed(0), 1)[0]
        ctx.nets = learner.nets
        m = expert_moves(arrays, spec)[draw["rows"].reshape(-1).numpy()].astype(np.float64)
        d = term.offsets(draw, ctx).double().numpy()
        want = m - g * d
        want /= np.linalg.norm(want, axis=1, keepdims=True)
        with torch.no_grad():       # the term's NLL, from these labels
            enc = learner.nets.encoder(draw["windows"])
            obs, z = term.policy_rows(draw, enc, ctx)
            means = learner.nets.policy.head(obs, z).double()
            _, stats = term.loss(draw, enc, means.float(), ctx)
            u = learner.nets.policy.act_norm(torch.from_numpy(want).float()).double()
            log_std = learner.nets.policy.clamped_log_std().double()
            nll = ((u - means) ** 2 / (2 * torch.exp(2 * log_std)) + log_std + 0.5 * math.log(2 * math.pi)).sum(1)
        assert stats["loss/corrective_nll"].item() == pytest.approx(nll.mean().item(), rel=1e-4)
        cos[g] = float((want * m / np.linalg.norm(m, axis=1, keepdims=True)).sum(1).mean())
    assert cos[0.2] > cos[1.0] + 0.1
