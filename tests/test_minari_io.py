"""Minari datasets written and read back without jax, offline, under a temporary
MINARI_DATASETS_PATH: exact round trips (Dict and Box observations), mode labels, the recorded
environment spec, and one-line errors for every way a dataset can be unusable."""

from __future__ import annotations

import json
import os
import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from common.demos import DemoFileError
from learner.data import maze
from learner.data import minari_io as mio

gym = pytest.importorskip("gymnasium")
minari = pytest.importorskip("minari")
h5py = pytest.importorskip("h5py")
pytest.importorskip("gymnasium_robotics")

MAZE_ID = "mmgail/maze3-v0"


@pytest.fixture
def root(tmp_path, monkeypatch) -> Path:
    path = tmp_path / "datasets"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(path))
    return path


@pytest.fixture(scope="module")
def maze_eps():
    return maze.record_maze3(per_route=2, seed=1)


def _write_maze(dataset_id: str, episodes) -> Path:
    return mio.write_minari(
        dataset_id, episodes, env_id=maze.ENV_ID, env_kwargs=maze.maze3_env_kwargs(), max_episode_steps=300,
        mode_names=maze.ROUTE_NAMES, algorithm_name="waypoint-expert", description="maze3 test",
        register="gymnasium_robotics",
    )


def _pendulum_episodes(lengths, seed: int = 0) -> list[dict]:
    """Random-action Pendulum episodes as plain dicts (``write_minari`` takes mappings too)."""
    env = gym.make("Pendulum-v1", max_episode_steps=max(lengths))
    env.action_space.seed(seed)
    out = []
    for k, T in enumerate(lengths):
        obs, _ = env.reset(seed=seed + k)
        frames, acts, rews = [obs], [], []
        for _ in range(T):
            a = env.action_space.sample()
            obs, r, _, _, _ = env.step(a)
            frames.append(obs)
            acts.append(a)
            rews.append(r)
        trunc = np.zeros(T, bool)
        trunc[-1] = True
        out.append(dict(observations=np.stack(frames), actions=np.stack(acts), rewards=np.array(rews),
                        terminations=np.zeros(T, bool), truncations=trunc, seed=seed + k))
    env.close()
    return out


def _write_pendulum(dataset_id: str, episodes) -> Path:
    return mio.write_minari(
        dataset_id, episodes, env_id="Pendulum-v1", env_kwargs={}, max_episode_steps=20, mode_names=None,
        algorithm_name="random", description="pendulum test",
    )


def _snapshot(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def _fails(fn, *needles) -> str:
    with pytest.raises(DemoFileError) as err:
        fn()
    msg = str(err.value)
    assert "\n" not in msg, msg
    for needle in needles:
        assert needle in msg, msg
    return msg


def _flat(ep: maze.Episode, keys=None) -> np.ndarray:
    keys = sorted(ep.observations) if keys is None else keys
    return np.concatenate([ep.observations[k] for k in keys], axis=1)


# -- round trips --------------------------------------------------------------------------------


def test_maze_dataset_round_trip(root, maze_eps):
    path = _write_maze(MAZE_ID, maze_eps)
    assert path == root / MAZE_ID and (path / "data").is_dir()
    assert not [p for p in root.iterdir() if p.name.startswith(".")]          # no staging left
    assert MAZE_ID in minari.list_local_datasets()

    by_id = mio.read_minari(MAZE_ID)
    by_dir = mio.read_minari(str(path))
    by_data = mio.read_minari(path / "data")
    for rec in (by_id, by_dir, by_data):
        assert rec.num_episodes == 6 and rec.obs_dim == 8 and rec.act_dim == 2
        assert rec.obs_keys == ("achieved_goal", "desired_goal", "observation")
        assert rec.obs_shape_info == (("achieved_goal", (2,)), ("desired_goal", (2,)), ("observation", (4,)))
        for ep, o, a, te, tr in zip(maze_eps, rec.observations, rec.actions, rec.terminations, rec.truncations):
            assert o.dtype == np.float64 and not o.flags.writeable
            np.testing.assert_array_equal(o, _flat(ep))
            np.testing.assert_array_equal(a, ep.actions)
            np.testing.assert_array_equal(te, ep.terminations)
            np.testing.assert_array_equal(tr, ep.truncations)
        np.testing.assert_array_equal(rec.lengths, [ep.length for ep in maze_eps])
        np.testing.assert_array_equal(rec.modes, [0, 0, 1, 1, 2, 2])
        assert rec.mode_names == ("top", "middle", "bottom")
    assert by_id.source == MAZE_ID and by_dir.source == str(path)

    env_id, kwargs, steps = mio.env_from_dataset(by_id)
    assert env_id == "PointMaze_UMaze-v3" and steps == 300
    want = json.loads(json.dumps(maze.maze3_env_kwargs()))
    assert {k: kwargs[k] for k in want} == want                       # maze_map included
    env = gym.make(env_id, max_episode_steps=steps, **kwargs)
    assert json.loads(json.dumps(env.spec.kwargs)) == kwargs
    assert [list(r) for r in env.unwrapped.maze.maze_map] == maze.MAZE3_MAP
    mio.check_spaces(by_id, obs_dim=gym.spaces.flatdim(env.observation_space),
                     act_dim=gym.spaces.flatdim(env.action_space), where=f"gym:{env_id}")
    env.close()
    _fails(lambda: mio.check_spaces(by_id, obs_dim=3, act_dim=1, where="gym:Pendulum-v1"),
           f"dataset '{MAZE_ID}': observations have 8 values per step, the environment gym:Pendulum-v1 gives 3")
    _fails(lambda: mio.check_spaces(by_id, obs_dim=8, act_dim=3, where="gym:X-v0"), "actions have 2 values", "takes 3")

    # Minari itself reads the same data; the seeds and mode labels are per-episode metadata
    ds = minari.load_dataset(MAZE_ID)
    assert ds.total_episodes == 6 and ds.env_spec.kwargs["maze_map"] == maze.MAZE3_MAP
    np.testing.assert_array_equal(ds[3].observations["observation"], maze_eps[3].observations["observation"])
    metas = list(ds.storage.get_episode_metadata(range(6)))
    assert [m["seed"] for m in metas] == [ep.seed for ep in maze_eps]
    assert [int(m[mio.MODE_KEY]) for m in metas] == [0, 0, 1, 1, 2, 2]
    assert ds.storage.metadata[mio.MODE_NAMES_KEY] == ["top", "middle", "bottom"]


def test_explicit_obs_keys_order(root, maze_eps):
    _write_maze(MAZE_ID, maze_eps[:2])
    rec = mio.read_minari(MAZE_ID, obs_keys=["observation", "desired_goal"])
    assert rec.obs_keys == ("observation", "desired_goal") and rec.obs_dim == 6
    for ep, o in zip(maze_eps, rec.observations):
        np.testing.assert_array_equal(o, _flat(ep, ["observation", "desired_goal"]))
    _fails(lambda: mio.read_minari(MAZE_ID, obs_keys=["observation", "velocity"]), MAZE_ID, "'velocity'")
    _fails(lambda: mio.read_minari(MAZE_ID, obs_keys=["observation", "observation"]), "repeats")


def test_box_observation_dataset(root):
    eps = _pendulum_episodes([20, 20, 20])
    path = _write_pendulum("pendulum-v0", eps)
    rec = mio.read_minari("pendulum-v0")
    assert rec.obs_keys is None and rec.obs_shape_info == ((None, (3,)),)
    assert rec.obs_dim == 3 and rec.act_dim == 1 and rec.lengths.tolist() == [20, 20, 20]
    for ep, o, a, tr in zip(eps, rec.observations, rec.actions, rec.truncations):
        assert ep["observations"].dtype == np.float32
        np.testing.assert_array_equal(o, ep["observations"].astype(np.float64))
        np.testing.assert_array_equal(a, ep["actions"].astype(np.float64))
        assert tr[-1] and not tr[:-1].any()
    assert rec.modes is None and rec.mode_names is None
    assert mio.env_from_dataset(rec) == ("Pendulum-v1", {}, 20)
    mio.check_spaces(rec, obs_dim=3, act_dim=1, where="gym:Pendulum-v1")
    _fails(lambda: mio.read_minari(str(path), obs_keys=["observation"]), "Box")


# -- errors on reading --------------------------------------------------------------------------


def test_missing_dataset_lists_local_ones(root, maze_eps):
    _fails(lambda: mio.read_minari("nope-v0"), f"minari dataset 'nope-v0' not found under {root}", "local datasets: none")
    assert not root.exists()                                           # reading created nothing
    _write_maze(MAZE_ID, maze_eps[:1])
    _write_pendulum("pendulum-v0", _pendulum_episodes([5]))
    _fails(lambda: mio.read_minari("nope-v0"), "(local datasets: mmgail/maze3-v0, pendulum-v0)")
    _fails(lambda: mio.read_minari("mmgail/nope-v3"), "'mmgail/nope-v3' not found")
    _fails(lambda: mio.read_minari(str(root / "no" / "such" / "dir")), "no such directory")


def test_not_a_minari_dataset(root, tmp_path, maze_eps):
    plain = tmp_path / "plain"
    plain.mkdir()
    _fails(lambda: mio.read_minari(str(plain)), str(plain), "not a Minari dataset directory")
    (plain / "notes.txt").write_text("hello")
    _fails(lambda: mio.read_minari(str(plain / "notes.txt")), "notes.txt", "is a file")

    path = _write_maze(MAZE_ID, maze_eps[:2])
    broken = tmp_path / "broken"
    shutil.copytree(path, broken)
    (broken / "data" / "metadata.json").write_text("{not json")
    _fails(lambda: mio.read_minari(str(broken)), str(broken), "metadata.json")

    garbage = tmp_path / "garbage"
    shutil.copytree(path, garbage)
    (garbage / "data" / "main_data.hdf5").write_bytes(b"this is not an HDF5 file" * 10)
    _fails(lambda: mio.read_minari(str(garbage)), str(garbage), "not an HDF5 file")

    truncated = tmp_path / "truncated"
    shutil.copytree(path, truncated)
    h5 = truncated / "data" / "main_data.hdf5"
    h5.write_bytes(h5.read_bytes()[:3000])
    _fails(lambda: mio.read_minari(str(truncated)), str(truncated), "cannot be opened, corrupt HDF5")

    before = _snapshot(tmp_path)
    for p in (broken, garbage, truncated):
        with pytest.raises(DemoFileError):
            mio.read_minari(str(p))
    assert _snapshot(tmp_path) == before                                # reading wrote nothing


def test_empty_dataset(root):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers("empty-v0", [], env=gym.make("Pendulum-v1"))
    _fails(lambda: mio.read_minari("empty-v0"), "minari dataset 'empty-v0'", "has no episodes")


def test_short_episode(root):
    _write_pendulum("short-v0", _pendulum_episodes([20, 20, 20, 2, 20]))
    _fails(lambda: mio.read_minari("short-v0", min_length=5),
           "minari dataset 'short-v0': episode 3 has 2 steps, fewer than min_length 5")
    assert mio.read_minari("short-v0").lengths.tolist() == [20, 20, 20, 2, 20]


def test_non_finite_values(root, maze_eps):
    path = _write_pendulum("nan-v0", _pendulum_episodes([20] * 6))
    h5 = path / "data" / "main_data.hdf5"
    with h5py.File(h5, "a") as f:
        f["episode_4/observations"][17, 1] = np.nan
    _fails(lambda: mio.read_minari("nan-v0"), "minari dataset 'nan-v0': episode 4, step 17: non-finite observation")
    with h5py.File(h5, "a") as f:
        f["episode_4/observations"][17, 1] = 0.0
        f["episode_2/actions"][5, 0] = np.inf
    _fails(lambda: mio.read_minari("nan-v0"), "episode 2, step 5: non-finite action")

    path = _write_maze(MAZE_ID, maze_eps[:3])
    with h5py.File(path / "data" / "main_data.hdf5", "a") as f:
        f["episode_1/observations/desired_goal"][9, 0] = np.nan
    _fails(lambda: mio.read_minari(MAZE_ID), "episode 1, step 9: non-finite observation")


def test_unsupported_spaces(root):
    env = gym.make("CartPole-v1")
    obs, _ = env.reset(seed=0)
    frames, acts = [obs], []
    for _ in range(5):
        a = env.action_space.sample()
        frames.append(env.step(a)[0])
        acts.append(a)
    steps = dict(rewards=np.ones(5), terminations=np.zeros(5, bool), truncations=np.zeros(5, bool))
    from minari.data_collector import EpisodeBuffer

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(
            "cartpole-v0", [EpisodeBuffer(observations=np.stack(frames), actions=np.array(acts), **steps)], env=env)
        minari.create_dataset_from_buffers(
            "discrete-obs-v0", [EpisodeBuffer(observations=np.arange(6), actions=np.zeros((5, 1), np.float32), **steps)],
            observation_space=gym.spaces.Discrete(6), action_space=gym.spaces.Box(-1, 1, (1,)))
        nested = gym.spaces.Dict({"a": gym.spaces.Box(-1, 1, (2,)), "b": gym.spaces.Dict({"c": gym.spaces.Box(-1, 1, (1,))})})
        minari.create_dataset_from_buffers(
            "nested-v0",
            [EpisodeBuffer(observations={"a": np.zeros((6, 2)), "b": {"c": np.zeros((6, 1))}},
                           actions=np.zeros((5, 1), np.float32), **steps)],
            observation_space=nested, action_space=gym.spaces.Box(-1, 1, (1,)))
    _fails(lambda: mio.read_minari("cartpole-v0"), "minari dataset 'cartpole-v0'", "action space is Discrete")
    _fails(lambda: mio.read_minari("discrete-obs-v0"), "observation space is Discrete")
    _fails(lambda: mio.read_minari("nested-v0"), "observation key 'b' is a Dict space")


def test_dataset_without_environment_spec(root):
    from minari.data_collector import EpisodeBuffer

    buf = EpisodeBuffer(observations=np.zeros((6, 3)), actions=np.zeros((5, 1), np.float32), rewards=np.zeros(5),
                        terminations=np.zeros(5, bool), truncations=np.zeros(5, bool))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers("nospec-v0", [buf], observation_space=gym.spaces.Box(-1, 1, (3,)),
                                           action_space=gym.spaces.Box(-1, 1, (1,)))
    rec = mio.read_minari("nospec-v0")
    assert rec.env_id is None and rec.max_episode_steps is None and rec.env_kwargs == {}
    _fails(lambda: mio.env_from_dataset(rec), "minari dataset 'nospec-v0'", "no environment spec")


def test_missing_packages_name_the_extra(root, monkeypatch):
    for module in ("minari", "h5py"):
        with monkeypatch.context() as m:
            m.setitem(sys.modules, module, None)
            _fails(lambda: mio.read_minari("x-v0"), f"'{module}'", "pip install 'mmgail[gymnasium]'")
            _fails(lambda: _write_pendulum("x-v0", []), f"'{module}'", "pip install 'mmgail[gymnasium]'")


def test_recorded_demos_validates():
    good = dict(observations=(np.zeros((4, 3)),), actions=(np.zeros((3, 1)),), terminations=(np.zeros(3, bool),),
                truncations=(np.zeros(3, bool),), env_id="Pendulum-v1", env_kwargs={}, max_episode_steps=20,
                obs_keys=None, obs_shape_info=((None, (3,)),), modes=None, mode_names=None, source="mem")
    rec = mio.RecordedDemos(**good)
    assert rec.obs_dim == 3 and rec.lengths.tolist() == [3]
    with pytest.raises(ValueError):
        rec.actions[0][0, 0] = 1.0
    bad_obs = np.zeros((4, 3))
    bad_obs[2, 1] = np.nan
    cases = [
        (dict(actions=(np.zeros((2, 1)),)), "episode 0: actions"),
        (dict(observations=(bad_obs,)), "episode 0, step 2: non-finite observation"),
        (dict(observations=(np.zeros((4, 5)),)), "(T + 1, 3)"),
        (dict(terminations=()), "terminations has 0 episodes"),
        (dict(modes=np.array([2]), mode_names=("a", "b")), "episode 0 has mode label 2"),
        (dict(obs_keys=("x",)), "disagree"),
    ]
    for change, needle in cases:
        _fails(lambda: mio.RecordedDemos(**{**good, **change}), "minari dataset 'mem'", needle)


# -- errors on writing --------------------------------------------------------------------------


def test_overwrite_is_refused_and_changes_nothing(root, maze_eps):
    path = _write_pendulum("pendulum-v0", _pendulum_episodes([20, 20]))
    before = _snapshot(root)
    first = mio.read_minari("pendulum-v0")
    _fails(lambda: _write_maze("pendulum-v0", maze_eps[:1]), "minari dataset 'pendulum-v0'", "already exists", str(path))
    _fails(lambda: _write_pendulum("pendulum-v0", _pendulum_episodes([3])), "already exists")
    assert _snapshot(root) == before
    again = mio.read_minari("pendulum-v0")
    for a, b in zip(first.observations + first.actions, again.observations + again.actions):
        np.testing.assert_array_equal(a, b)


def test_failed_write_leaves_nothing_behind(root, monkeypatch, maze_eps):
    real = minari.create_dataset_from_buffers

    def half_then_fail(*args, **kwargs):
        real(*args, **kwargs)
        raise RuntimeError("disk full")

    monkeypatch.setattr(minari, "create_dataset_from_buffers", half_then_fail)
    _fails(lambda: _write_maze(MAZE_ID, maze_eps[:2]), f"minari dataset '{MAZE_ID}'", "writing failed", "disk full")
    assert os.environ["MINARI_DATASETS_PATH"] == str(root)
    assert sorted(os.listdir(root)) == []                               # no dataset, no staging dir
    monkeypatch.setattr(minari, "create_dataset_from_buffers", real)
    _write_maze(MAZE_ID, maze_eps[:2])                                  # the id is still free
    assert mio.read_minari(MAZE_ID).num_episodes == 2


def test_bad_episodes_are_refused_before_writing(root, maze_eps):
    eps = _pendulum_episodes([20, 20, 20])
    eps[1]["actions"] = eps[1]["actions"].copy()
    eps[1]["actions"][3, 0] = np.nan
    _fails(lambda: _write_pendulum("bad-v0", eps), "minari dataset 'bad-v0': episode 1, step 3: non-finite action")
    eps = _pendulum_episodes([20, 20, 20])
    eps[2]["observations"] = eps[2]["observations"][:-1]
    _fails(lambda: _write_pendulum("bad-v0", eps), "episode 2: observations must be numeric (21, 3)")
    _fails(lambda: _write_pendulum("bad-v0", []), "no episodes")
    _fails(lambda: _write_pendulum("bad", _pendulum_episodes([3])), "'bad'", "malformed dataset id")
    _fails(lambda: _write_maze("bad-v0", maze_eps[:1] + [_pendulum_episodes([3])[0]]), "episode 1")
    _fails(lambda: mio.write_minari("bad-v0", maze_eps[2:3], env_id=maze.ENV_ID, env_kwargs=maze.maze3_env_kwargs(),
                                    max_episode_steps=300, mode_names=["only"], algorithm_name="x", description="x",
                                    register="gymnasium_robotics"),
           "episode 0 has mode label 1, mode_names has 1 names")
    _fails(lambda: mio.write_minari("bad-v0", _pendulum_episodes([3]), env_id="NoSuchEnv-v9", env_kwargs={},
                                    max_episode_steps=3, mode_names=None, algorithm_name="x", description="x"),
           "cannot make environment 'NoSuchEnv-v9'")
    assert not root.exists() or sorted(os.listdir(root)) == []
