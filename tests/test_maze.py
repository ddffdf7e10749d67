"""The maze3 showcase's domain pieces against the real PointMaze: map geometry, the waypoint
expert's success and routes, and the route labels of hand-made paths."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from common.demos import DemoFileError
from learner.data import maze

gym = pytest.importorskip("gymnasium")
gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
gym.register_envs(gymnasium_robotics)


@pytest.fixture(scope="module")
def env():
    e = gym.make(maze.ENV_ID, max_episode_steps=300, **maze.maze3_env_kwargs())
    yield e
    e.close()


@pytest.fixture(scope="module")
def recorded():
    return maze.record_maze3(per_route=3, seed=0)


def _path(cells, per_segment: int = 6) -> np.ndarray:
    """A straight-line path through the centres of ``cells``."""
    pts = np.array([maze.cell_center(r, c) for r, c in cells])
    out = [pts[0]]
    for a, b in zip(pts[:-1], pts[1:]):
        for s in np.linspace(0, 1, per_segment + 1)[1:]:
            out.append(a + s * (b - a))
    return np.array(out)


# -- geometry -----------------------------------------------------------------------------------


def test_map_layout():
    m = maze.MAZE3_MAP
    assert len(m) == 7 and all(len(row) == 7 for row in m)
    assert all(v == 1 for v in m[0] + m[6]) and all(row[0] == 1 and row[6] == 1 for row in m)
    assert m[3][1] == "r" and m[3][5] == "g"
    walls = {(r, c) for r in range(1, 6) for c in range(1, 6) if m[r][c] == 1}
    assert walls == {(2, 2), (2, 3), (2, 4), (4, 2), (4, 3), (4, 4)}
    kw = maze.maze3_env_kwargs()
    assert kw == {"maze_map": m, "continuing_task": False}
    kw["maze_map"][1][1] = 1          # a copy: the module's map is untouched
    assert maze.MAZE3_MAP[1][1] == 0


def test_cell_centres_match_the_environment(env):
    m = env.unwrapped.maze
    assert [list(row) for row in m.maze_map] == maze.MAZE3_MAP
    centres = []
    for r in range(7):
        for c in range(7):
            xy = maze.cell_center(r, c)
            np.testing.assert_allclose(xy, m.cell_rowcol_to_xy(np.array([r, c])), atol=1e-12)
            centres.append(xy)
            assert tuple(m.cell_xy_to_rowcol(np.array(xy))) == (r, c)
    assert maze.cell_center(3, 1) == (-2.0, 0.0) and maze.cell_center(3, 5) == (2.0, 0.0)
    # cell_of inverts the centres and agrees with the env at points off the centre
    centres = np.array(centres)
    rows, cols = maze.cell_of(centres)
    assert rows.tolist() == np.repeat(np.arange(7), 7).tolist() and cols.tolist() == np.tile(np.arange(7), 7).tolist()
    pts = np.random.default_rng(0).uniform(-3.45, 3.45, size=(200, 2))
    rows, cols = maze.cell_of(pts)
    for p, r, c in zip(pts, rows, cols):
        assert tuple(m.cell_xy_to_rowcol(p)) == (r, c)
    rows, cols = maze.cell_of(np.array([[np.nan, 0.0]]))
    assert rows.tolist() == [-1] and cols.tolist() == [-1]
    with pytest.raises(ValueError):
        maze.cell_center(7, 0)


def test_reset_puts_start_and_goal_in_their_cells(env):
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        assert np.all(np.abs(obs["achieved_goal"] - maze.cell_center(*maze.START_CELL)) <= 0.25 + 1e-9)
        assert np.all(np.abs(obs["desired_goal"] - maze.cell_center(*maze.GOAL_CELL)) <= 0.25 + 1e-9)
        np.testing.assert_array_equal(obs["observation"][:2], obs["achieved_goal"])


def test_route_waypoints_walk_free_neighbouring_cells():
    assert maze.ROUTE_NAMES == ("top", "middle", "bottom")
    for route, (cells, wps) in enumerate(zip(maze.ROUTE_CELLS, maze.ROUTE_WAYPOINTS)):
        assert cells[-1] == maze.GOAL_CELL and wps[-1] == maze.cell_center(*maze.GOAL_CELL)
        prev = maze.START_CELL
        for cell, wp in zip(cells, wps):
            assert maze.MAZE3_MAP[cell[0]][cell[1]] != 1
            assert abs(cell[0] - prev[0]) + abs(cell[1] - prev[1]) == 1
            assert wp == maze.cell_center(*cell)
            prev = cell
        assert maze.route_of(_path((maze.START_CELL, *cells))) == route
    # bottom is the mirror image of top
    assert [(6 - r, c) for r, c in maze.ROUTE_CELLS[0]] == list(maze.ROUTE_CELLS[2])


# -- expert -------------------------------------------------------------------------------------


def test_expert_is_vectorised_and_advances():
    ex = maze.WaypointExpert(np.array([0, 1, 2]))
    first = np.array([w[0] for w in maze.ROUTE_WAYPOINTS])
    np.testing.assert_array_equal(ex.waypoints(), first)
    start = np.tile(maze.cell_center(3, 1), (3, 1))
    act = ex(start, np.zeros((3, 2)))
    np.testing.assert_allclose(act, np.clip(10 * (first - start), -1, 1))
    assert ex.index.tolist() == [0, 0, 0]
    # within 0.3 of the current waypoint: move on; the velocity term damps
    pos = first + np.array([0.2, 0.0])
    vel = np.array([[0.5, -0.5]] * 3)
    act = ex(pos, vel)
    second = np.array([w[1] for w in maze.ROUTE_WAYPOINTS])
    assert ex.index.tolist() == [1, 1, 1]
    np.testing.assert_allclose(act, np.clip(10 * (second - pos) - vel, -1, 1))
    # far from the current waypoint: no skipping ahead, even at the goal
    goal = np.tile(maze.cell_center(*maze.GOAL_CELL), (3, 1))
    ex(goal, np.zeros((3, 2)))
    assert ex.index.tolist() == [1, 1, 1]
    # walking onto each waypoint in turn ends at the goal and never goes past it
    for _ in range(12):
        act = ex(ex.waypoints(), np.zeros((3, 2)))
    assert ex.index.tolist() == [len(w) - 1 for w in maze.ROUTE_WAYPOINTS] == [7, 3, 7]
    np.testing.assert_allclose(ex.waypoints(), goal)
    np.testing.assert_allclose(act, 0.0)
    # reset only where masked, optionally with new routes
    ex.reset(np.array([True, False, True]), routes=np.array([1, 0, 0]))
    assert ex.routes.tolist() == [1, 1, 0] and ex.index.tolist() == [0, 3, 0]
    with pytest.raises(ValueError):
        maze.WaypointExpert(np.array([3]))


def test_expert_reaches_the_goal_by_its_route(recorded):
    assert len(recorded) == 9
    assert [e.mode for e in recorded] == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    assert len({e.seed for e in recorded}) == 9
    lengths = {r: [] for r in range(3)}
    for e in recorded:
        T = e.length
        assert e.success
        assert set(e.observations) == {"achieved_goal", "desired_goal", "observation"}
        assert e.observations["observation"].shape == (T + 1, 4) and e.actions.shape == (T, 2)
        assert all(v.dtype == np.float64 for v in e.observations.values())
        assert e.terminations[-1] and not e.terminations[:-1].any() and not e.truncations.any()
        assert np.all(np.abs(e.actions) <= 1.0)
        path = e.observations["observation"][:, :2]
        assert maze.route_of(path) == e.mode
        assert maze.reached_goal(path, e.observations["desired_goal"][0])
        assert not maze.reached_goal(path[:-1], e.observations["desired_goal"][0])
        lengths[e.mode].append(T)
    # the issue measured 75-90 steps through the middle, 160-180 over the top or bottom
    assert all(65 <= T <= 100 for T in lengths[1]), lengths
    assert all(145 <= T <= 195 for T in lengths[0] + lengths[2]), lengths
    np.testing.assert_array_equal(
        maze.routes_of([e.observations["observation"][:, :2] for e in recorded]), [e.mode for e in recorded]
    )


def test_recording_is_reproducible():
    a = maze.record_maze3(per_route=1, seed=7, max_steps=120)
    b = maze.record_maze3(per_route=1, seed=7, max_steps=120)
    assert [e.seed for e in a] == [e.seed for e in b]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.observations["observation"], y.observations["observation"])
    # 120 steps are too few over the top or bottom: those episodes are truncated, not successes
    assert [e.success for e in a] == [False, True, False]
    assert a[0].length == 120 and a[0].truncations[-1] and not a[0].terminations.any()
    with pytest.raises(ValueError):
        maze.record_maze3(per_route=0, seed=0)


def test_missing_gymnasium_robotics_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium_robotics", None)
    with pytest.raises(DemoFileError) as err:
        maze.record_maze3(per_route=1, seed=0)
    msg = str(err.value)
    assert "\n" not in msg and "pip install 'mmgail[gymnasium]'" in msg and "gymnasium_robotics" in msg


# -- route labels of hand-made paths ------------------------------------------------------------


def test_route_of_hand_made_paths():
    top = _path([(3, 1), (2, 1), (1, 1), (1, 3), (1, 5), (2, 5), (3, 5)])
    middle = _path([(3, 1), (3, 5)])
    bottom = _path([(3, 1), (5, 1), (5, 5), (3, 5)])
    assert maze.route_of(top) == 0
    assert maze.route_of(middle) == 1
    assert maze.route_of(bottom) == 2
    # a path that visits both row 1 and row 5 is "none"
    both = np.concatenate([top, _path([(3, 5), (5, 5), (5, 1)])])
    assert maze.route_of(both) == -1
    # staying at the start, or going half-way along the middle corridor, is "none"
    assert maze.route_of(np.tile(maze.cell_center(3, 1), (30, 1))) == -1
    assert maze.route_of(_path([(3, 1), (3, 2)])) == -1
    # NaN padding after the episode's end is ignored (NaN would otherwise land in some cell)
    pad = np.full((40, 2), np.nan)
    assert maze.route_of(np.concatenate([middle, pad])) == 1
    assert maze.route_of(np.concatenate([top, pad])) == 0
    assert maze.route_of(pad) == -1
    np.testing.assert_array_equal(maze.routes_of([top, middle, bottom, both, pad]), [0, 1, 2, -1, -1])


def test_reached_goal():
    goal = np.array([2.1, -0.1])
    assert maze.reached_goal(np.array([[0.0, 0.0], [2.1 - 0.44, -0.1]]), goal)
    assert not maze.reached_goal(np.array([[0.0, 0.0], [2.1 - 0.46, -0.1]]), goal)
    assert maze.reached_goal(np.array([[1.0, 0.0]]), goal, radius=1.2)
    assert not maze.reached_goal(np.full((3, 2), np.nan), goal)
