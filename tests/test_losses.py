"""learner/algo/losses.py against values worked out by hand (arithmetic in the comments) or against
naive references written here with plain Python loops and ``math``."""

import math
import random

import numpy as np
import pytest
import torch

from learner.algo.losses import (
    contrastive_loss,
    cvae_loss,
    discriminator_bce,
    gae,
    gaussian_kl_standard,
    gradient_penalty,
    ppo_clip_loss,
    reward_from_logits,
    value_loss,
    vail_beta_update,
    vail_loss,
)

torch.set_num_threads(1)

D = torch.float64


def t(x):
    return torch.tensor(x, dtype=D)


def close(actual, expected, tol=1e-9):
    actual = torch.as_tensor(actual, dtype=D)
    expected = torch.as_tensor(expected, dtype=D)
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    assert torch.allclose(actual, expected, atol=tol, rtol=0), (actual, expected)


# ============================================================================ gae
# One env, three steps, gamma = 0.9, lam = 0.8 (gamma * lam = 0.72).
# rewards r = (1, 2, 3), values V = (0.5, 1.0, 1.5), V(after last step) = 2.0
R3 = [[1.0], [2.0], [3.0]]
V3 = [[0.5], [1.0], [1.5]]
G, L = 0.9, 0.8


def test_gae_hand_no_done_bootstraps_from_last_values():
    # delta_2 = 3 + 0.9*2.0 - 1.5 = 3.3                 A_2 = 3.3
    # delta_1 = 2 + 0.9*1.5 - 1.0 = 2.35                A_1 = 2.35 + 0.72*3.3   = 4.726
    # delta_0 = 1 + 0.9*1.0 - 0.5 = 1.4                 A_0 = 1.4  + 0.72*4.726 = 4.80272
    # returns = A + V = (5.30272, 5.726, 4.8)
    adv, ret = gae(t(R3), t(V3), t([[0.0], [0.0], [0.0]]), t([2.0]), G, L)
    close(adv, [[4.80272], [4.726], [3.3]])
    close(ret, [[5.30272], [5.726], [4.8]])


def test_gae_hand_done_in_the_middle_cuts_bootstrap_and_trace():
    # the episode ENDS with step 1; step 2 starts a new one (still cut off -> bootstrap 2.0)
    # delta_2 = 3 + 0.9*2.0 - 1.5 = 3.3                 A_2 = 3.3
    # delta_1 = 2 + 0 - 1.0 = 1.0 (no V_2 through done) A_1 = 1.0 (no 0.72*A_2)
    # delta_0 = 1 + 0.9*1.0 - 0.5 = 1.4                 A_0 = 1.4 + 0.72*1.0 = 2.12
    # returns = (2.62, 2.0, 4.8)
    adv, ret = gae(t(R3), t(V3), t([[0.0], [1.0], [0.0]]), t([2.0]), G, L)
    close(adv, [[2.12], [1.0], [3.3]])
    close(ret, [[2.62], [2.0], [4.8]])


def test_gae_bool_dones_same_as_float_dones():
    a_f, _ = gae(t(R3), t(V3), t([[0.0], [1.0], [0.0]]), t([2.0]), G, L)
    a_b, _ = gae(t(R3), t(V3), torch.tensor([[False], [True], [False]]), t([2.0]), G, L)
    close(a_b, a_f)


def test_gae_done_at_last_step_ignores_last_values():
    # delta_2 = 3 - 1.5 = 1.5                           A_2 = 1.5
    # A_1 = 2.35 + 0.72*1.5  = 3.43
    # A_0 = 1.4  + 0.72*3.43 = 3.8696
    for last in (2.0, -100.0):
        adv, ret = gae(t(R3), t(V3), t([[0.0], [0.0], [1.0]]), t([last]), G, L)
        close(adv, [[3.8696], [3.43], [1.5]])
        close(ret, [[4.3696], [4.43], [3.0]])


def test_gae_last_values_change_propagates_discounted():
    # without dones, raising V(after last step) by 1 raises A_t by gamma * (gamma*lam)^(T-1-t):
    # A_2 += 0.9, A_1 += 0.9*0.72 = 0.648, A_0 += 0.9*0.72^2 = 0.46656
    a0, _ = gae(t(R3), t(V3), t([[0.0]] * 3), t([2.0]), G, L)
    a1, _ = gae(t(R3), t(V3), t([[0.0]] * 3), t([3.0]), G, L)
    close(a1 - a0, [[0.46656], [0.648], [0.9]])


def _gae_reference(r, v, d, last, gamma, lam):
    """Forward-looking sum: A_t = sum_k (gamma*lam)^k delta_{t+k}, stopping after a done."""
    T, B = len(r), len(r[0])
    adv = [[0.0] * B for _ in range(T)]
    for b in range(B):
        for s in range(T):
            acc, coef = 0.0, 1.0
            for k in range(s, T):
                nxt = last[b] if k == T - 1 else v[k + 1][b]
                nd = 0.0 if d[k][b] else 1.0
                delta = r[k][b] + gamma * nxt * nd - v[k][b]
                acc += coef * delta
                if d[k][b]:
                    break
                coef *= gamma * lam
            adv[s][b] = acc
    return adv


def test_gae_random_against_naive_reference():
    rnd = random.Random(1234)
    T, B = 7, 3
    r = [[rnd.uniform(-1, 1) for _ in range(B)] for _ in range(T)]
    v = [[rnd.uniform(-2, 2) for _ in range(B)] for _ in range(T)]
    d = [[rnd.random() < 0.3 for _ in range(B)] for _ in range(T)]
    d[2][0] = True   # make sure there are dones in the middle, and a column without any
    d[5][1] = True
    for row in d:
        row[2] = False
    last = [rnd.uniform(-2, 2) for _ in range(B)]
    gamma, lam = 0.97, 0.9
    adv, ret = gae(t(r), t(v), torch.tensor(d), t(last), gamma, lam)
    assert adv.shape == (T, B) and ret.shape == (T, B)
    close(adv, _gae_reference(r, v, d, last, gamma, lam), tol=1e-10)
    close(ret, adv + t(v), tol=1e-12)


def test_gae_returns_equal_adv_plus_values():
    g = torch.Generator().manual_seed(0)
    r, v = torch.randn(5, 4, generator=g), torch.randn(5, 4, generator=g)
    d = torch.rand(5, 4, generator=g) < 0.3
    adv, ret = gae(r, v, d, torch.randn(4, generator=g), 0.99, 0.95)
    assert torch.allclose(ret, adv + v)


@pytest.mark.parametrize("shapes", [((3, 2), (3, 1), (3, 2)), ((3, 2), (3, 2), (2, 2)),
                                    ((3, 2), (2, 3), (3, 2))])
def test_gae_shape_mismatch_raises(shapes):
    rs, vs, ds = shapes
    with pytest.raises(ValueError, match="shape mismatch"):
        gae(torch.zeros(rs), torch.zeros(vs), torch.zeros(ds), torch.zeros(2), 0.9, 0.8)


# ============================================================================ ppo_clip_loss
# clip = 0.2 -> allowed ratio range [0.8, 1.2]; ratios r = (0.5, 1.0, 1.1, 1.5)
RATIOS = [0.5, 1.0, 1.1, 1.5]


def _logps(ratios):
    old = t([0.3, -1.2, 0.7, -0.4])          # arbitrary old log-probs
    new = old + t([math.log(x) for x in ratios])
    return new, old


def test_ppo_positive_advantages_hand():
    # A = 2:   r*A         = (1.0, 2.0, 2.2, 3.0)
    #          clip(r)*A   = (1.6, 2.0, 2.2, 2.4)
    #          min         = (1.0, 2.0, 2.2, 2.4)  -> mean 7.6/4 = 1.9 -> loss -1.9
    new, old = _logps(RATIOS)
    loss, stats = ppo_clip_loss(new, old, t([2.0] * 4), 0.2)
    close(loss, -1.9)
    # |r - 1| > 0.2 for r = 0.5 and 1.5 -> 2 of 4
    close(stats["clip_fraction"], 0.5)


def test_ppo_negative_advantages_hand():
    # A = -2:  r*A         = (-1.0, -2.0, -2.2, -3.0)
    #          clip(r)*A   = (-1.6, -2.0, -2.2, -2.4)
    #          min         = (-1.6, -2.0, -2.2, -3.0) -> mean -8.8/4 = -2.2 -> loss 2.2
    new, old = _logps(RATIOS)
    loss, stats = ppo_clip_loss(new, old, t([-2.0] * 4), 0.2)
    close(loss, 2.2)
    close(stats["clip_fraction"], 0.5)


def test_ppo_mixed_advantages_hand_and_stats():
    # A = (1, -1, 2, -2):
    #   r*A       = (0.5, -1.0, 2.2, -3.0)
    #   clip(r)*A = (0.8, -1.0, 2.2, -2.4)
    #   min       = (0.5, -1.0, 2.2, -3.0) -> mean -1.3/4 = -0.325 -> loss 0.325
    new, old = _logps(RATIOS)
    loss, stats = ppo_clip_loss(new, old, t([1.0, -1.0, 2.0, -2.0]), 0.2)
    close(loss, 0.325)
    close(stats["clip_fraction"], 0.5)
    # approx_kl = mean((r - 1) - log r)
    kl = sum((x - 1.0) - math.log(x) for x in RATIOS) / 4
    close(stats["approx_kl"], kl)


def test_ppo_clip_fraction_counts_only_outside_range():
    # ratios (0.85, 0.9, 1.15, 1.3) with clip 0.2: only 1.3 is outside [0.8, 1.2] -> 0.25
    new, old = _logps([0.85, 0.9, 1.15, 1.3])
    _, stats = ppo_clip_loss(new, old, t([1.0] * 4), 0.2)
    close(stats["clip_fraction"], 0.25)
    # ratios (0.85, 0.95, 1.15, 1.3), clip 0.1: 0.85, 1.15 and 1.3 are outside [0.9, 1.1] -> 0.75
    new, old = _logps([0.85, 0.95, 1.15, 1.3])
    _, stats = ppo_clip_loss(new, old, t([1.0] * 4), 0.1)
    close(stats["clip_fraction"], 0.75)


def test_ppo_gradient_zero_where_clipped():
    # A = 2 > 0: r = 1.5 is clipped (min picks 2.4) -> no gradient; r = 0.5 is not clipped
    # (min picks r*A) -> d(-mean(r A))/d logp_new = -r*A/4 = -0.5*2/4 = -0.25
    new, old = _logps(RATIOS)
    new = new.clone().requires_grad_(True)
    loss, _ = ppo_clip_loss(new, old, t([2.0] * 4), 0.2)
    loss.backward()
    # entries: r=0.5 -> -0.25; r=1.0 -> -1*2/4 = -0.5; r=1.1 -> -1.1*2/4 = -0.55; r=1.5 -> 0
    close(new.grad, [-0.25, -0.5, -0.55, 0.0])


def test_ppo_no_change_gives_minus_mean_advantage():
    lp = t([0.1, -0.3, 0.5])
    loss, stats = ppo_clip_loss(lp, lp.clone(), t([1.0, 2.0, -6.0]), 0.2)
    close(loss, 1.0)  # -(1 + 2 - 6)/3
    close(stats["clip_fraction"], 0.0)
    close(stats["approx_kl"], 0.0)


# ============================================================================ value_loss


def test_value_loss_hand():
    # diffs (1, 0, -2) -> squares (1, 0, 4) -> mean 5/3 -> * 0.5 = 5/6
    close(value_loss(t([1.0, 2.0, 3.0]), t([0.0, 2.0, 5.0])), 5.0 / 6.0)
    close(value_loss(t([1.5, -2.0]), t([1.5, -2.0])), 0.0)


# ============================================================================ reward_from_logits


def test_reward_at_zero_is_log2():
    # D = sigmoid(0) = 0.5 -> -log(1 - 0.5) = log 2
    close(reward_from_logits(t([0.0])), [math.log(2.0)], tol=1e-12)


def test_reward_large_negative_logit_is_about_zero_and_positive():
    # D ~ e^-40 -> -log(1 - e^-40) ~ e^-40 ~ 4.2e-18
    r = float(reward_from_logits(t([-40.0])))
    assert 0.0 < r < 1e-17


def test_reward_is_finite_and_increasing_for_large_logits():
    # float32: sigmoid(50) == 1 exactly, so -log(1 - D + 1e-8) would sit at 18.42 from here on;
    # softplus keeps growing like the logit itself
    xs = torch.tensor([20.0, 50.0, 100.0, 1e4, 1e30])
    r = reward_from_logits(xs)
    assert torch.isfinite(r).all()
    assert (r[1:] > r[:-1]).all()
    torch.testing.assert_close(r, xs, rtol=1e-6, atol=0.0)


def test_reward_matches_naive_reference_and_is_increasing():
    xs = [-6.0, -2.5, -0.3, 0.0, 0.4, 1.7, 5.0]
    ref = [-math.log(1.0 - 1.0 / (1.0 + math.exp(-x))) for x in xs]
    r = reward_from_logits(t(xs))
    close(r, ref, tol=1e-10)
    assert (r[1:] > r[:-1]).all()  # high logit = expert-like = high reward
    # the paper's guarded form -log(1 - D + 1e-8) is smaller by log(1 + 1e-8 / (1 - D)) ~ 1e-8 / (1 - D)
    for x, got in zip(xs, r.tolist()):
        one_minus_d = 1.0 - 1.0 / (1.0 + math.exp(-x))
        guarded = -math.log(one_minus_d + 1e-8)
        assert got - guarded == pytest.approx(1e-8 / one_minus_d, rel=1e-3)


# ============================================================================ discriminator_bce


def test_bce_zero_logits_is_log2():
    # sigmoid(0) = 0.5 on both sides: -log 0.5 = log 2 each -> 0.5*(log2 + log2) = log 2
    loss, stats = discriminator_bce(t([0.0, 0.0, 0.0]), t([0.0, 0.0]))
    close(loss, math.log(2.0))
    close(stats["acc_expert"], 0.0)  # 0 is not > 0
    close(stats["acc_policy"], 0.0)  # 0 is not < 0


def test_bce_labels_hand_and_side_means():
    # expert (label 1): -log sigmoid(x) = log(1 + e^-x)   -> mean over 2 expert logits
    # policy (label 0): -log(1 - sigmoid(x)) = log(1 + e^x)  -> mean over 1 policy logit
    # expert (1, -1), policy (0.5):
    #   le = (log(1+e^-1) + log(1+e^1)) / 2 ; lp = log(1+e^0.5) ; loss = (le + lp) / 2
    le = (math.log(1 + math.exp(-1)) + math.log(1 + math.exp(1))) / 2
    lp = math.log(1 + math.exp(0.5))
    loss, _ = discriminator_bce(t([1.0, -1.0]), t([0.5]))
    close(loss, 0.5 * (le + lp))
    # confident correct discriminator -> small loss; swapping the sides -> large loss
    good, _ = discriminator_bce(t([4.0, 5.0]), t([-4.0, -6.0]))
    bad, _ = discriminator_bce(t([-4.0, -6.0]), t([4.0, 5.0]))
    # good = 0.5*((log(1+e^-4)+log(1+e^-5))/2 + (log(1+e^-4)+log(1+e^-6))/2)
    hand = 0.5 * ((math.log1p(math.exp(-4)) + math.log1p(math.exp(-5))) / 2
                  + (math.log1p(math.exp(-4)) + math.log1p(math.exp(-6))) / 2)
    close(good, hand)
    assert float(bad) > 3.0 > float(good)


def test_bce_accuracies():
    # expert (3, 1, -2, 0.5): 3 of 4 > 0 -> 0.75 ; policy (-1, 2, -0.1): 2 of 3 < 0 -> 2/3
    _, stats = discriminator_bce(t([3.0, 1.0, -2.0, 0.5]), t([-1.0, 2.0, -0.1]))
    close(stats["acc_expert"], 0.75)
    close(stats["acc_policy"], 2.0 / 3.0, tol=1e-6)  # stats are float32


# ============================================================================ gaussian_kl_standard


def test_kl_standard_zero_at_standard_normal():
    close(gaussian_kl_standard(t([[0.0, 0.0, 0.0]]), t([[0.0, 0.0, 0.0]])), [0.0])


def test_kl_standard_hand():
    # mu = (1, 2), logvar = (0, log 2):  0.5 * sum(mu^2 + e^logvar - 1 - logvar)
    #   dim 0: 1 + 1 - 1 - 0      = 1
    #   dim 1: 4 + 2 - 1 - log 2  = 5 - log 2
    #   -> 0.5 * (6 - log 2) = 3 - 0.5 log 2 ~ 2.65343
    kl = gaussian_kl_standard(t([[1.0, 2.0], [0.0, 0.0]]), t([[0.0, math.log(2.0)], [0.0, 0.0]]))
    close(kl, [3.0 - 0.5 * math.log(2.0), 0.0])  # per row, summed over the last dim


def test_kl_standard_against_naive_reference():
    rnd = random.Random(7)
    mu = [[rnd.uniform(-2, 2) for _ in range(3)] for _ in range(4)]
    lv = [[rnd.uniform(-2, 1) for _ in range(3)] for _ in range(4)]
    # closed form per dim: log(sigma_p/sigma_q) + (sigma_q^2 + mu^2)/(2 sigma_p^2) - 1/2, sigma_p=1
    ref = [sum(-0.5 * l + (math.exp(l) + m * m) / 2 - 0.5 for m, l in zip(mr, lr))
           for mr, lr in zip(mu, lv)]
    close(gaussian_kl_standard(t(mu), t(lv)), ref, tol=1e-12)


# ============================================================================ VAIL


def test_vail_loss_hand_and_gradient():
    # 0.7 + 0.1 * (0.9 - 0.5) = 0.74 ; 0.7 + 0.1 * (0.2 - 0.5) = 0.67
    close(vail_loss(t(0.7), t(0.9), 0.1, 0.5), 0.74)
    close(vail_loss(t(0.7), t(0.2), 0.1, 0.5), 0.67)
    kl = t(0.9).requires_grad_(True)
    bce = t(0.7).requires_grad_(True)
    vail_loss(bce, kl, 0.1, 0.5).backward()
    close(kl.grad, 0.1)
    close(bce.grad, 1.0)


def test_gradient_penalty_hand_values_and_weight_gradient():
    # a linear logit w . x has gradient w everywhere: penalty = |w|^2 = 3^2 + 4^2 = 25
    w = t([3.0, 4.0]).requires_grad_(True)
    fe, fp = t([[1.0, 2.0], [0.0, 1.0]]), t([[-1.0, 0.0], [5.0, 5.0]])
    mix = t([[0.25], [1.0]])
    pen = gradient_penalty(lambda x: x @ w, fe, fp, mix)
    close(pen, 25.0)
    pen.backward()                      # d|w|^2 / dw = 2 w, through the double backward
    close(w.grad, [6.0, 8.0])
    # logit = sum x^2 has gradient 2x; the points are 0.25 * (1, 2) + 0.75 * (-1, 0) = (-0.5, 0.5)
    # and (0, 1): |2x|^2 = 4 * 0.5 = 2 and 4 * 1 = 4, mean 3
    close(gradient_penalty(lambda x: (x * x).sum(-1), fe, fp, mix), 3.0)
    # the inputs themselves get no gradient (they are data)
    assert not fe.requires_grad and not fp.requires_grad


def test_vail_beta_update_hand_and_clip():
    # 0.1 + 0.01 * (0.9 - 0.5) = 0.104 (KL above I_c -> beta grows)
    assert vail_beta_update(0.1, 0.9, 0.5, 0.01) == pytest.approx(0.104, abs=1e-12)
    # 0.1 + 0.01 * (0.2 - 0.5) = 0.097 (KL below I_c -> beta shrinks)
    assert vail_beta_update(0.1, 0.2, 0.5, 0.01) == pytest.approx(0.097, abs=1e-12)
    # 0.001 + 0.01 * (0 - 0.5) = -0.004 -> clipped at 0
    assert vail_beta_update(0.001, 0.0, 0.5, 0.01) == 0.0
    assert vail_beta_update(0.0, 0.0, 0.5, 1.0) == 0.0
    assert vail_beta_update(0.0, 1.5, 0.5, 0.1) == pytest.approx(0.1, abs=1e-12)
    assert isinstance(vail_beta_update(0.1, 0.9, 0.5, 0.01), float)


# ============================================================================ cvae_loss


def test_cvae_loss_hand():
    # logp = ((-1,-2,-3), (-4,-5,-6)) -> mean -3.5 -> nll = 3.5
    # KL rows: (mu (1,2), logvar (0, log 2)) -> 3 - 0.5 log 2 ; (0, 0) -> 0
    #   mean over windows = (3 - 0.5 log 2)/2 = 1.5 - 0.25 log 2
    # total = 3.5 + 0.1 * (1.5 - 0.25 log 2)
    logp = t([[-1.0, -2.0, -3.0], [-4.0, -5.0, -6.0]])
    mu = t([[1.0, 2.0], [0.0, 0.0]])
    lv = t([[0.0, math.log(2.0)], [0.0, 0.0]])
    kl = 1.5 - 0.25 * math.log(2.0)
    loss, stats = cvae_loss(logp, mu, lv, 0.1)
    close(stats["nll"], 3.5)
    close(stats["kl"], kl)
    close(loss, 3.5 + 0.1 * kl)
    assert not stats["nll"].requires_grad and not stats["kl"].requires_grad
    # the KL weight only scales the KL term
    loss0, _ = cvae_loss(logp, mu, lv, 0.0)
    close(loss0, 3.5)
    loss2, _ = cvae_loss(logp, mu, lv, 2.0)
    close(loss2, 3.5 + 2.0 * kl)


def test_cvae_loss_gradient_of_logp_is_minus_mean_weight():
    logp = t([[-1.0, -2.0], [-3.0, -4.0]]).requires_grad_(True)
    mu = t([[0.5]]).expand(2, 1).clone().requires_grad_(True)
    lv = t([[0.0], [0.0]])
    loss, _ = cvae_loss(logp, mu, lv, 0.1)
    loss.backward()
    close(logp.grad, torch.full((2, 2), -0.25, dtype=D))       # d(-mean)/d x = -1/4
    # d(0.1 * mean_rows 0.5 mu^2)/d mu = 0.1 * mu / 2 = 0.025
    close(mu.grad, [[0.025], [0.025]])


# ============================================================================ contrastive_loss


def test_contrastive_hand_pairs():
    # (0.18, 0.24) is 0.3 away from the origin (3-4-5 triangle)
    mu1 = t([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    mu2 = t([[0.18, 0.24], [0.18, 0.24], [0.36, 0.48]])  # distances 0.3, 0.3, 0.6
    # same pair at 0.3                  -> d^2 = 0.09
    close(contrastive_loss(mu1[:1], mu2[:1], torch.tensor([False]), 0.5), 0.09)
    # different pair at 0.3, margin 0.5 -> (0.5 - 0.3)^2 = 0.04
    close(contrastive_loss(mu1[1:2], mu2[1:2], torch.tensor([True]), 0.5), 0.04)
    # different pair at 0.6 > margin    -> 0
    close(contrastive_loss(mu1[2:], mu2[2:], torch.tensor([True]), 0.5), 0.0)
    # mean over pairs: (0.09 + 0.04 + 0) / 3
    y = torch.tensor([False, True, True])
    close(contrastive_loss(mu1, mu2, y, 0.5), 0.13 / 3.0)
    # the label as float gives the same
    close(contrastive_loss(mu1, mu2, y.float(), 0.5), 0.13 / 3.0)


def test_contrastive_same_pair_far_away_is_not_capped():
    # a same pair 0.6 apart: 0.36 (no margin for same pairs)
    close(contrastive_loss(t([[0.0, 0.0]]), t([[0.36, 0.48]]), torch.tensor([0]), 0.5), 0.36)


def test_contrastive_identical_different_pair_is_margin_squared():
    # d = 0 -> (0.5 - 0)^2 = 0.25 (up to the 1e-12 inside the sqrt: d = 1e-6)
    close(contrastive_loss(t([[1.0, -2.0]]), t([[1.0, -2.0]]), torch.tensor([1]), 0.5), 0.25, tol=1e-5)


def test_contrastive_against_naive_reference():
    rnd = random.Random(3)
    n, k, c = 6, 3, 0.8
    a = [[rnd.uniform(-1, 1) for _ in range(k)] for _ in range(n)]
    b = [[rnd.uniform(-1, 1) for _ in range(k)] for _ in range(n)]
    y = [i % 2 for i in range(n)]
    total = 0.0
    for i in range(n):
        d = math.sqrt(sum((p - q) ** 2 for p, q in zip(a[i], b[i])))
        total += d * d if y[i] == 0 else max(0.0, c - d) ** 2
    close(contrastive_loss(t(a), t(b), torch.tensor(y), c), total / n, tol=1e-9)


@pytest.mark.parametrize("different", [False, True])
def test_contrastive_gradient_finite_when_mu1_equals_mu2(different):
    mu1 = t([[0.3, -0.7], [1.0, 2.0]]).requires_grad_(True)
    mu2 = mu1.detach().clone().requires_grad_(True)
    loss = contrastive_loss(mu1, mu2, torch.tensor([different, different]), 0.5)
    loss.backward()
    assert torch.isfinite(loss)
    assert torch.isfinite(mu1.grad).all() and torch.isfinite(mu2.grad).all()


def test_contrastive_gradient_direction():
    # same pair: pulls together -> grad on mu1 points from mu2 to mu1: d/dmu1 (mu1-mu2)^2 = 2(mu1-mu2)
    mu1 = t([[0.3, 0.0]]).requires_grad_(True)
    contrastive_loss(mu1, t([[0.0, 0.0]]), torch.tensor([0]), 0.5).backward()
    close(mu1.grad, [[0.6, 0.0]])
    # different pair at 0.3 < margin 0.5: pushes apart -> d/dmu1 (c - d)^2 = -2 (c - d) (mu1-mu2)/d
    #   = -2 * 0.2 * (1, 0) = (-0.4, 0)
    mu1 = t([[0.3, 0.0]]).requires_grad_(True)
    contrastive_loss(mu1, t([[0.0, 0.0]]), torch.tensor([1]), 0.5).backward()
    close(mu1.grad, [[-0.4, 0.0]], tol=1e-8)


def test_gaussian_log_prob_and_entropy_match_torch_distributions():
    from learner.algo.losses import gaussian_entropy, gaussian_log_prob
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(5, 3, generator=g)
    log_std = torch.randn(3, generator=g) * 0.5
    u = torch.randn(5, 3, generator=g)
    ref = torch.distributions.Normal(mean, log_std.exp()).log_prob(u).sum(-1)
    torch.testing.assert_close(gaussian_log_prob(u, mean, log_std), ref)
    ref_h = torch.distributions.Normal(mean, log_std.exp()).entropy().sum(-1)
    torch.testing.assert_close(gaussian_entropy(log_std).expand(5), ref_h)
    # hand value: standard normal at 0 in one dim = -0.5 * log(2 pi)
    v = gaussian_log_prob(torch.zeros(1, 1), torch.zeros(1, 1), torch.zeros(1))
    assert abs(float(v) + 0.5 * math.log(2 * math.pi)) < 1e-6


def _naive_mmd2(x, y, scales):
    d = len(x[0])

    def k(a, b):
        sq = sum((ai - bi) ** 2 for ai, bi in zip(a, b))
        return sum(2 * d * s / (2 * d * s + sq) for s in scales)
    n, m = len(x), len(y)
    kxx = sum(k(x[i], x[j]) for i in range(n) for j in range(n) if i != j) / (n * (n - 1))
    kyy = sum(k(y[i], y[j]) for i in range(m) for j in range(m) if i != j) / (m * (m - 1))
    kxy = sum(k(a, b) for a in x for b in y) / (n * m)
    return kxx + kyy - 2 * kxy


def test_mmd2_hand_two_points_each():
    # x = {0, 1}, y = {0, 3} on a line, one scale C = 2 * 1 * 1 = 2: k = 2 / (2 + d^2)
    from common.gaussian import mmd2
    kxx, kyy = 2 / 3, 2 / 11
    kxy = (1 + 2 / 11 + 2 / 3 + 2 / 6) / 4
    want = kxx + kyy - 2 * kxy
    got = mmd2(np.array([[0.0], [1.0]]), np.array([[0.0], [3.0]]), scales=(1.0,))
    assert got == pytest.approx(want, abs=1e-12)


def test_mmd2_against_naive_reference_numpy_and_torch():
    from common.gaussian import MMD_SCALES, mmd2
    rng = np.random.default_rng(3)
    for n, m, d in ((5, 7, 2), (9, 4, 3)):
        x, y = rng.normal(size=(n, d)), rng.normal(1.0, 2.0, size=(m, d))
        want = _naive_mmd2(x.tolist(), y.tolist(), MMD_SCALES)
        assert mmd2(x, y) == pytest.approx(want, abs=1e-10)
        assert float(mmd2(torch.from_numpy(x), torch.from_numpy(y))) == pytest.approx(want, abs=1e-10)
    with pytest.raises(ValueError, match="at least 2"):
        mmd2(np.zeros((1, 2)), np.zeros((5, 2)))


def test_mmd2_near_zero_for_one_distribution_and_grows_with_shift():
    from common.gaussian import mmd2
    rng = np.random.default_rng(0)
    y = rng.standard_normal((400, 2))
    same = mmd2(rng.standard_normal((400, 2)), y)
    assert abs(same) < 0.01
    shifted = [mmd2(rng.standard_normal((400, 2)) + s, y) for s in (0.5, 1.0, 2.0)]
    assert same < shifted[0] < shifted[1] < shifted[2]
    # tight clusters far from the prior's spread (the failure this term addresses) are far off
    assert mmd2(rng.normal(0.0, 0.01, size=(400, 2)), y) > 0.2
    # its gradient moves samples toward the prior: a step along -grad lowers it
    x = torch.tensor(rng.normal(0.0, 0.1, size=(256, 2)), requires_grad=True)
    yt = torch.from_numpy(y)
    loss = mmd2(x, yt)
    loss.backward()
    with torch.no_grad():
        assert float(mmd2(x - 0.5 * x.grad / x.grad.norm() * 16, yt)) < float(loss)


def test_gae_bootstraps_time_limit_ends_with_the_final_value():
    from learner.algo import losses
    """A truncated end adds gamma * V(final observation) to that step's TD error and still stops
    the advantage there: against a hand computation."""
    g, lam = 0.9, 0.5
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.5], [0.25], [1.0]])
    dones = torch.tensor([[False], [True], [False]])
    last = torch.tensor([2.0])
    cut = torch.tensor([[0.0], [4.0], [0.0]])       # step 1 ended by a time limit, V(final) = 4
    adv, ret = losses.gae(r, v, dones, last, g, lam, cut)
    d2 = 3.0 + g * 2.0 - 1.0
    d1 = 2.0 + g * 4.0 - 0.25                         # bootstrapped, and no running term through it
    d0 = 1.0 + g * 0.25 - 0.5
    want = torch.tensor([[d0 + g * lam * d1], [d1], [d2]])
    torch.testing.assert_close(adv, want, rtol=0, atol=1e-6)
    torch.testing.assert_close(ret, want + v, rtol=0, atol=1e-6)
    # without the final values the same end is terminal, as on the kinematic tasks
    adv0, _ = losses.gae(r, v, dones, last, g, lam)
    assert float(adv0[1, 0]) == pytest.approx(2.0 - 0.25)
