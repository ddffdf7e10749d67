import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(autouse=True)
def _one_torch_thread():
    import torch
    torch.set_num_threads(1)
    yield


def pendulum_demos(path: Path, *, episodes: int = 6, steps: int = 20, seed: int = 0) -> Path:
    """Episodes of a simple controller on Pendulum-v1, written in the .npz format of Gymnasium
    demonstrations (observations, actions, lengths, modes, mode_names)."""
    import gymnasium as gym
    import numpy as np
    env = gym.make("Pendulum-v1", max_episode_steps=steps)
    obs_all, act_all, lengths = [], [], []
    for e in range(episodes):
        o, _ = env.reset(seed=seed + e)
        obs, acts = [o], []
        for _ in range(steps):
            a = np.clip([-2.0 * o[2] - (e % 2) * 0.5], -2, 2).astype(np.float32)
            o, *_ = env.step(a)
            obs.append(o)
            acts.append(a)
        obs_all.append(np.array(obs))
        act_all.append(np.array(acts))
        lengths.append(len(obs))
    np.savez(path, observations=np.concatenate(obs_all), actions=np.concatenate(act_all),
             lengths=np.array(lengths), modes=np.arange(episodes) % 2, mode_names=np.array(["a", "b"]))
    return path
