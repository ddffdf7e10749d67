"""Task ``highway-styles``: three unlabeled driving styles in highway-env traffic (3 lanes, 10
other cars, 40 steps at 5 Hz), learned from demonstrations and generated from the latent code.

- The environment is ``mmgail/highway-fast-v0`` (:mod:`common.highway`: ``highway-v0`` with a
  numpy Kinematics observation equal to the stock one), configured by
  :func:`learner.data.highway.env_kwargs`. Observation: the ego and the 4 nearest cars ahead,
  (x, y, vx, vy) each, 20 values, and with ``leader_features`` (the default) the car ahead's gap,
  closing speed and time headway after them (``mmgail/highway-leader-v0``,
  :mod:`common.highway_obs`), and with ``lane_features`` the lanes beside the ego's
  (``mmgail/highway-lanes-v0``); action: acceleration and steering in [-1, 1].
- The demonstrations are recorded when the run starts by the IDM + MOBIL expert of each style
  (``demos_per_mode`` episodes a style from ``demo_seed``; the held-out set from
  ``heldout_seed``), or read from ``demos`` (a Minari dataset that ``mmgail demos --env
  highway-styles`` wrote: each episode's style is in its metadata, for evaluation only).
- Evaluation judges each rollout by its driving statistics (:func:`judge`): mean speed, lane
  changes, time headway; its style is the nearest in the held-out demonstrations' statistics
  standardised per style; it is precise when it neither crashed nor left the road and each
  statistic lies within the 5th-95th percentiles of its style's held-out demonstrations. The
  crash rate is the share of rollouts that ended before the time limit. Positions (S-MSE, R-MSE,
  figures) are the ego's distance along the road, dead-reckoned from its speed, and its lateral
  position, in metres.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np

from common.config import ConfigError, TrainConfig
from common.demos import DemoFileError
from learner.data import highway
from learner.data.task import Task
from learner.data.tasks import gym as gym_task

NAME = "highway-styles"
MODE_NAMES = highway.STYLE_NAMES
STEER_NOISE = {"idm-mobil": 0.0, "idm-mobil-jitter": 0.1}
"""Each expert's steering jitter (:func:`learner.data.highway.record`); the first is the task's
own. With the jitter of 0.1 (2.25 degrees a step) the ego wanders 0.25-0.5 m off its lane's
centre and is steered back, with no crash, lane change or style statistic changed in 20
episodes a style; trained on, it did not teach the policy to keep its lane
(docs/highway_2026-12-17.md, 2026-12-21), so it is not the default."""
EXPERTS = tuple(STEER_NOISE)
PERCENTILES = (5.0, 95.0)
"""A precise rollout's statistics lie within these percentiles of its style's held-out demonstrations."""
ENV_ALONE_ACTIONS = "policy"
"""``mmgail bench e2e``'s environment-alone rate drives with the untrained policy (as an actor's
first rollouts do), so that its episodes end as the actors' do: random steering leaves the road
within a few steps (resets would dominate), and zero actions never crash or leave the road."""
SD_FLOOR = 0.1
"""Per-style standard deviations are floored at this share of the statistic's sd over all styles
(the cautious style never changes lane: its sd of lane changes is 0) ..."""
SD_MIN = (0.1, 0.1, 0.05)
"""... and at these values (m/s, lane changes, s), where a statistic is the same in every
demonstration."""


def spec(max_steps: int = highway.MAX_STEPS, leader_features: bool = False, lane_features: bool = False):
    """The environment's spec: the stock observation (20 values), with the features of the car
    ahead appended (23; ``leader_features``), and with those of the lanes beside too (29;
    ``lane_features``, which needs ``leader_features``)."""
    if lane_features and not leader_features:
        raise ConfigError("lane_features=True needs leader_features=True (its columns follow the car ahead's)")
    env_id = (highway.LANES_ENV_ID if lane_features else highway.LEADER_ENV_ID) if leader_features else highway.ENV_ID
    return gym_task.probe(NAME, env_id, highway.env_kwargs(), max_steps, module=highway.ENV_MODULE,
                          extra=highway.EXTRA)


def observed(rec: gym_task.Recorded, leader_features: bool, lane_features: bool = False) -> gym_task.Recorded:
    """Demonstrations as the environment of :func:`spec` observes them: recorded and written in the
    stock layout, with the leader (and lane) features appended where the task's environment
    appends them."""
    if not leader_features:
        return rec
    width = {o.shape[1] for o in rec.observations}
    if width != {highway.KINEMATICS_DIM}:
        raise DemoFileError(f"{rec.source}: {NAME} demonstrations have {highway.KINEMATICS_DIM} observation values "
                            f"a step (5 vehicles x (x, y, vx, vy)), got {sorted(width)}")
    add = highway.with_lane_features if lane_features else highway.with_leader_features
    return dataclasses.replace(rec, observations=tuple(add(o) for o in rec.observations))


def record_episodes(per_mode: int, seed: int, max_steps: int = highway.MAX_STEPS, expert: str = EXPERTS[0]):
    if expert not in EXPERTS:
        raise ConfigError(f"--expert {expert!r}: {NAME} has the experts {', '.join(EXPERTS)}")
    return highway.record(per_mode, seed, max_steps, steer_noise=STEER_NOISE[expert])


def from_episodes(episodes, source: str) -> gym_task.Recorded:
    return gym_task.Recorded(observations=tuple(ep.observations.reshape(ep.length + 1, -1) for ep in episodes),
                             actions=tuple(ep.actions for ep in episodes),
                             modes=np.array([ep.mode for ep in episodes], dtype=np.int64), mode_names=MODE_NAMES,
                             source=source, seeds=np.array([ep.seed for ep in episodes], dtype=np.int64))


def record(per_mode: int, seed: int, max_steps: int = highway.MAX_STEPS, expert: str = EXPERTS[0]) -> gym_task.Recorded:
    which = "" if expert == EXPERTS[0] else f":expert={expert}"
    return from_episodes(record_episodes(per_mode, seed, max_steps, expert),
                         f"recorded:{NAME}:seed={seed}:per_style={per_mode}{which}")


# ---------------------------------------------------------------------------------------------
# evaluation
# ---------------------------------------------------------------------------------------------


def style_reference(heldout) -> dict:
    """Per style (index): the mean, floored sd and 5th/95th percentiles of the held-out
    demonstrations' statistics (NaN where a style has no finite value of one)."""
    if heldout.modes is None:
        raise DemoFileError(f"{NAME}: the held-out demonstrations have no style labels; the evaluation needs them")
    ref = np.array([highway.episode_stats(o) for o in heldout.observations])
    floor = np.maximum(SD_FLOOR * np.nanstd(ref, axis=0), SD_MIN)
    out = {}
    for k in np.unique(heldout.modes):
        r = ref[heldout.modes == k]
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out[int(k)] = {"mean": np.nanmean(r, axis=0), "sd": np.maximum(np.nanstd(r, axis=0), floor),
                           "low": np.nanpercentile(r, PERCENTILES[0], axis=0),
                           "high": np.nanpercentile(r, PERCENTILES[1], axis=0), "n": int(len(r))}
    return out


def judge(observations, ended, heldout) -> gym_task.Judgement:
    """Style, precision and crash of each rollout (see the module docstring)."""
    ref = style_reference(heldout)
    styles = sorted(ref)
    S = np.array([highway.episode_stats(o) for o in observations]).reshape(-1, len(highway.STAT_NAMES))
    ended = np.asarray(ended, dtype=bool)
    d2 = np.full((len(S), len(styles)), np.inf)
    for c, k in enumerate(styles):
        z = (S - ref[k]["mean"]) / ref[k]["sd"]
        d2[:, c] = np.nansum(np.where(np.isfinite(z), z * z, np.nan), axis=1)
    near = np.argmin(d2, axis=1)
    labels = np.array([styles[c] for c in near], dtype=np.int64)
    inside = np.ones(len(S), dtype=bool)
    for i, k in enumerate(labels):
        lo, hi, s = ref[int(k)]["low"], ref[int(k)]["high"], S[i]
        check = np.isfinite(s) & np.isfinite(lo)
        inside[i] = bool(np.all((s[check] >= lo[check]) & (s[check] <= hi[check])))
    precise = inside & ~ended
    per_style = {}
    for k in styles:
        mine = S[labels == k]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            per_style[MODE_NAMES[k]] = {
                "demonstrations": dict(zip(highway.STAT_NAMES, _round(ref[k]["mean"]))),
                "samples": dict(zip(highway.STAT_NAMES, _round(np.nanmean(mine, axis=0)))) if len(mine) else None,
                "crash_rate": float(ended[labels == k].mean()) if len(mine) else None}
    rule = (f"no crash, no leaving the road, and speed, lane changes and headway each within the "
            f"{PERCENTILES[0]:g}th-{PERCENTILES[1]:g}th percentiles of the nearest style's held-out demonstrations")
    extra = {"crash_rate": float(ended.mean()), "style_statistics": per_style,
             "statistics_units": dict(zip(highway.STAT_NAMES, highway.STAT_UNITS)),
             "sample_statistics": [_round(s) for s in S]}
    return gym_task.Judgement(labels=labels, precise=precise, distance=np.sqrt(d2[np.arange(len(S)), near]),
                              rule=rule, extra=extra, success=~ended)


def _round(v) -> list:
    return [None if not math.isfinite(float(x)) else round(float(x), 4) for x in v]


def draw_lanes(ax) -> None:
    for k in range(highway.LANES + 1):
        ax.axhline((k - 0.5) * highway.LANE_WIDTH, color="0.75", lw=0.8, ls="-" if k in (0, highway.LANES) else "--",
                   zorder=0)
    ax.set_ylim((highway.LANES - 0.5) * highway.LANE_WIDTH + 1, -0.5 * highway.LANE_WIDTH - 1)   # lane 0 on top


def _save(fig, path) -> None:
    import matplotlib.pyplot as plt

    from common.atomic import atomic_write
    try:
        atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=120, bbox_inches="tight"))
    finally:
        plt.close(fig)


def figures(out, episodes, labels, names, title, stem: str = "fig_highway") -> list:
    """Two figures of rollouts: the ego's lateral position and speed over time, coloured by style;
    and a top-down strip of up to 8 episodes (the ego's path, the observed cars every 5 steps)."""
    from pathlib import Path

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    colour = plt.get_cmap("tab10")
    out = Path(out)
    labels = np.full(len(episodes), -1) if labels is None else np.asarray(labels)
    names = list(names or MODE_NAMES)

    def col(m):
        return colour(int(m) % 10) if m >= 0 else "0.4"
    paths = [out / f"{stem}_lane_speed.png", out / f"{stem}_strip.png"]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for o, m in zip(episodes, labels):
        o = np.asarray(o)
        t = np.arange(len(o)) / highway.POLICY_HZ
        a1.plot(t, o[:, 1] * highway.Y_RANGE, color=col(m), lw=0.8, alpha=0.6)
        a2.plot(t, o[:, 2] * highway.V_RANGE, color=col(m), lw=0.8, alpha=0.6)
    draw_lanes(a1)
    a1.set_ylabel("lateral position (m)")
    a2.set_ylabel("speed (m/s)")
    a2.set_xlabel("time (s)")
    a1.legend(handles=[Line2D([], [], color=col(k), label=f"{n} ({int(np.sum(labels == k))})")
                       for k, n in enumerate(names)], fontsize=7, loc="upper right")
    a1.set_title(title, fontsize=9)
    _save(fig, paths[0])
    show = list(range(min(8, len(episodes))))
    fig, axes = plt.subplots(max(1, len(show)), 1, figsize=(9, 1.1 * max(1, len(show)) + 0.6), squeeze=False)
    for row, i in enumerate(show):
        ax = axes[row, 0]
        o = np.asarray(episodes[i])
        pos = highway.positions(o)
        m = int(labels[i])
        ax.plot(pos[:, 0], pos[:, 1], color=col(m), lw=1.6)
        cars = o[:, :highway.KINEMATICS_DIM].reshape(len(o), highway.OBSERVED, len(highway.FEATURES))
        for t in range(0, len(o), 5):
            for v in cars[t, 1:]:
                if np.any(v != 0):
                    ax.plot(pos[t, 0] + v[0] * highway.X_RANGE, pos[t, 1] + v[1] * highway.Y_RANGE, "s",
                            color="0.55", ms=2.5, alpha=0.3 + 0.7 * t / len(o))
        draw_lanes(ax)
        ax.set_yticks([])
        ax.set_ylabel(names[m] if m >= 0 else "none", fontsize=7)
    axes[-1, 0].set_xlabel("distance along the road from the ego's start (m); grey: observed cars every 1 s")
    axes[0, 0].set_title(title, fontsize=9)
    _save(fig, paths[1])
    return paths


INFO = gym_task.GymTaskInfo(mode_names=MODE_NAMES, positions=highway.positions, judge=judge, figures=figures,
                            draw_background=draw_lanes, position_label="distance along the road, lateral (m)")


def run_name(cfg: TrainConfig) -> str:
    return NAME


def load(cfg: TrainConfig, run_dir=None, *, log=print, must_have_manifold: bool = False) -> Task:
    lead, lanes = cfg.leader_features, cfg.lane_features
    s = spec(cfg.max_steps or highway.MAX_STEPS, lead, lanes)
    if cfg.demos:
        rec = gym_task.read_demos(cfg.demos, min_length=cfg.window)
        if rec.modes is None:
            raise DemoFileError(f"{rec.source}: {NAME} needs each episode's style in the dataset's metadata "
                                "(mmgail demos --env highway-styles writes it); train on it with --env gym instead")
        return gym_task.build_gym_task(cfg, s, observed(rec, lead, lanes), None, info=INFO)
    if cfg.heldout_seed == cfg.demo_seed:
        raise ConfigError("heldout_seed must differ from demo_seed (the held-out set would equal training data)")
    log(f"{NAME}: recording {cfg.demos_per_mode} expert episodes per style (demo_seed {cfg.demo_seed}) "
        "and the held-out set")
    train = observed(record(cfg.demos_per_mode, cfg.demo_seed, s.max_steps), lead, lanes)
    held = observed(record(max(1, math.ceil(cfg.eval_trajectories / len(MODE_NAMES))), cfg.heldout_seed,
                           s.max_steps), lead, lanes)
    info = dataclasses.replace(INFO, expert=lambda per_mode, seed: observed(record(per_mode, seed, s.max_steps),
                                                                          lead, lanes))
    return gym_task.build_gym_task(cfg, s, train, held, info=info)
