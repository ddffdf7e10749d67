"""Peer throughput on the circle task: Stable-Baselines3 PPO and imitation's GAIL, measured the
way ``mmgail bench e2e`` measures us (env steps per second end to end, after a warm-up).

Not part of mmgail and not one of its dependencies: it runs in a virtual environment of its own,
with the project on ``sys.path`` only for the environment and the experts:

    python3 -m venv /tmp/peers && /tmp/peers/bin/pip install torch==2.13.0
    /tmp/peers/bin/pip install stable-baselines3==2.9.2 gymnasium tqdm rich tensorboard
    /tmp/peers/bin/pip install --no-deps imitation==1.0.1    # it pins an older SB3; 2.9.2 works here
    /tmp/peers/bin/python docs/bench_peers.py --seconds 40
    /tmp/peers/bin/pip install gymnasium-robotics mujoco                  # for --env maze3
    /tmp/peers/bin/python docs/bench_peers.py --env maze3 --seconds 40    # SB3 PPO on maze3

Settings as ours: 8 environments in one DummyVecEnv, 1 torch thread, horizon 128 per env,
4 epochs of minibatch 64, Adam 1e-4, gamma 0.99, GAE 0.95, clip 0.2, entropy 0.001, and
3-layer ReLU MLPs with 128 hidden units for policy, value and discriminator. The observation is
the circle task's (the last 5 positions, 10 floats) and the action a 2-D direction. GAIL updates
its discriminator on 1,024 expert and 1,024 policy samples per round in minibatches of 128.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.envs import KinematicVecEnv  # noqa: E402
from learner.data.task import generate_experts, spec_by_name  # noqa: E402


def make_env_class():
    import gymnasium as gym

    class CircleEnv(gym.Env):
        """One circle environment (this project's kinematics), no reward (the learner brings its own)."""

        def __init__(self, seed: int = 0) -> None:
            self.spec_k = spec_by_name("circle")
            self.env = KinematicVecEnv(self.spec_k, 1, np.random.default_rng(seed))
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.spec_k.obs_dim,), np.float32)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (self.spec_k.act_dim,), np.float32)

        def reset(self, *, seed=None, options=None):
            return self.env.reset()[0].astype(np.float32), {}

        def step(self, action):
            obs, done = self.env.step(np.asarray(action, dtype=np.float64)[None])
            return obs[0].astype(np.float32), 0.0, bool(done[0]), False, {}

    return CircleEnv


def ppo(venv, seed: int = 0):
    import torch
    from stable_baselines3 import PPO
    return PPO("MlpPolicy", venv, n_steps=128, batch_size=64, n_epochs=4, learning_rate=1e-4, gamma=0.99,
               gae_lambda=0.95, clip_range=0.2, ent_coef=0.001, seed=seed, device="cpu", verbose=0,
               policy_kwargs=dict(net_arch=[128, 128], activation_fn=torch.nn.ReLU))


def steps_per_second(run_chunk, seconds: float, chunk: int) -> float:
    run_chunk(chunk)                       # warm-up
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        run_chunk(chunk)
        steps += chunk
    return steps / (time.perf_counter() - t0)


def maze3_env(seed: int):
    """One maze3 environment as mmgail steps it: PointMaze on the three-corridor map, 300-step
    limit, the Dict observation flattened in key order (8 floats)."""
    import gymnasium as gym
    from gymnasium.wrappers import FlattenObservation

    from common.gym_env import quiet_import
    from learner.data.maze import ENV_ID, maze3_env_kwargs
    gym.register_envs(quiet_import("gymnasium_robotics"))
    env = FlattenObservation(gym.make(ENV_ID, max_episode_steps=300, **maze3_env_kwargs()))
    env.reset(seed=seed)
    return env


def bench_sb3_ppo(seconds: float, env: str = "circle") -> float:
    from stable_baselines3.common.vec_env import DummyVecEnv
    if env == "maze3":
        venv = DummyVecEnv([lambda i=i: maze3_env(i) for i in range(8)])
    else:
        env_cls = make_env_class()
        venv = DummyVecEnv([lambda i=i: env_cls(i) for i in range(8)])
    model = ppo(venv)
    return steps_per_second(lambda n: model.learn(n, reset_num_timesteps=False), seconds, 8 * 128 * 4)


def expert_transitions():
    from imitation.data import types
    es = generate_experts("circle", 128, 0)
    trajs = []
    for i in range(es.num_trajectories):
        obs = es.states(i, 5)
        acts = es.action_arrays()[i]
        last = np.concatenate([obs[-1, 2:], es.positions[i][-1]])[None]   # the state after the last step
        trajs.append(types.Trajectory(obs=np.concatenate([obs, last]).astype(np.float32),
                                      acts=acts.astype(np.float32), infos=None, terminal=True))
    return trajs


def bench_imitation_gail(seconds: float) -> float:
    import torch
    from imitation.algorithms.adversarial.gail import GAIL
    from imitation.rewards.reward_nets import BasicRewardNet
    from imitation.util.networks import RunningNorm
    from stable_baselines3.common.vec_env import DummyVecEnv
    env_cls = make_env_class()
    venv = DummyVecEnv([lambda i=i: env_cls(i) for i in range(8)])
    reward_net = BasicRewardNet(venv.observation_space, venv.action_space, hid_sizes=(128, 128),
                                normalize_input_layer=RunningNorm)
    trainer = GAIL(demonstrations=expert_transitions(), demo_batch_size=1024, gen_replay_buffer_capacity=2048,
                   n_disc_updates_per_round=1, disc_opt_kwargs={"lr": 1e-4}, venv=venv, gen_algo=ppo(venv),
                   reward_net=reward_net, allow_variable_horizon=True)
    trainer.demo_minibatch_size = 128
    torch.set_num_threads(1)
    return steps_per_second(lambda n: trainer.train(n), seconds, 8 * 128 * 4)


def main() -> None:
    import torch
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--env", choices=("circle", "maze3"), default="circle",
                    help="maze3: SB3 PPO only, on PointMaze with the three-corridor map (needs gymnasium-robotics)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.env == "maze3":
        import stable_baselines3
        print(json.dumps({"env": "maze3", "sb3_version": stable_baselines3.__version__,
                          "sb3_ppo_env_steps_per_s": bench_sb3_ppo(args.seconds, "maze3")}, indent=2))
        return
    import imitation
    import stable_baselines3
    print(json.dumps({"sb3_version": stable_baselines3.__version__, "imitation_version": imitation.__version__,
                      "sb3_ppo_env_steps_per_s": bench_sb3_ppo(args.seconds),
                      "imitation_gail_env_steps_per_s": bench_imitation_gail(args.seconds)}, indent=2))


if __name__ == "__main__":
    main()
