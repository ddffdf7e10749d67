"""highway-env's ``highway-v0`` with a numpy Kinematics observation, as a Gymnasium id that the
learner and every actor can build: ``mmgail/highway-fast-v0`` (registered when this module is
imported; a :class:`common.gym_env.GymSpec` names this module as its ``register``).

highway-env's own Kinematics observation builds pandas DataFrames at every step (3-5 ms on the
project's machine, most of a step's cost with 10 vehicles). :class:`FastKinematics` computes the
same array with numpy: the same vehicles (``Road.close_objects_to``), the same relative
coordinates, the same normalisation (``utils.lmap`` of the same ranges, in float64, then the clip
and the cast to float32), the same zero rows for missing vehicles. ``tests/test_highway.py``
checks it equal to the stock observation, bit for bit, step by step over whole episodes. The
environment is ``HighwayEnv`` otherwise unchanged: same road, traffic, dynamics and random draws,
so an episode replayed from its seed and actions in a stock ``highway-v0`` is the same episode.

``highway_env`` is imported only here, and only where a highway task is used (a GymSpec imports
this module before it makes the environment; a missing package is a one-line error there that
names the extra).
"""

from __future__ import annotations

import gymnasium
import numpy as np
from highway_env import utils as _hw_utils
from highway_env.envs.common.observation import KinematicObservation
from highway_env.envs.highway_env import HighwayEnv
from highway_env.road.lane import AbstractLane
from highway_env.vehicle.kinematics import Vehicle

from common.highway_obs import (CLOSING_SCALE, KINEMATICS_DIM, LANE_NAMES, LEADER_NAMES, V_RANGE, with_lane_features,
                                with_leader_features)

ENV_ID = "mmgail/highway-fast-v0"
LEADER_ENV_ID = "mmgail/highway-leader-v0"
LANES_ENV_ID = "mmgail/highway-lanes-v0"


class FastKinematics(KinematicObservation):
    """``KinematicObservation.observe`` without pandas (same values; see the module docstring).
    Supports the options the stock class has except ``order = "shuffled"`` and features other
    than presence, x, y, vx, vy, which fall back to the stock code."""

    _FAST_FEATURES = ("presence", "x", "y", "vx", "vy")

    def observe(self) -> np.ndarray:
        if not self.env.road:
            return np.zeros(self.space().shape)
        if self.order != "sorted" or any(f not in self._FAST_FEATURES for f in self.features):
            return super().observe()
        ego = self.observer_vehicle
        close = self.env.road.close_objects_to(ego, self.env.PERCEPTION_DISTANCE, count=self.vehicles_count - 1,
                                               see_behind=self.see_behind, sort=True,
                                               vehicles_only=not self.include_obstacles)
        vehicles = [ego] + (list(close[-self.vehicles_count + 1:]) if close else [])
        # columns presence, x, y, vx, vy; the others relative to the ego (float64, as the stock code)
        table = np.ones((len(vehicles), 5), dtype=np.float64)
        for i, v in enumerate(vehicles):
            table[i, 1:3] = v.position
            table[i, 3:5] = v.velocity
        if not self.absolute:
            table[1:, 1:] -= table[0, 1:]
        obs = table[:, [self._FAST_FEATURES.index(f) for f in self.features]]
        if self.normalize:
            self._normalize(obs)
        if len(obs) < self.vehicles_count:
            obs = np.concatenate([obs, np.zeros((self.vehicles_count - len(obs), len(self.features)))])
        return obs.astype(np.float32)     # the stock space's dtype

    def _normalize(self, obs: np.ndarray) -> None:
        if not self.features_range:        # the stock ranges: +-5 and +-2 maximum speeds, the road's width
            lanes = len(self.env.road.network.all_side_lanes(self.observer_vehicle.lane_index))
            top, width = Vehicle.MAX_SPEED, AbstractLane.DEFAULT_WIDTH
            self.features_range = {"x": [-5.0 * top, 5.0 * top], "y": [-width * lanes, width * lanes],
                                   "vx": [-2 * top, 2 * top], "vy": [-2 * top, 2 * top]}
        for j, feature in enumerate(self.features):
            if feature in self.features_range:
                lo, hi = self.features_range[feature]
                obs[:, j] = _hw_utils.lmap(obs[:, j], [lo, hi], [-1, 1])
                if self.clip:
                    obs[:, j] = np.clip(obs[:, j], -1, 1)


class HighwayFastEnv(HighwayEnv):
    """``HighwayEnv`` whose Kinematics observation is :class:`FastKinematics`."""

    def define_spaces(self) -> None:
        super().define_spaces()
        if type(self.observation_type) is KinematicObservation:
            self.observation_type.__class__ = FastKinematics


class LeaderFeatures(gymnasium.ObservationWrapper):
    """The flat Kinematics observation (20 values) with the three features of the car ahead in the
    ego's lane appended (:func:`common.highway_obs.with_leader_features`): a Box of 23 float32;
    with ``lanes``, also the six features of the lanes beside it
    (:func:`common.highway_obs.with_lane_features`): 29."""

    def __init__(self, env, lanes: bool = False):
        super().__init__(env)
        space = env.observation_space
        env_id = LANES_ENV_ID if lanes else LEADER_ENV_ID
        if int(np.prod(space.shape)) != KINEMATICS_DIM:
            raise ValueError(f"{env_id} needs a Kinematics observation of {KINEMATICS_DIM} values "
                             f"(5 vehicles x (x, y, vx, vy)), got shape {space.shape}")
        closing = V_RANGE / CLOSING_SCALE
        low = [np.full(KINEMATICS_DIM, -1.0), np.array([0.0, -closing, 0.0])]
        high = [np.full(KINEMATICS_DIM, 1.0), np.array([1.0, closing, 1.0])]
        if lanes:
            low += [np.array([0.0, -1.0, -closing] * 2)]
            high += [np.array([1.0, 1.0, closing] * 2)]
        self.observation_space = gymnasium.spaces.Box(np.concatenate(low).astype(np.float32),
                                                      np.concatenate(high).astype(np.float32), dtype=np.float32)
        self.feature_names = LEADER_NAMES + (LANE_NAMES if lanes else ())
        self._features = with_lane_features if lanes else with_leader_features

    def observation(self, observation):
        return self._features(np.asarray(observation, dtype=np.float32).reshape(-1))


def make_leader_env(**kwargs):
    """:class:`HighwayFastEnv` (keyword arguments as ``highway-v0``'s) in :class:`LeaderFeatures`."""
    return LeaderFeatures(HighwayFastEnv(**kwargs))


def make_lanes_env(**kwargs):
    """:class:`HighwayFastEnv` in :class:`LeaderFeatures` with the lanes beside the ego's too."""
    return LeaderFeatures(HighwayFastEnv(**kwargs), lanes=True)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point=f"{__name__}:HighwayFastEnv")
if LEADER_ENV_ID not in gymnasium.registry:
    gymnasium.register(id=LEADER_ENV_ID, entry_point=f"{__name__}:make_leader_env")
if LANES_ENV_ID not in gymnasium.registry:
    gymnasium.register(id=LANES_ENV_ID, entry_point=f"{__name__}:make_lanes_env")
