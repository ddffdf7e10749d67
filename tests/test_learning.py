"""Short learning tests: they fail if the learner stops learning."""
import numpy as np
import torch

from common.config import TrainConfig
from learner.data.task import generate_experts
from learner.data.tasks.circle import spec as circle_spec
from learner.eval import scores
from common.expert_arrays import build_expert_arrays
from tests.learner_helper import Learner


def _silhouette(learner, arrays, modes_of_traj, rng):
    idx = rng.integers(0, arrays.num_windows, size=600)
    with torch.no_grad():
        mu, _ = learner.nets.encoder(torch.from_numpy(arrays.window_features(idx)))
    return scores.silhouette(mu.numpy(), modes_of_traj[arrays.window_trajectory(idx)])


def test_encoder_separates_circle_modes_with_cvae_and_contrastive_steps():
    es = generate_experts("circle", per_mode=48, seed=3)
    # the paper's terms alone (the MMD term spreads the clusters over N(0, I): its own test below)
    cfg = TrainConfig(demos_per_mode=48, lr=1e-3, seed=0, mmd_coef=0.0)
    arrays = build_expert_arrays(es, window=cfg.window, history=5)
    learner = Learner(cfg, circle_spec(), arrays)
    rng = np.random.default_rng(0)
    before = _silhouette(learner, arrays, es.modes, rng)
    nll_first = None
    for step in range(300):
        st = learner.representation_step()
        nll_first = st["loss/cvae_nll"] if nll_first is None else nll_first
    after = _silhouette(learner, arrays, es.modes, rng)
    assert after >= 0.5, (before, after)
    assert after > before + 0.1
    assert st["loss/cvae_nll"] < nll_first - 1.0   # the policy decoder learned the expert actions


def test_update_moves_discriminator_towards_expert_vs_policy():
    """A few full updates on fixed rollouts: the discriminator's BCE drops."""
    from actors.worker import RolloutWorker
    es = generate_experts("circle", per_mode=16, seed=4)
    cfg = TrainConfig(demos_per_mode=16, actors=2, envs_per_actor=2, horizon=32, minibatch=32,
                      disc_lr=1e-3, disc_minibatch=32, seed=1)
    arrays = build_expert_arrays(es, window=cfg.window, history=5)
    learner = Learner(cfg, circle_spec(), arrays)
    w = RolloutWorker(spec=circle_spec(), expert=arrays, num_envs=4, latent_dim=2, actor_index=0, seed=1)
    w.set_weights(learner.actor_weights(), learner.version)
    rollouts = w.rollout_split(32, 2)
    first = learner.update(rollouts)
    for _ in range(15):
        last = learner.update(rollouts)
    assert last["disc/loss"] < first["disc/loss"] - 0.05
    assert learner.version == 16
    for k in ("loss/ppo", "loss/value", "loss/cvae_nll", "loss/contrastive", "disc/acc_expert", "reward/mean"):
        assert np.isfinite(last[k]), k


def test_gradient_penalty_smooths_the_discriminator_and_is_off_by_default():
    """With disc_grad_penalty the discriminator's logit changes more slowly with its input after
    the same updates on the same rollouts; at 0 no extra random number is drawn (the penalty's
    mixing weights are drawn only when it is on)."""
    from actors.worker import RolloutWorker
    es = generate_experts("circle", per_mode=16, seed=4)
    arrays = build_expert_arrays(es, window=TrainConfig().window, history=5)

    def trained(coef):
        cfg = TrainConfig(demos_per_mode=16, actors=2, envs_per_actor=2, horizon=32, minibatch=32,
                          disc_lr=3e-3, disc_minibatch=32, seed=1, disc_grad_penalty=coef)
        learner = Learner(cfg, circle_spec(), arrays)
        w = RolloutWorker(spec=circle_spec(), expert=arrays, num_envs=4, latent_dim=2, actor_index=0, seed=1)
        w.set_weights(learner.actor_weights(), learner.version)
        rollouts = w.rollout_split(32, 2)
        for _ in range(12):
            st = learner.update(rollouts)
        return learner, st

    def input_gradient(learner):
        disc = learner.nets.disc
        es_, ea, _ = learner.sampler.expert_steps(256)
        x = disc._features(torch.from_numpy(es_), torch.from_numpy(ea), torch.zeros(256, 2)).requires_grad_(True)
        g, = torch.autograd.grad(disc.logits_from_features(x, sample=False)[0].sum(), x)
        return float(g.pow(2).sum(-1).mean())

    plain, st0 = trained(0.0)
    smooth, st1 = trained(10.0)
    assert "disc/grad_penalty" not in st0 and np.isfinite(st1["disc/grad_penalty"])
    assert input_gradient(smooth) < 0.5 * input_gradient(plain)
    # off: the generator's state after the updates is as if the option did not exist
    again, _ = trained(0.0)
    assert torch.equal(plain.gen.get_state(), again.gen.get_state())


def _posterior_mmd(learner, arrays, rng):
    from common.gaussian import mmd2
    idx = rng.integers(0, arrays.num_windows, size=400)
    with torch.no_grad():
        mu, _ = learner.nets.encoder(torch.from_numpy(arrays.window_features(idx)))
    return float(mmd2(mu.numpy().astype(np.float64), rng.standard_normal((400, mu.shape[1]))))


def test_mmd_term_moves_the_aggregate_posterior_toward_the_prior():
    """Representation steps with the MMD term bring the encoder means, all together, close to
    N(0, I); the same steps without it leave them far (tight clusters in a corner)."""
    es = generate_experts("circle", per_mode=48, seed=3)
    arrays = build_expert_arrays(es, window=4, history=5)
    out = {}
    for coef in (0.0, 1.0):
        cfg = TrainConfig(demos_per_mode=48, lr=1e-3, seed=0, mmd_coef=coef)
        learner = Learner(cfg, circle_spec(), arrays)
        rng = np.random.default_rng(0)
        before = _posterior_mmd(learner, arrays, rng)
        for _ in range(300):
            st = learner.representation_step()
        out[coef] = (before, _posterior_mmd(learner, arrays, rng), _silhouette(learner, arrays, es.modes, rng))
        assert ("loss/mmd" in st) == (coef > 0)
    (b0, a0, _), (b1, a1, sil1) = out[0.0], out[1.0]
    # measured: MMD^2 1.47 at the start, 0.63 after 300 steps without the term, 0.12 with it
    assert a1 < 0.25 * b1, out                 # moved toward the prior
    assert a1 < 0.4 * a0, out                  # and far more than without the term
    assert sil1 > 0.3, out                     # the modes stay apart


def _restoring_angles(learner, arrays, es, offset: float) -> float:
    """Mean angle (radians, + = toward the centre) of the policy mean's step relative to the
    tangent, on the large circle (mode 1) at radius r + offset, history along that offset circle,
    with the code of each mode-1 demonstration's first window (12 points x 32 codes)."""
    from learner.data.tasks.circle import PATHS
    (cx, cy), r, sgn = PATHS[1]
    traj = np.flatnonzero(es.modes == 1)
    with torch.no_grad():
        mu, _ = learner.nets.encoder(torch.from_numpy(arrays.window_features(arrays.window_offsets[traj])))
        R = r + offset
        th = np.linspace(0, 2 * np.pi, 12, endpoint=False)[:, None] + sgn * 0.02 / R * np.arange(-4, 1)
        pts = np.stack([cx + R * np.cos(th), cy + R * np.sin(th)], -1)            # (12, 5, 2)
        obs = torch.as_tensor(np.repeat(pts.reshape(12, 1, -1), len(mu), 1).reshape(-1, 10), dtype=torch.float32)
        a = learner.nets.policy.mean_action(obs, mu.repeat(12, 1)).numpy().reshape(12, len(mu), 2)
    last = th[:, -1]
    tang = sgn * np.stack([-np.sin(last), np.cos(last)], -1)[:, None]
    inward = -np.stack([np.cos(last), np.sin(last)], -1)[:, None]
    return float(np.arctan2((a * inward).sum(-1), (a * tang).sum(-1)).mean())


def test_corrective_term_teaches_the_policy_to_steer_back_to_the_path():
    """The demonstrations never leave their circle, so the cVAE term alone leaves the policy
    without a way back: off the large circle by +-0.02 it steers about as it does on it (or even
    away). With the corrective term it turns toward the circle from outside and away from the
    centre from inside (a restoring gain), as the expert does."""
    es = generate_experts("circle", per_mode=32, seed=3)
    arrays = build_expert_arrays(es, window=4, history=5)
    gain = {}
    for coef in (0.0, 1.0):
        cfg = TrainConfig(demos_per_mode=32, lr=1e-3, seed=0, corrective_coef=coef, corrective_scale=2.0)
        learner = Learner(cfg, circle_spec(), arrays)
        for _ in range(800):
            st = learner.representation_step()
        assert ("loss/corrective_nll" in st) == (coef > 0)
        # inward angle from outside minus inward angle from inside, per unit of offset
        gain[coef] = (_restoring_angles(learner, arrays, es, 0.02) - _restoring_angles(learner, arrays, es, -0.02)) / 0.04
    # measured: -1.2 rad per unit of offset without the term, 5.5 with it after these 800 steps
    # (the expert's: ~50; a full circle run with the defaults ends near 27 on every circle)
    assert gain[1.0] > 3.0, gain
    assert gain[1.0] > gain[0.0] + 4.0, gain
