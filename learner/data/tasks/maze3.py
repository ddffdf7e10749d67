"""Task ``maze3``: PointMaze (MuJoCo, gymnasium-robotics) on a 7x7 map whose start and goal cells
share a row with two wall blocks between them, so that three corridors lead from one to the
other: over the top, through the middle, along the bottom. The expert is a waypoint follower
through one corridor's cell centres (``learner/data/maze.py``); its route is each
demonstration's mode label, for evaluation only.

- The observation is PointMaze's Dict flattened in key order: achieved_goal (2), desired_goal (2),
  observation (x, y, vx, vy); the position is x, y (columns 4, 5), in the environment's own
  coordinates (the start cell's centre is (-2, 0), the goal's (2, 0)).
- The demonstrations are recorded when the run starts (``demos_per_mode`` episodes a route from
  ``demo_seed``; the held-out set, about ``eval_trajectories``, from ``heldout_seed``), or read
  from ``demos`` (e.g. a Minari dataset that ``mmgail demos --env maze3`` wrote).
- Evaluation reports each prior sample's route (from the cells it passes), success (it reaches
  the goal before the time limit, PointMaze's ``info["success"]``), precision (its path within
  :data:`PATH_TOLERANCE` of some held-out demonstration's path), R-MSE of the positions, and the
  share per route.
"""

from __future__ import annotations

import math

import numpy as np

from common.config import ConfigError, TrainConfig
from learner.data import maze
from learner.data.task import Task
from learner.data.tasks import gym as gym_task

NAME = "maze3"
MODE_NAMES = maze.ROUTE_NAMES
TIME_LIMIT = 300
"""Steps an episode may take (the expert needs 75-90 through the middle, 160-180 around)."""
PATH_TOLERANCE = 0.25
"""Largest symmetric mean nearest-point distance (in cells; a corridor is one cell wide) between
a precise sample's path and some held-out demonstration's path."""
POSITION_COLUMNS = (4, 5)
EXPERTS = ("waypoint",)


def spec(max_steps: int = TIME_LIMIT):
    return gym_task.probe(NAME, maze.ENV_ID, maze.maze3_env_kwargs(), max_steps, position_columns=POSITION_COLUMNS)


def record_episodes(per_route: int, seed: int, max_steps: int = TIME_LIMIT, expert: str = "waypoint"):
    """``per_route`` episodes of the ``expert`` through each route (:class:`learner.data.maze.Episode`)."""
    if expert not in EXPERTS:
        raise ConfigError(f"--expert {expert!r}: {NAME} has the experts {', '.join(EXPERTS)}")
    return maze.record_maze3(per_route, seed, max_steps)


def record(per_route: int, seed: int, max_steps: int = TIME_LIMIT, expert: str = "waypoint") -> gym_task.Recorded:
    """``per_route`` expert episodes of each route, flattened as the environment's observations."""
    return from_episodes(record_episodes(per_route, seed, max_steps, expert),
                         f"recorded:{NAME}:seed={seed}:per_route={per_route}")


def from_episodes(episodes, source: str) -> gym_task.Recorded:
    keys = sorted(episodes[0].observations)
    obs = tuple(np.concatenate([ep.observations[k].reshape(ep.length + 1, -1) for k in keys], axis=1)
                for ep in episodes)
    return gym_task.Recorded(observations=obs, actions=tuple(ep.actions for ep in episodes),
                             modes=np.array([ep.mode for ep in episodes], dtype=np.int64), mode_names=MODE_NAMES,
                             source=source, seeds=np.array([ep.seed for ep in episodes], dtype=np.int64))


def draw_background(ax) -> None:
    """The maze's walls as grey cells, in the environment's coordinates."""
    from matplotlib.patches import Rectangle
    for r, row in enumerate(maze.MAZE3_MAP):
        for c, cell in enumerate(row):
            if cell == 1:
                x, y = maze.cell_center(r, c)
                ax.add_patch(Rectangle((x - 0.5, y - 0.5), 1.0, 1.0, color="0.8", zorder=0))
    for cell, mark in ((maze.START_CELL, "start"), (maze.GOAL_CELL, "goal")):
        x, y = maze.cell_center(*cell)
        ax.annotate(mark, (x, y - 0.42), ha="center", fontsize=7, color="0.3")
    n = len(maze.MAZE3_MAP)
    ax.set_xlim(-n / 2, n / 2)
    ax.set_ylim(-n / 2, n / 2)
    ax.set_aspect("equal")


INFO = gym_task.GymTaskInfo(label=maze.route_of, mode_names=MODE_NAMES, path_tolerance=PATH_TOLERANCE,
                            draw_background=draw_background, position_label="x, y")


def run_name(cfg: TrainConfig) -> str:
    return NAME


def load(cfg: TrainConfig, run_dir=None, *, log=print, must_have_manifold: bool = False) -> Task:
    max_steps = cfg.max_steps or TIME_LIMIT
    s = spec(max_steps)
    if cfg.demos:
        rec = gym_task.read_demos(cfg.demos, min_length=cfg.window)
        return gym_task.build_gym_task(cfg, s, rec, None, info=INFO)
    if cfg.heldout_seed == cfg.demo_seed:
        raise ConfigError("heldout_seed must differ from demo_seed (the held-out set would equal training data)")
    log(f"{NAME}: recording {cfg.demos_per_mode} waypoint-expert episodes per route (demo_seed {cfg.demo_seed}) "
        "and the held-out set")
    train = record(cfg.demos_per_mode, cfg.demo_seed, max_steps)
    held = record(max(1, math.ceil(cfg.eval_trajectories / len(MODE_NAMES))), cfg.heldout_seed, max_steps)
    return gym_task.build_gym_task(cfg, s, train, held, info=INFO)
