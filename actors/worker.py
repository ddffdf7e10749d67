"""Rollout logic without Ray: a worker steps a batch of environments with the latent-conditioned
policy and returns :class:`common.trajectory.Rollout` records.

The worker runs the small MLPs in numpy from published weights (no torch needed to act). Each
episode gets one z for its whole length: the worker draws an expert window index and
epsilon ~ N(0, I), and sets z = mu(window) + sigma(window) * epsilon with its copy of the encoder
(under ``episode_code = "demonstration"``, mu and sigma of the window's whole demonstration).
Episodes continue across calls to :meth:`RolloutWorker.rollout`, as in standard PPO.

The environment comes from the task's spec (``spec.make_vec_env``): the kinematic point world or
a batch of Gymnasium environments. An episode that a time limit ends (``env.truncated``; with
``bootstrap_terminations`` every end) is reported with its final observation, so that the
learner can bootstrap through the cut.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.envs import KinematicSpec
from common.gaussian import reparameterize
from common.numpy_policy import NumpyActorModel
from common.trajectory import BETWEEN_WINDOW, PRIOR_WINDOW, Rollout
from common.expert_arrays import CODE_WINDOWS, ExpertArrays, code_features, demonstration_codes, nearest_demonstration


@dataclass(frozen=True)
class EpisodeRules:
    """How a worker codes and starts its episodes (the config's episode keys, validated once)."""
    prior_episodes: float = 0.0
    between_episodes: float = 0.0
    between_ends: str = "windows"
    window_weighting: str = "windows"
    bootstrap_terminations: bool = False
    start_from_code: bool = False
    episode_code: str = "window"

    def __post_init__(self) -> None:
        if not 0.0 <= self.prior_episodes <= 1.0:
            raise ValueError(f"prior_episodes={self.prior_episodes} must lie in [0, 1]")
        if not 0.0 <= self.between_episodes <= 1.0 - self.prior_episodes:
            raise ValueError(f"between_episodes={self.between_episodes} must lie in [0, 1 - prior_episodes]")
        if self.between_ends not in ("windows", "demonstrations"):
            raise ValueError(f"between_ends={self.between_ends!r}: expected 'windows' or 'demonstrations'")
        if self.window_weighting not in ("windows", "trajectories"):
            raise ValueError(f"window_weighting={self.window_weighting!r}: expected 'windows' or 'trajectories'")
        if self.episode_code not in CODE_WINDOWS:
            raise ValueError(f"episode_code={self.episode_code!r}: expected one of {sorted(CODE_WINDOWS)}")

    @classmethod
    def from_config(cls, cfg) -> "EpisodeRules":
        return cls(prior_episodes=cfg.prior_episodes, between_episodes=cfg.between_episodes,
                   between_ends=cfg.between_ends, window_weighting=cfg.window_weighting,
                   bootstrap_terminations=cfg.bootstrap_terminations, start_from_code=cfg.start_from_code,
                   episode_code=cfg.episode_code)


class RolloutWorker:
    def __init__(self, *, spec: KinematicSpec, expert: ExpertArrays, num_envs: int, latent_dim: int,
                 actor_index: int, seed: int, rules: EpisodeRules = EpisodeRules()) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs={num_envs} must be >= 1")
        self.rules = rules
        self.prior_episodes = float(rules.prior_episodes)
        self.between_episodes = float(rules.between_episodes)
        self.by_trajectory = rules.window_weighting == "trajectories"
        self.bootstrap_all = bool(rules.bootstrap_terminations)
        self.spec, self.expert = spec, expert
        self.code_per = CODE_WINDOWS[rules.episode_code]
        if rules.start_from_code:
            points = getattr(spec, "start_points", None)
            if points is None or len(points) != expert.num_trajectories:
                raise ValueError("start_from_code: the task's episodes must start at its demonstrations' first "
                                 "points, one per demonstration (a user's .npz); this one's do not")
        self.num_envs, self.latent_dim, self.actor_index = num_envs, latent_dim, actor_index
        self.seed = seed
        self.rng = np.random.default_rng([seed, actor_index])
        self.env = spec.make_vec_env(num_envs, self.rng)
        self.model: NumpyActorModel | None = None
        self.version = -1
        self._demo_codes: np.ndarray | None = None
        self._obs: np.ndarray | None = None
        self._win = np.zeros(num_envs, dtype=np.int64)
        self._eps = np.zeros((num_envs, latent_dim), dtype=np.float32)
        self._z = np.zeros((num_envs, latent_dim), dtype=np.float32)
        self._ep_len = np.zeros(num_envs, dtype=np.int64)

    def set_weights(self, weights: dict[str, np.ndarray], version: int) -> None:
        self.model = NumpyActorModel(weights, obs_dim=self.spec.obs_dim, act_dim=self.spec.act_dim,
                                     latent_dim=self.latent_dim, window=self.expert.window)
        self.version = int(version)
        self._demo_codes = None

    def reseed(self, seed_words: list[int]) -> None:
        """Replace the rollout generator (sync mode derives one per version and actor)."""
        self.rng = np.random.default_rng(seed_words)
        self.env.rng = self.rng

    def _windows(self, k: int) -> np.ndarray:
        if self.by_trajectory:      # a demonstration uniformly, then a window of it
            x = self.expert
            traj = self.rng.integers(0, x.num_trajectories, size=k)
            return x.window_offsets[traj] + (self.rng.random(k) * np.diff(x.window_offsets)[traj]).astype(np.int64)
        return self.rng.integers(0, self.expert.num_windows, size=k)

    def _new_latents(self, mask: np.ndarray) -> None:
        k = int(mask.sum())
        if k == 0:
            return
        win = self._windows(k)
        eps = self.rng.standard_normal((k, self.latent_dim)).astype(np.float32)
        if self.prior_episodes > 0:     # no draw otherwise: the paper's model keeps its random stream
            win = np.where(self.rng.random(k) < self.prior_episodes, PRIOR_WINDOW, win)
        if self.between_episodes > 0:   # a code between two demonstrations', carried as eps (z = eps)
            u = self.rng.random(k)
            between = (win != PRIOR_WINDOW) & (u < self.between_episodes / max(1e-12, 1.0 - self.prior_episodes))
            if between.any():
                n = int(between.sum())
                if self.rules.between_ends == "demonstrations":
                    codes = self._demonstration_codes()
                    a, b = self.rng.integers(0, len(codes), size=n), self.rng.integers(0, len(codes), size=n)
                    mu_a, mu_b = codes[a], codes[b]
                else:
                    a, b = self._windows(n), self._windows(n)
                    mu_a = self.model.encode(self._code_features(a))[0]
                    mu_b = self.model.encode(self._code_features(b))[0]
                alpha = self.rng.random((n, 1))
                eps[between] = ((1.0 - alpha) * mu_a + alpha * mu_b).astype(np.float32)
                win = np.where(between, BETWEEN_WINDOW, win)
        self._win[mask], self._eps[mask] = win, eps
        self._z[mask] = self._codes(win, eps)

    def _codes(self, win: np.ndarray, eps: np.ndarray) -> np.ndarray:
        """z of each episode: mu + sigma * eps through the encoder, or eps for prior- and
        between-coded ones (a negative window)."""
        mu, logvar = self.model.encode(self._code_features(np.maximum(win, 0)))
        z = reparameterize(mu, logvar, eps)
        return np.where((win < 0)[:, None], eps, z).astype(np.float32)

    def _code_features(self, win: np.ndarray) -> np.ndarray:
        """The encoder's input for the code of each window: the window, or its demonstration's
        set of windows (``episode_code = "demonstration"``)."""
        return code_features(self.expert, win, self.code_per)

    def _demonstration_codes(self) -> np.ndarray:
        """Each demonstration's address code with the current weights (computed once per version)."""
        if self._demo_codes is None:
            x = self.expert
            self._demo_codes = demonstration_codes(lambda i: self.model.encode(x.window_features(i))[0], x)
        return self._demo_codes

    def _code_starts(self, win: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``start_from_code``: an episode coded from a demonstration's window starts at that
        demonstration's first point; a prior-coded one at the first point of the demonstration
        whose address code (:func:`demonstration_codes`, with the current weights) is nearest."""
        x, points = self.expert, self.spec.start_points
        traj = x.window_trajectory(np.maximum(win, 0))
        prior = win < 0     # prior- and between-coded: no window of their own
        if prior.any():
            traj = traj.copy()
            traj[prior] = nearest_demonstration(z[prior], self._demonstration_codes())
        return np.asarray(points[traj], dtype=np.float64)

    def _start(self, mask: np.ndarray | None) -> np.ndarray:
        """Reset the envs of ``mask`` (all when None) with new codes; the observations."""
        if not self.rules.start_from_code:
            obs = self.env.reset(mask=mask)
            self._new_latents(np.ones(self.num_envs, dtype=bool) if mask is None else mask)
            return obs
        m = np.ones(self.num_envs, dtype=bool) if mask is None else mask
        self._new_latents(m)
        return self.env.reset(mask=mask, starts=self._code_starts(self._win[m], self._z[m]))

    def rollout(self, horizon: int) -> Rollout:
        if self.model is None:
            raise RuntimeError("RolloutWorker.rollout called before set_weights")
        B = self.num_envs
        if self._obs is None:
            self._obs = self._start(None)
        else:
            # weights changed since the episode's z was drawn: keep (window, eps), recompute z
            self._z = self._codes(self._win, self._eps)
        od, ad = self.spec.obs_dim, self.spec.act_dim
        obs = np.empty((horizon, B, od), np.float32)
        acts = np.empty((horizon, B, ad), np.float32)
        logp = np.empty((horizon, B), np.float32)
        dones = np.empty((horizon, B), bool)
        truncs = np.zeros((horizon, B), bool)
        finals: list[np.ndarray] = []
        final_env: list[int] = []
        wins = np.empty((horizon, B), np.int64)
        epss = np.empty((horizon, B, self.latent_dim), np.float32)
        ended: list[tuple[int, int]] = []   # (env, length)
        for t in range(horizon):
            obs[t], wins[t], epss[t] = self._obs, self._win, self._eps
            a, lp = self.model.act(self._obs, self._z, self.rng)
            acts[t], logp[t] = a, lp
            nxt, done = self.env.step(a)
            dones[t] = done
            self._ep_len += 1
            if done.any():
                cut = done if self.bootstrap_all else self.env.truncated & done
                if cut.any():
                    truncs[t] = cut
                    finals.append(np.array(nxt[cut], dtype=np.float32))
                    final_env.extend(np.flatnonzero(cut).tolist())
                ended.extend(zip(np.flatnonzero(done).tolist(), self._ep_len[done].tolist()))
                self._ep_len[done] = 0
                nxt = self._start(done)
            self._obs = nxt
        self._last_ended = ended
        self._last_final_env = np.asarray(final_env, dtype=np.int64)
        final_obs = np.concatenate(finals) if finals else np.zeros((0, od), np.float32)
        return Rollout(actor=self.actor_index, version=self.version, obs=obs, actions=acts, logp=logp,
                       dones=dones, window_idx=wins, eps=epss, last_obs=self._obs.copy(),
                       episode_lengths=np.asarray([n for _, n in ended], dtype=np.int64),
                       truncated=truncs, final_obs=final_obs)

    def rollout_split(self, horizon: int, parts: int) -> list[Rollout]:
        """One rollout of all envs, returned as ``parts`` records of num_envs/parts envs each,
        numbered as actors ``actor_index .. actor_index+parts-1``.

        The inline runtime steps every actor's environments in one batch this way (far fewer
        Python calls); each part is exactly what a separate worker with those envs returns.
        """
        if self.num_envs % parts:
            raise ValueError(f"num_envs={self.num_envs} is not divisible by parts={parts}")
        r = self.rollout(horizon)
        k = self.num_envs // parts
        out = []
        for p in range(parts):
            sl = slice(p * k, (p + 1) * k)
            lens = [n for e, n in self._last_ended if sl.start <= e < sl.stop]
            mine = (self._last_final_env >= sl.start) & (self._last_final_env < sl.stop)
            out.append(Rollout(actor=self.actor_index + p, version=r.version, obs=r.obs[:, sl],
                               actions=r.actions[:, sl], logp=r.logp[:, sl], dones=r.dones[:, sl],
                               window_idx=r.window_idx[:, sl], eps=r.eps[:, sl], last_obs=r.last_obs[sl],
                               episode_lengths=np.asarray(lens, dtype=np.int64),
                               truncated=r.truncated[:, sl], final_obs=r.final_obs[mine]))
        return out
