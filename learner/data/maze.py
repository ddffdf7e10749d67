"""The "maze3" showcase: a 7x7 PointMaze (gymnasium-robotics) with three routes to the goal.

Map (rows grow downward, ``#`` wall, ``r`` start cell, ``g`` goal cell)::

    # # # # # # #      row 0
    # . . . . . #      row 1   top corridor
    # . # # # . #      row 2
    # r . . . g #      row 3   middle corridor
    # . # # # . #      row 4
    # . . . . . #      row 5   bottom corridor
    # # # # # # #      row 6

PointMaze places cell (row, col) at x = col - (ncols - 1) / 2, y = (nrows - 1) / 2 - row (cell
size 1), so the start cell (3, 1) is at (-2, 0) and the goal cell (3, 5) at (2, 0).  The reset
adds uniform noise of up to 0.25 to both; an episode with ``continuing_task=False`` ends when
the point is within 0.45 of the goal.

:class:`WaypointExpert` follows the cell centres of one route per environment;
:func:`record_maze3` runs it in the real environment and returns :class:`Episode` records that
:func:`learner.data.minari_io.write_minari` can store.  :func:`route_of` labels a path by the
corridor it used (for evaluation).

gymnasium and gymnasium_robotics are imported only inside :func:`record_maze3`; a missing one
is a :class:`~common.demos.DemoFileError` that names the ``mmgail[gymnasium]`` extra.
"""

from __future__ import annotations

import copy
import numbers
from dataclasses import dataclass

import numpy as np

from common.demos import DemoFileError, frozen_copy

__all__ = [
    "ENV_ID",
    "MAZE3_MAP",
    "ROUTE_NAMES",
    "ROUTE_CELLS",
    "ROUTE_WAYPOINTS",
    "START_CELL",
    "GOAL_CELL",
    "SUCCESS_RADIUS",
    "Episode",
    "WaypointExpert",
    "maze3_env_kwargs",
    "cell_center",
    "cell_of",
    "route_of",
    "routes_of",
    "reached_goal",
    "record_maze3",
]

ENV_ID = "PointMaze_UMaze-v3"
"""The registered PointMaze id whose ``maze_map`` the maze3 kwargs replace."""

MAZE3_MAP: list[list[int | str]] = [
    [1, 1, 1, 1, 1, 1, 1],
    [1, 0, 0, 0, 0, 0, 1],
    [1, 0, 1, 1, 1, 0, 1],
    [1, "r", 0, 0, 0, "g", 1],
    [1, 0, 1, 1, 1, 0, 1],
    [1, 0, 0, 0, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 1],
]
"""PointMaze ``maze_map``: 1 wall, 0 free, ``"r"`` reset cell, ``"g"`` goal cell."""

NROWS = len(MAZE3_MAP)
NCOLS = len(MAZE3_MAP[0])
START_CELL = (3, 1)
GOAL_CELL = (3, 5)
ROUTE_NAMES = ("top", "middle", "bottom")
SUCCESS_RADIUS = 0.45
"""PointMaze's success distance between the point and the goal."""

_TOP_ROW, _MIDDLE_ROW, _BOTTOM_ROW = 1, 3, 5

ROUTE_CELLS: tuple[tuple[tuple[int, int], ...], ...] = (
    # top: up column 1 to row 1, along row 1 to column 5, down column 5 to row 3
    ((2, 1), (1, 1), (1, 2), (1, 3), (1, 4), (1, 5), (2, 5), (3, 5)),
    # middle: along row 3
    ((3, 2), (3, 3), (3, 4), (3, 5)),
    # bottom: the mirror image of top
    ((4, 1), (5, 1), (5, 2), (5, 3), (5, 4), (5, 5), (4, 5), (3, 5)),
)
"""Cells a follower passes after leaving the start cell, ending at the goal cell."""

WAYPOINT_RADIUS = 0.3
"""The expert moves on to the next waypoint within this distance of the current one."""
POSITION_GAIN = 10.0
VELOCITY_GAIN = 1.0


def maze3_env_kwargs() -> dict:
    """JSON-able kwargs for ``gymnasium.make(ENV_ID, max_episode_steps=..., **kwargs)``."""
    return {"maze_map": copy.deepcopy(MAZE3_MAP), "continuing_task": False}


def _check_cell(row, col) -> tuple[int, int]:
    for name, v, n in (("row", row, NROWS), ("col", col, NCOLS)):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not 0 <= v < n:
            raise ValueError(f"cell {name} must be an integer in [0, {n}), got {v!r}")
    return int(row), int(col)


def cell_center(row: int, col: int) -> tuple[float, float]:
    """(x, y) of the centre of cell (row, col) in PointMaze coordinates."""
    row, col = _check_cell(row, col)
    return float(col - (NCOLS - 1) / 2), float((NROWS - 1) / 2 - row)


def cell_of(positions) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) int64 arrays of the cells holding ``positions`` (..., 2).

    Rows of NaN give -1 for both; positions outside the map give indices outside [0, 7).
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim < 1 or p.shape[-1] != 2:
        raise ValueError(f"positions must have shape (..., 2), got {p.shape}")
    bad = ~np.all(np.isfinite(p), axis=-1)
    safe = np.where(bad[..., None], 0.0, p)
    cols = np.floor(safe[..., 0] + NCOLS / 2).astype(np.int64)
    rows = np.floor(NROWS / 2 - safe[..., 1]).astype(np.int64)
    rows[bad] = -1
    cols[bad] = -1
    return rows, cols


ROUTE_WAYPOINTS: tuple[tuple[tuple[float, float], ...], ...] = tuple(
    tuple(cell_center(r, c) for r, c in cells) for cells in ROUTE_CELLS
)
"""Per route, the (x, y) centres of :data:`ROUTE_CELLS`; the last one is the goal cell's."""

_WAYPOINT_LENGTHS = np.array([len(w) for w in ROUTE_WAYPOINTS], dtype=np.int64)
_WAYPOINT_TABLE = np.full((len(ROUTE_WAYPOINTS), int(_WAYPOINT_LENGTHS.max()), 2), np.nan)
for _k, _w in enumerate(ROUTE_WAYPOINTS):
    _WAYPOINT_TABLE[_k, : len(_w)] = _w
_WAYPOINT_TABLE.setflags(write=False)


def _route_array(routes, n: int | None = None) -> np.ndarray:
    arr = np.asarray(routes)
    if arr.ndim != 1 or (arr.size and arr.dtype.kind not in "iu"):
        raise ValueError(f"routes must be a 1-D integer array, got {arr.dtype} {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"routes has {arr.shape[0]} entries, expected {n}")
    if arr.size and (arr.min() < 0 or arr.max() >= len(ROUTE_NAMES)):
        bad = arr[(arr < 0) | (arr >= len(ROUTE_NAMES))][0]
        raise ValueError(f"route index {int(bad)} is not in [0, {len(ROUTE_NAMES)})")
    return arr.astype(np.int64)


class WaypointExpert:
    """A PD follower of each environment's route, vectorised over n environments.

    ``action = clip(10 (waypoint - position) - velocity, -1, 1)``; an environment moves on to
    its next waypoint when its position is within 0.3 of the current one, never past the last
    (the goal cell's centre).
    """

    def __init__(self, routes) -> None:
        self.routes = _route_array(routes)
        if self.routes.size == 0:
            raise ValueError("WaypointExpert needs at least one environment")
        self.index = np.zeros(self.routes.shape[0], dtype=np.int64)

    @property
    def num_envs(self) -> int:
        return int(self.routes.shape[0])

    def reset(self, mask, routes=None) -> None:
        """Restart the environments where ``mask`` is true (optionally with new routes)."""
        m = np.asarray(mask, dtype=bool)
        if m.shape != (self.num_envs,):
            raise ValueError(f"mask must have shape ({self.num_envs},), got {m.shape}")
        if routes is not None:
            new = _route_array(routes, self.num_envs)
            self.routes = np.where(m, new, self.routes)
        self.index[m] = 0

    def waypoints(self) -> np.ndarray:
        """(n, 2) current waypoint of each environment."""
        return _WAYPOINT_TABLE[self.routes, self.index]

    def __call__(self, positions, velocities) -> np.ndarray:
        n = self.num_envs
        pos = np.asarray(positions, dtype=np.float64)
        vel = np.asarray(velocities, dtype=np.float64)
        if pos.shape != (n, 2) or vel.shape != (n, 2):
            raise ValueError(f"positions and velocities must have shape ({n}, 2), got {pos.shape} and {vel.shape}")
        last = _WAYPOINT_LENGTHS[self.routes] - 1
        for _ in range(_WAYPOINT_TABLE.shape[1]):
            near = np.linalg.norm(self.waypoints() - pos, axis=1) < WAYPOINT_RADIUS
            step = near & (self.index < last)
            if not step.any():
                break
            self.index[step] += 1
        return np.clip(POSITION_GAIN * (self.waypoints() - pos) - VELOCITY_GAIN * vel, -1.0, 1.0)


def _finite_path(positions) -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"a path must have shape (T, 2), got {p.shape}")
    return p[np.all(np.isfinite(p), axis=1)]


def route_of(positions) -> int:
    """Route index of a path (T, 2): 0 top, 1 middle, 2 bottom, -1 none.

    Top if the path passes a cell of row 1, bottom if it passes a cell of row 5 (both: -1),
    middle if it passes neither but passes cell (3, 3).  NaN rows (padding) are ignored.
    """
    p = _finite_path(positions)
    rows, cols = cell_of(p)
    top = bool(np.any(rows == _TOP_ROW))
    bottom = bool(np.any(rows == _BOTTOM_ROW))
    if top and bottom:
        return -1
    if top:
        return 0
    if bottom:
        return 2
    if np.any((rows == _MIDDLE_ROW) & (cols == 3)):
        return 1
    return -1


def routes_of(paths) -> np.ndarray:
    """(N,) int64 :func:`route_of` of each path."""
    return np.array([route_of(p) for p in paths], dtype=np.int64)


def reached_goal(positions, goal_xy, radius: float = SUCCESS_RADIUS) -> bool:
    """Whether any (finite) position of ``positions`` (..., 2) is within ``radius`` of ``goal_xy``."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    g = np.asarray(goal_xy, dtype=np.float64)
    if g.shape != (2,):
        raise ValueError(f"goal_xy must have shape (2,), got {g.shape}")
    p = p[np.all(np.isfinite(p), axis=1)]
    return bool(p.size and np.any(np.linalg.norm(p - g, axis=1) <= radius))


@dataclass(frozen=True, eq=False)
class Episode:
    """One recorded episode (arrays are copied and made read-only)."""

    observations: dict[str, np.ndarray]
    """Each Dict key stacked over T + 1 steps as the environment returned them (float64)."""
    actions: np.ndarray
    """(T, 2) actions sent to the environment."""
    rewards: np.ndarray
    """(T,)"""
    terminations: np.ndarray
    """(T,) bool"""
    truncations: np.ndarray
    """(T,) bool"""
    seed: int
    """The seed passed to ``env.reset``."""
    mode: int
    """The route index the expert followed."""
    success: bool
    """``info["success"]`` after the last step."""

    def __post_init__(self) -> None:
        if not isinstance(self.observations, dict) or not self.observations:
            raise ValueError("Episode.observations must be a non-empty dict of arrays")
        acts = np.asarray(self.actions)
        if acts.ndim != 2 or acts.shape[0] < 1:
            raise ValueError(f"Episode.actions must have shape (T, d) with T >= 1, got {acts.shape}")
        T = acts.shape[0]
        obs = {}
        for key in sorted(self.observations):
            arr = np.asarray(self.observations[key])
            if arr.ndim < 1 or arr.shape[0] != T + 1:
                raise ValueError(f"Episode.observations[{key!r}] must have T + 1 = {T + 1} rows, got shape {arr.shape}")
            obs[key] = frozen_copy(arr, np.float64)
        object.__setattr__(self, "observations", obs)
        object.__setattr__(self, "actions", frozen_copy(acts, np.float64))
        for name, dtype in (("rewards", np.float64), ("terminations", bool), ("truncations", bool)):
            arr = np.asarray(getattr(self, name))
            if arr.shape != (T,):
                raise ValueError(f"Episode.{name} must have shape ({T},), got {arr.shape}")
            object.__setattr__(self, name, frozen_copy(arr, dtype))
        for name in ("seed", "mode"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise ValueError(f"Episode.{name} must be an int, got {v!r}")
            object.__setattr__(self, name, int(v))
        object.__setattr__(self, "success", bool(self.success))

    @property
    def length(self) -> int:
        """Number of steps T."""
        return int(self.actions.shape[0])


def _import_gym():
    try:
        import gymnasium

        from common.gym_env import quiet_import
        gymnasium_robotics = quiet_import("gymnasium_robotics")
    except ImportError as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DemoFileError(
            f"recording maze3 needs gymnasium and gymnasium_robotics ({first}); "
            "install them with: pip install 'mmgail[gymnasium]'"
        ) from None
    gymnasium.register_envs(gymnasium_robotics)
    return gymnasium


def record_maze3(per_route: int, seed: int, max_steps: int = 300) -> list[Episode]:
    """Run :class:`WaypointExpert` in one PointMaze env, ``per_route`` episodes per route.

    Episodes run one after another; episode k is reset with the k-th seed that
    ``np.random.SeedSequence(seed)`` generates.  They are returned in route order (all top
    episodes, then middle, then bottom).
    """
    for name, v, lo in (("per_route", per_route, 1), ("seed", seed, 0), ("max_steps", max_steps, 1)):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    gym = _import_gym()
    n_routes = len(ROUTE_NAMES)
    seeds = np.random.SeedSequence(int(seed)).generate_state(n_routes * int(per_route), dtype=np.uint32)
    env = gym.make(ENV_ID, max_episode_steps=int(max_steps), **maze3_env_kwargs())
    episodes: list[Episode] = []
    try:
        for route in range(n_routes):
            expert = WaypointExpert(np.array([route]))
            for k in range(int(per_route)):
                ep_seed = int(seeds[route * int(per_route) + k])
                obs, info = env.reset(seed=ep_seed)
                expert.reset(np.array([True]))
                frames = [obs]
                acts, rews, terms, truncs = [], [], [], []
                success = False
                while True:
                    state = np.asarray(obs["observation"], dtype=np.float64)
                    action = expert(state[None, :2], state[None, 2:4])[0]
                    obs, reward, terminated, truncated, info = env.step(action)
                    frames.append(obs)
                    acts.append(action)
                    rews.append(float(reward))
                    terms.append(bool(terminated))
                    truncs.append(bool(truncated))
                    success = bool(info.get("success", False))
                    if terminated or truncated:
                        break
                episodes.append(Episode(
                    observations={key: np.stack([f[key] for f in frames]) for key in frames[0]},
                    actions=np.stack(acts),
                    rewards=np.asarray(rews),
                    terminations=np.asarray(terms),
                    truncations=np.asarray(truncs),
                    seed=ep_seed,
                    mode=route,
                    success=success,
                ))
    finally:
        env.close()
    return episodes
