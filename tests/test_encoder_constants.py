"""encoder_constants: observation columns constant within every demonstration (episode context,
such as maze3's goal drawn at reset) are kept out of the encoder's windows under 'hide'."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.config import ConfigError, TrainConfig
from common.expert_arrays import ExpertArrays, episode_constant_columns
from common.models import model_spec
from common.numpy_policy import NumpyActorModel
from learner.algo.networks import Dims, Nets


def _arrays(states: np.ndarray, lengths: list[int], window: int = 2) -> ExpertArrays:
    lengths_a = np.asarray(lengths, dtype=np.int64)
    return ExpertArrays(states=states.astype(np.float32), actions=np.zeros((len(states), 1), np.float32),
                        step_offsets=np.concatenate([[0], np.cumsum(lengths_a)]).astype(np.int64),
                        window_offsets=np.concatenate([[0], np.cumsum(lengths_a - window + 1)]).astype(np.int64),
                        window=window)


def test_episode_constants_are_constant_inside_each_demo_and_differ_between():
    # two demonstrations of 3 steps; columns: moves / per-episode goal / the same everywhere /
    # constant in demo 0 only / per-episode but equal in both demos
    s = np.array([[0.0, 5.0, 1.0, 2.0, 7.0],
                  [1.0, 5.0, 1.0, 2.0, 7.0],
                  [2.0, 5.0, 1.0, 2.0, 7.0],
                  [0.0, -3.0, 1.0, 2.0, 7.0],
                  [1.0, -3.0, 1.0, 2.5, 7.0],
                  [2.0, -3.0, 1.0, 2.0, 7.0]])
    assert episode_constant_columns(_arrays(s, [3, 3])) == (1,)
    assert episode_constant_columns(_arrays(s[:3], [3])) == ()          # one demonstration: nothing differs


def _nets(hidden=(), seed=0) -> Nets:
    torch.manual_seed(seed)
    dims = Dims(obs_dim=3, act_dim=1, latent_dim=2, window=2, hidden=8)
    return Nets(dims, obs_mean=np.array([0.5, 1.0, -1.0]), obs_std=np.array([2.0, 0.5, 1.5]),
                act_mean=np.array([0.1]), act_std=np.array([0.7]), log_std_init=-0.5, log_std_min=-5.0,
                disc_kind="vail", vail_dim=4, model=model_spec("ours"), encoder_hidden_columns=hidden)


def test_a_hidden_column_does_not_move_the_code_and_the_actors_agree():
    nets = _nets(hidden=(1,))
    w = torch.randn(5, 2, 4)
    mu, lv = nets.encoder(w.flatten(1))
    moved = w.clone()
    moved[:, :, 1] += torch.randn(5, 2) * 3.0            # the hidden column: nothing changes
    mu2, lv2 = nets.encoder(moved.flatten(1))
    assert torch.equal(mu, mu2) and torch.equal(lv, lv2)
    seen = w.clone()
    seen[:, :, 0] += 1.0                                 # a seen column: the code moves
    assert not torch.allclose(nets.encoder(seen.flatten(1))[0], mu)
    # the rollout actors' numpy encoder hides the same column
    weights = nets.actor_weights()
    np_model = NumpyActorModel(weights, obs_dim=3, act_dim=1, latent_dim=2, window=2)
    np_mu, np_lv = np_model.encode(moved.flatten(1).numpy())
    np.testing.assert_allclose(np_mu, mu.detach().numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np_lv, lv.detach().numpy(), rtol=1e-5, atol=1e-6)


def test_no_hidden_column_leaves_the_encoder_as_it_was():
    plain, masked_none = _nets(), _nets(hidden=())
    w = torch.randn(4, 8)
    assert not plain.encoder.hides
    assert torch.equal(plain.encoder(w)[0], masked_none.encoder(w)[0])


def test_a_checkpoint_from_before_the_mask_loads_as_seeing_every_column():
    old = _nets(seed=1)
    state = {k: v for k, v in old.state_dict().items() if not k.endswith("obs_mask")}
    assert "encoder.obs_mask" not in state
    new = _nets(hidden=(1,), seed=2)
    assert new.encoder.hides
    new.load_state_dict(state)                           # strict: the missing mask is no error
    assert not new.encoder.hides
    w = torch.randn(3, 8)
    assert torch.equal(new.encoder(w)[0], old.encoder(w)[0])
    # a checkpoint that has the mask keeps it
    hid = _nets(hidden=(1,), seed=3)
    again = _nets(seed=4)
    again.load_state_dict(hid.state_dict())
    assert again.encoder.hides and again.encoder.obs_mask.tolist() == [1.0, 0.0, 1.0]


def test_the_setting_and_its_task_defaults():
    assert TrainConfig.from_mapping({"env": "circle"}).encoder_constants == "keep"
    assert TrainConfig.from_mapping({"env": "maze3"}).encoder_constants == "hide"
    assert TrainConfig.from_mapping({"env": "gym:Pendulum-v1"}).encoder_constants == "hide"
    with pytest.raises(ConfigError, match="encoder_constants"):
        TrainConfig.from_mapping({"env": "maze3", "encoder_constants": "drop"})


def test_maze3_hides_the_goal_drawn_at_reset_and_nothing_else():
    pytest.importorskip("gymnasium_robotics")
    from common.expert_arrays import build_expert_arrays
    from learner.algo.state import build_nets
    from learner.data.task import load_task
    cfg = TrainConfig.from_mapping({"env": "maze3", "demos_per_mode": 2, "eval_trajectories": 3})
    task = load_task(cfg, None, log=lambda m: None)
    expert = build_expert_arrays(task.train, window=cfg.window, history=task.spec.history)
    # the flattened Dict: achieved_goal (0, 1), desired_goal (2, 3), observation (4-7)
    assert episode_constant_columns(expert) == (2, 3)
    assert build_nets(cfg, task.spec, expert).encoder.obs_mask.tolist() == [1, 1, 0, 0, 1, 1, 1, 1]
    kept = build_nets(cfg.replace(encoder_constants="keep"), task.spec, expert).encoder
    assert not kept.hides and kept.obs_mask.tolist() == [1.0] * 8


def test_encoder_hide_names_columns_beside_the_constants():
    from learner.algo.state import encoder_hidden_columns
    s = np.array([[0.0, 5.0, 1.0], [1.0, 5.0, 2.0], [2.0, -3.0, 4.0], [3.0, -3.0, 8.0]])
    expert = _arrays(s, [2, 2])                          # column 1 is each demonstration's constant
    cfg = TrainConfig.from_mapping({"env": "maze3"})     # encoder_constants = 'hide'
    assert encoder_hidden_columns(cfg, expert) == (1,)
    assert encoder_hidden_columns(cfg.replace(encoder_hide="2, 0"), expert) == (0, 1, 2)
    assert encoder_hidden_columns(cfg.replace(encoder_hide="1"), expert) == (1,)
    assert encoder_hidden_columns(cfg.replace(encoder_constants="keep", encoder_hide="2"), expert) == (2,)
    with pytest.raises(ConfigError, match="column 3 does not exist: the observation has 3 columns"):
        encoder_hidden_columns(cfg.replace(encoder_hide="0,3"), expert)
    for bad, why in (("x", "is not an observation column index"), ("1,1", "names a column twice"),
                     ("-1", "is not an observation column index"), ("0,,1", "is not an observation column")):
        with pytest.raises(ConfigError, match=why):
            TrainConfig.from_mapping({"env": "maze3", "encoder_hide": bad})
