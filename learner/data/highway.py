"""Driving styles on highway-env: the environment's configuration, a scripted expert per style, and
the statistics that tell the styles apart.

**The environment** (:func:`env_kwargs`): ``highway-v0``'s road and traffic with 3 lanes and 10
other vehicles, one decision per simulation step at 5 Hz, 40-step episodes (8 s), the ego off
the road ends the episode as a crash does. The observation is Kinematics: the ego and the 4
nearest vehicles ahead, each (x, y, vx, vy); the ego's row is absolute, the others relative to
the ego, all mapped to [-1, 1] (x by +-200 m, y by +-12 m, speeds by +-80 m/s) and clipped.
Flattened in C order: 20 values, the ego's first. The action is ContinuousAction: acceleration
and steering, each in [-1, 1] (+-5 m/s^2, +-45 degrees).

**The expert** (:class:`StyleExpert`) drives the ego with highway-env's own decision models,
IDM for the speed and MOBIL for lane changes, with the constants of one style (:data:`STYLES`).
At every step it builds a stand-in ``IDMVehicle`` of the style at the ego's state, puts it in
the ego's place on the road while it decides (so that the ego is not its own neighbour), and
maps the decided acceleration and steering to the normalised action. The ego stays a plain
``Vehicle`` for the traffic, and the expert draws no random numbers, so an episode is fixed by
its reset seed and its actions: replayed open loop in a stock ``highway-v0`` it is the same.

**Style statistics** (:func:`episode_stats`) come from the observations alone, so that the same
code scores demonstrations and the policy's rollouts: mean forward speed, lane changes, mean
time headway to the vehicle ahead in the ego's lane. An episode that ends before its time limit
crashed or left the road.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from common.demos import DemoFileError, frozen_copy
from common.highway_obs import (FEATURES, KINEMATICS_DIM, LANE_WIDTH, OBSERVED, V_RANGE, X_RANGE, Y_RANGE,  # noqa: F401
                                leader, with_lane_features, with_leader_features)

ENV_MODULE = "common.highway"
ENV_ID = "mmgail/highway-fast-v0"
LEADER_ENV_ID = "mmgail/highway-leader-v0"
LANES_ENV_ID = "mmgail/highway-lanes-v0"
"""The ids that :mod:`common.highway` registers: the observation alone, with the features of the
car ahead appended, and with those of the lanes beside too (:mod:`common.highway_obs`)."""
EXTRA = "highway"
POLICY_HZ = 5
DURATION_S = 8
MAX_STEPS = POLICY_HZ * DURATION_S
LANES = 3
VEHICLES = 10
ACC_RANGE, STEER_RANGE = 5.0, math.pi / 4
"""What ContinuousAction maps [-1, 1] to: m/s^2 and rad."""
STAT_NAMES = ("speed", "lane_changes", "headway")
STAT_UNITS = ("m/s", "per episode", "s")


def env_kwargs() -> dict:
    """The keyword arguments of ``gymnasium.make`` (JSON data)."""
    return {"config": {"lanes_count": LANES, "vehicles_count": VEHICLES, "policy_frequency": POLICY_HZ,
                       "simulation_frequency": POLICY_HZ, "duration": DURATION_S, "offroad_terminal": True,
                       "observation": {"type": "Kinematics", "vehicles_count": OBSERVED, "features": list(FEATURES)},
                       "action": {"type": "ContinuousAction"}}}


@dataclass(frozen=True)
class Style:
    """One driving style: highway-env ``IDMVehicle`` constants and the speed it aims for."""
    name: str
    target_speed: float
    time_wanted: float
    distance_wanted: float
    comfort_acc_max: float
    comfort_acc_min: float
    politeness: float
    min_acc_gain: float
    max_braking_imposed: float
    lane_change_delay: float
    lane_changes: bool

    def constants(self) -> dict:
        return {"TIME_WANTED": self.time_wanted, "DISTANCE_WANTED": self.distance_wanted,
                "COMFORT_ACC_MAX": self.comfort_acc_max, "COMFORT_ACC_MIN": self.comfort_acc_min,
                "POLITENESS": self.politeness, "LANE_CHANGE_MIN_ACC_GAIN": self.min_acc_gain,
                "LANE_CHANGE_MAX_BRAKING_IMPOSED": self.max_braking_imposed,
                "LANE_CHANGE_DELAY": self.lane_change_delay}


STYLES = (
    Style("aggressive", 30.0, 0.6, 6.0, 4.0, -6.0, 0.0, 0.05, 4.0, 0.4, True),
    Style("polite", 25.0, 1.5, 10.0, 2.0, -4.0, 1.0, 1.5, 0.5, 2.0, True),
    Style("cautious", 18.0, 2.5, 15.0, 1.0, -3.0, 0.5, 0.2, 1.0, 1.0, False),
)
STYLE_NAMES = tuple(s.name for s in STYLES)


def _highway():
    try:
        import gymnasium

        import common.highway  # noqa: F401  (registers the environment id)
        from highway_env.vehicle.behavior import IDMVehicle
    except ModuleNotFoundError as exc:
        raise DemoFileError(f"the highway task needs the package {exc.name!r}: pip install 'mmgail[{EXTRA}]'") from None
    return gymnasium, IDMVehicle


class StyleExpert:
    """Decides the ego's action with IDM and MOBIL under one :class:`Style` (see the module
    docstring). Call :meth:`reset` after every ``env.reset``."""

    def __init__(self, style: Style):
        _, IDMVehicle = _highway()
        self.style = style
        self._cls = type(f"Style_{style.name}", (IDMVehicle,), style.constants())
        self._target = None
        self._timer = 0.0

    def reset(self, env) -> None:
        ego = env.unwrapped.vehicle
        self._target = ego.lane_index
        self._timer = float((np.sum(ego.position) * np.pi) % self.style.lane_change_delay)

    def __call__(self, env) -> np.ndarray:
        ego = env.unwrapped.vehicle
        road = ego.road
        me = self._cls(road, ego.position.copy(), heading=ego.heading, speed=ego.speed,
                       target_lane_index=self._target, target_speed=self.style.target_speed,
                       enable_lane_change=self.style.lane_changes, timer=self._timer)
        me.timer = self._timer                       # the constructor treats 0.0 as "none given"
        i = next(k for k, v in enumerate(road.vehicles) if v is ego)
        road.vehicles[i] = me
        try:
            me.follow_road()
            if me.enable_lane_change:
                me.change_lane_policy()
            steering = float(np.clip(me.steering_control(me.target_lane_index),
                                     -me.MAX_STEERING_ANGLE, me.MAX_STEERING_ANGLE))
            front, rear = road.neighbour_vehicles(me, me.lane_index)
            acc = me.acceleration(ego_vehicle=me, front_vehicle=front, rear_vehicle=rear)
            if me.lane_index != me.target_lane_index:
                front, rear = road.neighbour_vehicles(me, me.target_lane_index)
                acc = min(acc, me.acceleration(ego_vehicle=me, front_vehicle=front, rear_vehicle=rear))
            acc = float(np.clip(acc, -me.ACC_MAX, me.ACC_MAX))
        finally:
            road.vehicles[i] = ego
        self._target = me.target_lane_index
        self._timer = me.timer + 1.0 / POLICY_HZ     # IDMVehicle.step adds dt at every simulation step
        return np.clip(np.array([acc / ACC_RANGE, steering / STEER_RANGE]), -1.0, 1.0)


@dataclass(frozen=True, eq=False)
class Episode:
    """One recorded episode (arrays copied and read-only)."""
    observations: np.ndarray     # (T + 1, OBSERVED, 4) as the environment returned them
    actions: np.ndarray          # (T, 2)
    rewards: np.ndarray          # (T,)
    terminations: np.ndarray     # (T,) bool
    truncations: np.ndarray      # (T,) bool
    seed: int
    mode: int                    # the style index
    crashed: bool

    def __post_init__(self) -> None:
        acts = np.asarray(self.actions)
        if acts.ndim != 2 or acts.shape[0] < 1:
            raise ValueError(f"Episode.actions must have shape (T, 2) with T >= 1, got {acts.shape}")
        T = acts.shape[0]
        obs = np.asarray(self.observations)
        if obs.shape[0] != T + 1:
            raise ValueError(f"Episode.observations must have T + 1 = {T + 1} rows, got shape {obs.shape}")
        object.__setattr__(self, "observations", frozen_copy(obs, np.float64))
        object.__setattr__(self, "actions", frozen_copy(acts, np.float64))
        for name, dtype in (("rewards", np.float64), ("terminations", bool), ("truncations", bool)):
            object.__setattr__(self, name, frozen_copy(np.asarray(getattr(self, name)), dtype))
        for name in ("seed", "mode"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise ValueError(f"Episode.{name} must be an int, got {v!r}")
            object.__setattr__(self, name, int(v))
        object.__setattr__(self, "crashed", bool(self.crashed))

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


def make_env(max_steps: int = MAX_STEPS):
    gymnasium, _ = _highway()
    return gymnasium.make(ENV_ID, max_episode_steps=int(max_steps), **env_kwargs())


def record(per_style: int, seed: int, max_steps: int = MAX_STEPS, styles=STYLES,
           steer_noise: float = 0.0) -> list[Episode]:
    """``per_style`` episodes of each style's expert, one environment, in style order. Episode k
    is reset with the k-th seed of ``np.random.SeedSequence(seed)``.

    ``steer_noise`` > 0 jitters the steering: at every step the action the ego executes is the
    expert's with N(0, steer_noise^2) added to its normalised steering (clipped to [-1, 1]), drawn
    from a generator seeded by the episode's reset seed, and the executed action is what is
    recorded (so an episode still replays open loop). The expert decides from the state the
    jitter led to, so the demonstrations show it steering back to its lane's centre; the noise
    is independent of the state, so the recorded action's mean at a state is still the expert's.
    """
    for name, v, lo in (("per_style", per_style, 1), ("seed", seed, 0), ("max_steps", max_steps, 1)):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    if isinstance(steer_noise, bool) or not isinstance(steer_noise, numbers.Real) or not 0 <= steer_noise <= 1:
        raise ValueError(f"steer_noise must be a number in [0, 1], got {steer_noise!r}")
    seeds = np.random.SeedSequence(int(seed)).generate_state(len(styles) * int(per_style), dtype=np.uint32)
    env = make_env(max_steps)
    out = []
    try:
        for m, style in enumerate(styles):
            expert = StyleExpert(style)
            for k in range(int(per_style)):
                ep_seed = int(seeds[m * int(per_style) + k])
                obs, _ = env.reset(seed=ep_seed)
                expert.reset(env)
                jitter = np.random.default_rng(ep_seed)
                frames, acts, rews, terms, truncs = [obs], [], [], [], []
                while True:
                    action = expert(env)
                    if steer_noise > 0:
                        action[1] = np.clip(action[1] + steer_noise * jitter.standard_normal(), -1.0, 1.0)
                    obs, r, term, trunc, info = env.step(action.astype(np.float32))
                    frames.append(obs)
                    acts.append(action)
                    rews.append(float(r))
                    terms.append(bool(term))
                    truncs.append(bool(trunc) and not bool(term))
                    if term or trunc:
                        break
                out.append(Episode(observations=np.stack(frames), actions=np.stack(acts), rewards=rews,
                                   terminations=terms, truncations=truncs, seed=ep_seed, mode=m,
                                   crashed=bool(info.get("crashed", False)) or bool(term)))
    finally:
        env.close()
    return out


# ---------------------------------------------------------------------------------------------
# statistics of an episode, from its observations
# ---------------------------------------------------------------------------------------------


def ego_lane(flat_obs: np.ndarray) -> np.ndarray:
    """The ego's lane index (0 = the leftmost) at each step, from the observation's y."""
    y = np.asarray(flat_obs)[..., 1] * Y_RANGE
    return np.rint(y / LANE_WIDTH).astype(np.int64)


def positions(flat_obs: np.ndarray) -> np.ndarray:
    """(T + 1, 2): the ego's distance along the road from where the episode started (dead-reckoned
    from its observed speed, one step of 1/5 s at a time) and its lateral position, in metres."""
    o = np.asarray(flat_obs, dtype=np.float64)
    vx = o[:, 2] * V_RANGE
    x = np.concatenate([[0.0], np.cumsum(vx[:-1]) / POLICY_HZ])
    return np.stack([x, o[:, 1] * Y_RANGE], axis=1)


def episode_stats(flat_obs: np.ndarray) -> np.ndarray:
    """(speed m/s, lane changes, headway s) of one episode's flat observations (T + 1, >= 20; the
    first 20 columns are read).

    - speed: the mean of the ego's vx over the episode's observations;
    - lane changes: how often the ego's lane (:func:`ego_lane`) differs from the step before;
    - headway: the mean, over the steps where an observed vehicle is ahead in the ego's lane
      (|dy| < 2 m, dx > 0), of the distance to the nearest such vehicle over the ego's speed;
      NaN if no step has one (the car ahead: :func:`common.highway_obs.leader`).
    """
    o = np.asarray(flat_obs, dtype=np.float64).reshape(len(flat_obs), -1)
    gap, _, ego_vx = leader(o)
    lanes = ego_lane(o)
    ok = np.isfinite(gap) & (ego_vx > 1.0)
    headway = float(np.mean(gap[ok] / ego_vx[ok])) if ok.any() else float("nan")
    return np.array([float(ego_vx.mean()), float(np.count_nonzero(np.diff(lanes))), headway])
