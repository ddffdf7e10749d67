"""Tests for common.demos: expert sets, generation and the .npz file format."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from common.demos import DemoFileError, ExpertSet, load_demos, save_demos
from common.envs import KinematicVecEnv
from learner.data.task import generate_experts, scripted_task, spec_by_name
from learner.data.tasks.traffic import MODE_NAMES as TRAFFIC_MODE_NAMES


@pytest.fixture(scope="module")
def circle_small() -> ExpertSet:
    return generate_experts("circle", per_mode=8, seed=3)


@pytest.fixture(scope="module")
def traffic_small() -> ExpertSet:
    return generate_experts("traffic", per_mode=8, seed=1)


def tiny_set(**changes) -> ExpertSet:
    kwargs = dict(
        positions=(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]]), np.array([[5.0, 5.0], [4.0, 6.0]])),
        actions=None,
        modes=np.array([0, 1]),
        mode_names=("a", "b"),
        env="custom",
        source="tiny",
    )
    kwargs.update(changes)
    return ExpertSet(**kwargs)


# ---------------------------------------------------------------------------------------------
# ExpertSet
# ---------------------------------------------------------------------------------------------


def test_expert_set_basics_and_displacements():
    es = tiny_set()
    assert es.num_trajectories == 2 and es.dim == 2 and len(es) == 2
    np.testing.assert_array_equal(es.lengths, [3, 2])
    acts = es.action_arrays()
    np.testing.assert_array_equal(acts[0], [[1.0, 0.0], [0.0, 2.0]])
    np.testing.assert_array_equal(acts[1], [[-1.0, 1.0]])
    assert es.positions[0].dtype == np.float64
    with pytest.raises(ValueError):
        es.positions[0][0, 0] = 9.0  # read-only


def test_states_layout_hand_built():
    es = tiny_set()
    s = es.states(0, history=3)
    expected = np.array([[0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 1, 0]], dtype=np.float32)
    np.testing.assert_array_equal(s, expected)
    assert s.dtype == np.float32
    assert es.states(1).shape == (1, 10)


@pytest.mark.parametrize(
    "changes",
    [
        {"positions": ()},
        {"positions": (np.zeros((1, 2)),)},
        {"positions": (np.zeros((3, 2)), np.zeros((3, 3)))},
        {"positions": (np.array([[0.0, np.nan], [0.0, 0.0]]),)},
        {"actions": (np.zeros((2, 2)),)},
        {"actions": (np.zeros((2, 2)), np.zeros((2, 2)))},
        {"modes": np.array([0])},
        {"modes": np.array([0, 2])},
        {"env": ""},
        {"env": 7},
    ],
)
def test_expert_set_validation(changes):
    with pytest.raises(ValueError):
        tiny_set(**changes)


def test_subset(circle_small):
    sub = circle_small.subset([5, 0, 20])
    assert sub.num_trajectories == 3
    np.testing.assert_array_equal(sub.positions[0], circle_small.positions[5])
    np.testing.assert_array_equal(sub.actions[2], circle_small.actions[20])
    np.testing.assert_array_equal(sub.modes, [0, 0, 2])
    assert sub.mode_names == circle_small.mode_names
    mask = circle_small.modes == 1
    assert np.all(circle_small.subset(mask).modes == 1)
    with pytest.raises(ValueError):
        circle_small.subset([])


def test_digest_stable_and_sensitive():
    es = tiny_set()
    again = tiny_set(source="elsewhere")
    assert es.digest() == again.digest()  # source does not count
    assert len(es.digest()) == 64 and int(es.digest(), 16) >= 0
    moved = tiny_set(positions=(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.000001]]), np.array([[5.0, 5.0], [4.0, 6.0]])))
    assert moved.digest() != es.digest()
    assert tiny_set(modes=np.array([1, 0])).digest() != es.digest()
    assert tiny_set(modes=None, mode_names=None).digest() != es.digest()
    acts = tuple(np.diff(p, axis=0) for p in es.positions)
    assert tiny_set(actions=acts).digest() != es.digest()
    # same points cut into different trajectories
    cut = tiny_set(positions=(np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[1.0, 2.0], [5.0, 5.0], [4.0, 6.0]])))
    assert cut.digest() != es.digest()


# ---------------------------------------------------------------------------------------------
# generation
# ---------------------------------------------------------------------------------------------


def test_generate_circle(circle_small):
    es = circle_small
    assert es.env == "circle" and es.num_trajectories == 24
    np.testing.assert_array_equal(es.modes, np.repeat([0, 1, 2], 8))
    np.testing.assert_array_equal(es.lengths, 257)
    assert es.source.startswith("generated:circle:seed=3")
    for p, a in zip(es.positions, es.actions):
        assert a.shape == (256, 2)
        np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0)
        assert np.all(np.abs(p) < 1.0)
        # p_{t+1} - p_t = 0.02 a_t + small noise
        assert np.max(np.abs(np.diff(p, axis=0) - 0.02 * a)) < 0.004


def test_generate_traffic(traffic_small):
    es = traffic_small
    assert es.mode_names == TRAFFIC_MODE_NAMES
    assert np.all(es.lengths <= 81)
    for p, m in zip(es.positions, es.modes):
        end = p[-1]
        assert end[0] >= 1.0 or abs(end[1]) >= 0.5  # stopped by a bound, not the horizon
        if m == 0:
            assert end[0] >= 1.0 and abs(end[1]) < 0.1
        elif m == 1:
            assert end[1] >= 0.3
        else:
            assert end[1] <= -0.3


def test_generate_deterministic_and_seed_dependent():
    a = generate_experts("traffic", per_mode=4, seed=7)
    b = generate_experts("traffic", per_mode=4, seed=7)
    c = generate_experts("traffic", per_mode=4, seed=8)
    assert a.digest() == b.digest()
    for pa, pb in zip(a.positions, b.positions):
        np.testing.assert_array_equal(pa, pb)
    assert a.digest() != c.digest()
    assert not np.allclose(a.positions[0][0], c.positions[0][0])
    with pytest.raises(ValueError):
        generate_experts("custom")
    with pytest.raises(ValueError):
        generate_experts("circle", per_mode=0)


def test_states_match_env_observations():
    """Replaying a demo's own steps in a noise-free env gives exactly ExpertSet.states."""
    es = generate_experts("traffic", per_mode=2, seed=0)
    spec = spec_by_name("traffic")
    import dataclasses

    replay = dataclasses.replace(spec, action_rule="displacement", max_action=10.0, step_noise=0.0, start_noise=0.0)
    for i in (0, 3, 5):
        p = es.positions[i]
        env = KinematicVecEnv(replay, 1, np.random.default_rng(0))
        obs = [env.reset(starts=p[:1])[0]]
        for t in range(len(p) - 2):
            o, _ = env.step(p[t + 1 : t + 2] - p[t : t + 1])
            obs.append(o[0])
        states = es.states(i, history=spec.history)
        assert states.shape == (len(p) - 1, spec.obs_dim)
        np.testing.assert_allclose(np.array(obs), states, atol=1e-6)
        # states carry the exact recorded positions: newest point of s_t is p_t
        np.testing.assert_array_equal(states[:, -2:], p[:-1].astype(np.float32))


def test_states_match_env_during_generation():
    """States of a generated trajectory equal the observations of the env that generated it."""
    spec = spec_by_name("circle")
    es = generate_experts("circle", per_mode=3, seed=11)
    # re-run mode 0 with the same seeding as generate_experts and compare the observations
    from learner.data.tasks.scripted import Expert

    seeds = np.random.SeedSequence(11).spawn(3)
    env = KinematicVecEnv(spec, 3, np.random.default_rng(seeds[0]))
    expert = Expert(scripted_task("circle"), 0, 3)
    obs = [env.observation()]
    for _ in range(spec.max_steps - 1):
        o, _ = env.step(expert(env.position))
        obs.append(o)
    obs = np.stack(obs, axis=1)  # (3, 256, 10)
    for k in range(3):
        np.testing.assert_array_equal(es.states(k), obs[k])


# ---------------------------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------------------------


def test_save_load_round_trip(tmp_path, traffic_small):
    path = tmp_path / "demos.npz"
    save_demos(traffic_small, path)
    assert sorted(os.listdir(tmp_path)) == ["demos.npz"]  # no temp files left behind
    back = load_demos(path, min_length=5)
    assert back.digest() == traffic_small.digest()
    assert back.env == "traffic" and back.mode_names == TRAFFIC_MODE_NAMES
    assert back.source == str(path)
    np.testing.assert_array_equal(back.modes, traffic_small.modes)
    for x, y in zip(back.positions, traffic_small.positions):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(back.actions, traffic_small.actions):
        np.testing.assert_array_equal(x, y)
    # overwriting in place works
    save_demos(traffic_small.subset([0, 1]), path)
    assert load_demos(str(path), min_length=2).num_trajectories == 2


def test_load_minimal_file_with_offsets(tmp_path):
    path = tmp_path / "mine.npz"
    pos = np.arange(14, dtype=np.int32).reshape(7, 2)
    np.savez(path, positions=pos, offsets=np.array([0, 3, 7]), extra=np.ones(3))
    es = load_demos(path, min_length=3)
    assert es.env == "custom" and es.actions is None and es.modes is None and es.mode_names is None
    np.testing.assert_array_equal(es.lengths, [3, 4])
    np.testing.assert_array_equal(es.positions[1], pos[3:].astype(float))
    np.testing.assert_array_equal(es.action_arrays()[0], [[2, 2], [2, 2]])


def _write(path: Path, **arrays) -> Path:
    np.savez(path, **arrays)
    return path


GOOD_POS = np.arange(20, dtype=np.float64).reshape(10, 2) / 10.0
GOOD_LEN = np.array([4, 6])


@pytest.mark.parametrize(
    "arrays, key, extra",
    [
        (dict(lengths=GOOD_LEN), "positions", "missing"),
        (dict(positions=GOOD_POS), "lengths", "offsets"),
        (dict(positions=GOOD_POS.ravel(), lengths=GOOD_LEN), "positions", "2-D"),
        (dict(positions=GOOD_POS > 0.5, lengths=GOOD_LEN), "positions", "bool"),
        (dict(positions=np.array([["a", "b"]] * 10), lengths=GOOD_LEN), "positions", "dtype"),
        (dict(positions=GOOD_POS, lengths=np.array([4, 5])), "lengths", "sum to 9"),
        (dict(positions=GOOD_POS, lengths=np.array([4.0, 6.0])), "lengths", "integer"),
        (dict(positions=GOOD_POS, offsets=np.array([0, 6, 4, 10])), "offsets", "monotone"),
        (dict(positions=GOOD_POS, offsets=np.array([0, 4, 9])), "offsets", "end at 10"),
        (dict(positions=GOOD_POS, offsets=np.array([1, 4, 10])), "offsets", "start at 0"),
        (dict(positions=GOOD_POS, lengths=GOOD_LEN, offsets=np.array([0, 5, 10])), "offsets", "lengths"),
        (dict(positions=GOOD_POS, lengths=GOOD_LEN, actions=np.zeros((10, 2))), "actions", "(8, 2)"),
        (dict(positions=GOOD_POS, lengths=GOOD_LEN, actions=np.zeros((8, 3))), "actions", "dimension 3"),
        (dict(positions=GOOD_POS, lengths=GOOD_LEN, actions=np.zeros(16)), "actions", "(8, 2)"),
        (dict(positions=GOOD_POS, lengths=GOOD_LEN, modes=np.array([0, 1, 1])), "modes", "3 entries"),
        (dict(positions=GOOD_POS, lengths=GOOD_LEN, modes=np.array([0.0, 1.0])), "modes", "integer"),
        (dict(positions=GOOD_POS, lengths=GOOD_LEN, modes=np.array([0, 2]), mode_names=np.array(["x", "y"])),
         "modes", "trajectory 1"),
        (dict(positions=GOOD_POS, lengths=GOOD_LEN, mode_names=np.array([1, 2])), "mode_names", "string"),
        (dict(positions=GOOD_POS, lengths=GOOD_LEN, env=np.array("")), "env", "non-empty"),
    ],
)
def test_load_errors_name_file_and_key(tmp_path, arrays, key, extra):
    path = _write(tmp_path / "demos.npz", **arrays)
    with pytest.raises(DemoFileError) as info:
        load_demos(path, min_length=3)
    msg = str(info.value)
    assert "demos.npz" in msg
    assert f"key '{key}'" in msg
    assert extra in msg


def test_load_non_finite_names_trajectory_and_step(tmp_path):
    pos = GOOD_POS.copy()
    pos[6, 1] = np.nan  # trajectory 1 (rows 4..9), time step 2
    path = _write(tmp_path / "bad_pos.npz", positions=pos, lengths=GOOD_LEN)
    with pytest.raises(DemoFileError, match=r"bad_pos\.npz: key 'positions': trajectory 1, time step 2"):
        load_demos(path, min_length=2)
    acts = np.zeros((8, 2))
    acts[3, 0] = np.inf  # trajectory 0 has 3 action rows, so row 3 is trajectory 1, step 0
    path = _write(tmp_path / "bad_act.npz", positions=GOOD_POS, lengths=GOOD_LEN, actions=acts)
    with pytest.raises(DemoFileError, match=r"bad_act\.npz: key 'actions': trajectory 1, time step 0"):
        load_demos(path, min_length=2)


def test_load_too_short_names_trajectory_and_length(tmp_path):
    path = _write(tmp_path / "short.npz", positions=GOOD_POS, lengths=np.array([6, 2, 2]))
    with pytest.raises(DemoFileError) as info:
        load_demos(path, min_length=5)
    msg = str(info.value)
    assert "short.npz" in msg and "key 'positions'" in msg
    assert "trajectory 1 has 2 points" in msg and "min_length 5" in msg
    # fine with a smaller window
    assert load_demos(path, min_length=2).num_trajectories == 3
    # a single point can never be a trajectory, even with min_length 1
    path = _write(tmp_path / "one.npz", positions=GOOD_POS, lengths=np.array([9, 1]))
    with pytest.raises(DemoFileError, match="trajectory 1 has 1 points"):
        load_demos(path, min_length=1)


def test_load_missing_and_invalid_files(tmp_path):
    with pytest.raises(DemoFileError, match="nothere.npz"):
        load_demos(tmp_path / "nothere.npz", min_length=2)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"this is not a zip archive")
    with pytest.raises(DemoFileError, match="junk.npz.*not an .npz file") as ei:
        load_demos(junk, min_length=2)
    assert "allow_pickle" not in str(ei.value)
    npy = tmp_path / "array.npz"
    with open(npy, "wb") as fh:
        np.save(fh, GOOD_POS)
    with pytest.raises(DemoFileError, match="array.npz"):
        load_demos(npy, min_length=2)
    # object arrays would need pickle: refused, naming the key
    obj = tmp_path / "obj.npz"
    np.savez(obj, positions=GOOD_POS, lengths=GOOD_LEN, modes=np.array([None, 1], dtype=object))
    with pytest.raises(DemoFileError, match="obj.npz: key 'modes'"):
        load_demos(obj, min_length=2)


def test_custom_spec_bounds_contain_loaded_data(tmp_path):
    from common.envs import custom_spec_from_demos

    path = _write(tmp_path / "d.npz", positions=GOOD_POS, lengths=GOOD_LEN)
    es = load_demos(path, min_length=2)
    spec = custom_spec_from_demos(es)
    np.testing.assert_allclose(spec.low, [-0.18, -0.08])
    np.testing.assert_allclose(spec.high, [1.98, 2.08])
    np.testing.assert_allclose(spec.start_points, [GOOD_POS[0], GOOD_POS[4]])
    assert spec.max_steps == 5
    assert spec.max_action == pytest.approx(0.4)
