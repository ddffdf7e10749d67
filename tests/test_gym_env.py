"""Gymnasium tasks: probing a spec, the flatten order, seeding, truncation, clipping and the
one-line errors of common/gym_env.py (Pendulum-v1 and a small PointMaze; no network)."""

from __future__ import annotations

import ast
import dataclasses
import pickle
from pathlib import Path

import numpy as np
import pytest

from common.gym_env import GymEnvError, GymSpec, GymVecEnv, flatten_observation, probe_gym_spec

gymnasium = pytest.importorskip("gymnasium")

ROOT = Path(__file__).resolve().parents[1]
SMALL_MAZE = [[1, 1, 1, 1, 1], [1, "r", 0, "g", 1], [1, 1, 1, 1, 1]]
MAZE_KWARGS = {"maze_map": SMALL_MAZE, "continuing_task": False}
NAN_ID = "MmgailTestNaN-v0"
ECHO_ID = "MmgailTestEcho-v0"


@pytest.fixture(scope="module")
def pendulum() -> GymSpec:
    return probe_gym_spec(name="gym:Pendulum-v1", env_id="Pendulum-v1")


@pytest.fixture(scope="module")
def maze() -> GymSpec:
    pytest.importorskip("gymnasium_robotics")
    return probe_gym_spec(name="gym:PointMaze_UMaze-v3", env_id="PointMaze_UMaze-v3", kwargs=MAZE_KWARGS,
                          max_steps=50, register="gymnasium_robotics", position_columns=(4, 5))


def _error(**probe) -> str:
    with pytest.raises(GymEnvError) as info:
        probe_gym_spec(name="t", **probe)
    message = str(info.value)
    assert "\n" not in message and message
    return message


# ---------------------------------------------------------------------------------------------
# Probing
# ---------------------------------------------------------------------------------------------


def test_probe_pendulum(pendulum):
    s = pendulum
    assert (s.kind, s.history, s.env_id, s.register) == ("gymnasium", 1, "Pendulum-v1", None)
    assert (s.obs_dim, s.act_dim, s.dim, s.max_steps) == (3, 1, 3, 200)
    assert s.obs_keys is None and s.position_columns is None
    assert s.act_low == (-2.0,) and s.act_high == (2.0,)
    assert s.obs_bound == 8.0 == s.obs_abs_max()          # finite Box bounds: [1, 1, 8]
    assert s.action_abs_max() == 2.0
    assert s.kwargs == {} and s.kwargs is not s.kwargs


def test_probe_point_maze_flatten_order_and_positions(maze):
    s = maze
    assert (s.obs_dim, s.act_dim, s.dim, s.max_steps) == (8, 2, 2, 50)
    assert s.obs_keys == ("achieved_goal", "desired_goal", "observation")
    assert s.act_low == (-1.0, -1.0) and s.act_high == (1.0, 1.0)
    assert s.obs_bound == 1e6                               # the maze's Boxes are unbounded
    assert s.kwargs == MAZE_KWARGS

    seed_rng = np.random.default_rng(5)
    venv = GymVecEnv(s, 1, np.random.default_rng(5))
    raw = s.make_env()
    try:
        assert raw.spec.max_episode_steps == 50
        raw_obs, _ = raw.reset(seed=int(seed_rng.integers(0, 2**31 - 1)))
        actions = np.random.default_rng(9).uniform(-1.0, 1.0, size=(10, 2)).astype(np.float32)
        for t in range(11):
            flat = flatten_observation(s, raw_obs)
            expected = np.concatenate([raw_obs["achieved_goal"], raw_obs["desired_goal"], raw_obs["observation"]])
            np.testing.assert_array_equal(flat, expected.astype(np.float32))
            np.testing.assert_array_equal(venv.observation()[0], flat)
            np.testing.assert_array_equal(venv.position[0], raw_obs["observation"][:2].astype(np.float32))
            assert venv.position.dtype == np.float64 and venv.position.shape == (1, 2)
            if t < 10:
                raw_obs, *_ = raw.step(actions[t])
                venv.step(actions[t][None])
        assert np.abs(raw_obs["observation"][2:]).max() > 0.0   # the point did move
    finally:
        raw.close()
        venv.close()


# ---------------------------------------------------------------------------------------------
# The vectorized environment
# ---------------------------------------------------------------------------------------------


def _rollout(spec: GymSpec, seed: int, actions: np.ndarray) -> tuple[np.ndarray, int]:
    with GymVecEnv(spec, actions.shape[1], np.random.default_rng(seed)) as venv:
        out = [venv.observation()]
        ends = 0
        for a in actions:
            obs, done = venv.step(a)
            out.append(obs)
            ends += int(done.sum())
            out.append(venv.reset(mask=done))
        return np.stack(out), ends


def test_vec_env_is_reproducible_from_its_rng(maze):
    spec = dataclasses.replace(maze, max_steps=8)
    actions = np.random.default_rng(0).uniform(-1.5, 1.5, size=(30, 3, 2))
    a, ends = _rollout(spec, 11, actions)
    b, _ = _rollout(spec, 11, actions)
    c, _ = _rollout(spec, 12, actions)
    assert ends >= 9                                      # several resets inside the 30 steps
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[0], c[0])                 # another seed: other starts
    assert len({tuple(row) for row in a[0]}) == 3         # each env has its own seed


def test_truncation_and_reset_mask(pendulum):
    spec = dataclasses.replace(pendulum, max_steps=5)
    with spec.make_vec_env(3, np.random.default_rng(0)) as venv:
        assert not (venv.truncated.any() or venv.terminated.any() or venv.success.any())
        zero = np.zeros((3, 1))
        for t in range(1, 6):
            obs, done = venv.step(zero)
            np.testing.assert_array_equal(venv.steps, [t] * 3)
            assert done.dtype == np.bool_ and done.shape == (3,)
            assert done.all() if t == 5 else not done.any()
        assert venv.truncated.all() and not venv.terminated.any()
        np.testing.assert_array_equal(venv.observation(), obs)     # the final obs, not reset
        mask = np.array([True, False, True])
        new = venv.reset(mask=mask)
        np.testing.assert_array_equal(venv.steps, [0, 5, 0])
        assert new.shape == (3, 3) and new.dtype == np.float32
        assert not np.any(new[mask] == obs[mask], axis=1).any()   # fresh starts
        np.testing.assert_array_equal(new[1], obs[1])
        assert venv.truncated.all()                                # reset keeps the last step's flags


def test_actions_are_clipped_into_the_bounds(pendulum):
    far = np.array([[100.0], [-50.0]])
    edge = np.array([[2.0], [-2.0]])
    np.testing.assert_array_equal(pendulum.effective_action(far), edge)
    with pytest.raises(ValueError, match=r"\(\.\.\., 1\)"):
        pendulum.effective_action(np.zeros(2))
    results = []
    for a in (far, edge, np.zeros((2, 1))):
        with GymVecEnv(pendulum, 2, np.random.default_rng(3)) as venv:
            results.append(venv.step(a)[0])
    np.testing.assert_array_equal(results[0], results[1])
    assert not np.array_equal(results[1], results[2])


class _Echo(gymnasium.Env):
    """Box action in [-1, 1] x [-0.5, 0.5]; the observation is the action the env received."""

    def __init__(self):
        self.observation_space = gymnasium.spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.action_space = gymnasium.spaces.Box(np.array([-1.0, -0.5], np.float32), np.array([1.0, 0.5], np.float32))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.uniform(-1.0, 1.0, 2).astype(np.float32), {}

    def step(self, action):
        return np.array(action, dtype=np.float32), 0.0, False, False, {"success": bool(action[0] > 0.9)}


def _echo_spec() -> GymSpec:
    if ECHO_ID not in gymnasium.registry:
        gymnasium.register(id=ECHO_ID, entry_point=_Echo)
    return probe_gym_spec(name="echo", env_id=ECHO_ID, max_steps=100)


def test_the_env_receives_the_clipped_action():
    spec = _echo_spec()
    assert spec.act_low == (-1.0, -0.5) and spec.act_high == (1.0, 0.5) and spec.action_abs_max() == 1.0
    with GymVecEnv(spec, 3, np.random.default_rng(0)) as venv:
        obs, done = venv.step(np.array([[5.0, -7.0], [0.25, 0.75], [-0.5, 0.125]]))
        np.testing.assert_array_equal(obs, [[1.0, -0.5], [0.25, 0.5], [-0.5, 0.125]])
        np.testing.assert_array_equal(venv.success, [True, False, False])
        assert not done.any()


def test_every_reset_seeds_from_the_current_rng():
    spec = _echo_spec()
    with GymVecEnv(spec, 3, np.random.default_rng(4)) as venv:
        draws = np.random.default_rng(4)
        raw = spec.make_env()
        try:
            for i in range(3):
                np.testing.assert_array_equal(venv.observation()[i], raw.reset(seed=int(draws.integers(0, 2**31 - 1)))[0])
            venv.rng = np.random.default_rng(42)                     # the caller reseeds
            mask = np.array([False, True, True])
            new = venv.reset(mask=mask)
            draws = np.random.default_rng(42)
            for i in (1, 2):
                np.testing.assert_array_equal(new[i], raw.reset(seed=int(draws.integers(0, 2**31 - 1)))[0])
        finally:
            raw.close()


def test_step_checks_actions(pendulum):
    with GymVecEnv(pendulum, 2, np.random.default_rng(0)) as venv:
        with pytest.raises(ValueError, match="shape"):
            venv.step(np.zeros((3, 1)))
        with pytest.raises(ValueError, match="finite"):
            venv.step(np.array([[0.0], [np.nan]]))
        with pytest.raises(ValueError, match="mask"):
            venv.reset(mask=np.array([1, 0]))


# ---------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------


def test_unknown_id():
    message = _error(env_id="Foo-v9")
    assert message.startswith("gym:Foo-v9: no such Gymnasium environment")
    assert "Pendulum-v1" in _error(env_id="Pendulum-v9")     # a close id is suggested


def test_discrete_action_space():
    message = _error(env_id="CartPole-v1")
    assert "gym:CartPole-v1: action space Discrete(2) is not supported" in message
    assert "continuous Box action" in message


def test_missing_register_package_names_the_extra():
    message = _error(env_id="Pendulum-v1", register="no_such_pkg_xyz", extra="robotics")
    assert message == "gym:Pendulum-v1 needs the package 'no_such_pkg_xyz': pip install 'mmgail[robotics]'"


@pytest.mark.parametrize("kwargs, shown", [({"g": {1, 2}}, "{1, 2}"), ({"g": float("nan")}, "nan"),
                                           ({"g": np.float32(9.8)}, "float32"), ([("g", 9.8)], "[('g', 9.8)]")])
def test_kwargs_must_be_json(kwargs, shown):
    assert shown in _error(env_id="Pendulum-v1", kwargs=kwargs)


def test_rejected_kwargs_and_bad_obs_keys(maze):
    assert "'bogus'" in _error(env_id="Pendulum-v1", kwargs={"bogus": 1})
    assert "obs_keys" in _error(env_id="Pendulum-v1", obs_keys=("observation",))
    message = _error(env_id="PointMaze_UMaze-v3", register="gymnasium_robotics", kwargs=MAZE_KWARGS,
                     obs_keys=("observation", "goal"))
    assert "'goal'" in message and "achieved_goal, desired_goal, observation" in message
    picked = probe_gym_spec(name="t", env_id="PointMaze_UMaze-v3", register="gymnasium_robotics",
                            kwargs=MAZE_KWARGS, max_steps=5, obs_keys=["observation"], position_columns=(0, 1))
    assert picked.obs_keys == ("observation",) and picked.obs_dim == 4
    with picked.make_vec_env(2, np.random.default_rng(0)) as venv:
        np.testing.assert_array_equal(venv.position, venv.observation()[:, :2])


class _NaNAfterTwo(gymnasium.Env):
    """Box obs (2,), Box action (1,); the third step returns NaN."""

    def __init__(self):
        self.observation_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, dtype=np.float32), {}

    def step(self, action):
        self.t += 1
        value = np.nan if self.t == 3 else 0.5
        return np.full(2, value, dtype=np.float32), 0.0, False, False, {}


def test_nan_observation_and_missing_time_limit():
    if NAN_ID not in gymnasium.registry:
        gymnasium.register(id=NAN_ID, entry_point=_NaNAfterTwo)
    assert "max_steps" in _error(env_id=NAN_ID)                # registered without a time limit
    spec = probe_gym_spec(name="nan", env_id=NAN_ID, max_steps=10)
    assert spec.obs_bound == 1.0
    with GymVecEnv(spec, 2, np.random.default_rng(0)) as venv:
        venv.step(np.zeros((2, 1)))
        venv.step(np.zeros((2, 1)))
        with pytest.raises(GymEnvError) as info:
            venv.step(np.zeros((2, 1)))
    assert str(info.value) == f"gym:{NAN_ID} returned a non-finite observation (env 0, step 3): [nan, nan]"


# ---------------------------------------------------------------------------------------------
# The spec
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("change, pattern", [
    ({"max_steps": 0}, "GymSpec.max_steps: must be >= 1, got 0"),
    ({"max_steps": 2.5}, "GymSpec.max_steps: must be an integer, got 2.5"),
    ({"position_columns": (0, 3)}, r"GymSpec.position_columns: must lie in \[0, 3\) \(obs_dim\), got \(0, 3\)"),
    ({"position_columns": ()}, "GymSpec.position_columns"),
    ({"act_low": (2.0,)}, r"GymSpec.act_high: must be > act_low \(2.0,\) on every axis, got \(2.0,\)"),
    ({"act_low": (float("-inf"),)}, "GymSpec.act_low: must be finite, got"),
    ({"act_high": (1.0, 2.0)}, "GymSpec.act_high: must be a sequence of 1 numbers"),
    ({"obs_bound": 0.0}, "GymSpec.obs_bound: must be a finite number > 0, got 0.0"),
    ({"obs_keys": "observation"}, "GymSpec.obs_keys"),
    ({"name": ""}, "GymSpec.name: must be a non-empty str, got ''"),
    ({"kwargs_json": "[1]"}, "GymSpec.kwargs_json: must encode a JSON object, got '\\[1\\]'"),
])
def test_spec_validation(pendulum, change, pattern):
    with pytest.raises(GymEnvError, match=pattern):
        dataclasses.replace(pendulum, **change)


def test_spec_is_canonical_and_pickles(pendulum):
    odd = dataclasses.replace(pendulum, name="maze3", kwargs_json='{"z": {"b": 1, "a": [1, 2]}, "g": 9.0}',
                              position_columns=[0, 1], act_low=[-2], act_high=(2,))
    assert odd.kwargs_json == '{"g": 9.0, "z": {"a": [1, 2], "b": 1}}'
    assert odd.position_columns == (0, 1) and odd.act_low == (-2.0,) and odd.dim == 2
    np.testing.assert_array_equal(odd.positions(np.ones((4, 3), np.float32)), np.ones((4, 2)))
    spec = dataclasses.replace(pendulum, kwargs_json='{"g": 9.0}')
    copy = pickle.loads(pickle.dumps(spec))
    assert copy == spec and hash(copy) == hash(spec) and copy is not spec
    env = copy.make_env()
    try:
        assert env.unwrapped.g == 9.0 and env.spec.max_episode_steps == 200
        obs, _ = env.reset(seed=0)
        assert flatten_observation(copy, obs).shape == (3,)
    finally:
        env.close()


def test_module_imports_gymnasium_lazily_and_never_torch():
    tree = ast.parse((ROOT / "common" / "gym_env.py").read_text())
    top, everywhere = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            everywhere |= {n.split(".")[0] for n in names}
            if node in tree.body:
                top |= {n.split(".")[0] for n in names}
    assert not top & {"gymnasium", "gymnasium_robotics", "torch", "learner"}
    assert not everywhere & {"torch", "learner"}
