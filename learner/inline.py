"""The in-process runtime (``mmgail train --runtime inline``): workers and learner in one process.

This is the debugging mode and what the tests use. It wires the same components the
distributed runtime uses: :class:`actors.worker.RolloutWorker` for rollouts and
:class:`learner.update.Learner` for updates, with checkpoints and a JSON-lines metrics log in
the run directory.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Callable

import torch

from actors.worker import RolloutWorker
from common.config import TrainConfig
from learner.checkpoint import load_latest, save_checkpoint
from learner.sampler import build_expert_arrays
from learner.task import load_task
from learner.update import Learner


class RunDirError(RuntimeError):
    pass


def write_run_files(run_dir: Path, cfg: TrainConfig, task) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    _atomic_write(run_dir / "config.toml", cfg.to_toml())
    info = {
        "train_digest": task.train.digest(), "train_source": task.train.source,
        "train_trajectories": task.train.num_trajectories,
        "heldout_digest": task.heldout.digest(), "heldout_source": task.heldout.source,
        "heldout_trajectories": task.heldout.num_trajectories,
    }
    _atomic_write(run_dir / "expert.json", json.dumps(info, indent=2) + "\n")


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def progress_line(it: int, total: int, m: dict, sps: float) -> str:
    parts = [f"it {it:>5}/{total}", f"{sps:>7,.0f} steps/s",
             f"reward {m.get('reward/mean', float('nan')):.3f}",
             f"D acc e/p {m.get('disc/acc_expert', float('nan')):.2f}/{m.get('disc/acc_policy', float('nan')):.2f}",
             f"ppo {m.get('loss/ppo', float('nan')):+.3f}"]
    if "loss/cvae_nll" in m:
        parts.append(f"nll {m['loss/cvae_nll']:+.2f}")
    if "loss/contrastive" in m:
        parts.append(f"sia {m['loss/contrastive']:.3f}")
    parts.append(f"beta {m.get('disc/vail_beta', 0.0):.2e}")
    if "rollout/episode_length" in m:
        parts.append(f"ep_len {m['rollout/episode_length']:.0f}")
    return " | ".join(parts)


def train_inline(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False,
                 log: Callable[[str], None] = print) -> dict:
    """Train for ``cfg.iterations`` iterations; returns the last metrics dict."""
    run_dir = Path(run_dir)
    torch.set_num_threads(cfg.torch_threads)
    task = load_task(cfg)
    spec = task.spec
    expert = build_expert_arrays(task.train, window=cfg.window, history=spec.history)
    learner = Learner(cfg, spec, expert)
    # all actors' environments are stepped in one batch; the batch is split back per actor
    worker = RolloutWorker(spec=spec, expert=expert, num_envs=cfg.actors * cfg.envs_per_actor,
                           latent_dim=cfg.latent_dim, actor_index=0, seed=cfg.seed)
    start = 0
    env_steps = 0
    if resume:
        path, state = load_latest(run_dir, warn=log)
        if state.get("expert_digest") != task.train.digest():
            raise RunDirError(f"{path}: trained on another expert set (digest differs); refusing to resume")
        learner.load_state_dict(state["learner"])
        start, env_steps = int(state["iteration"]), int(state.get("env_steps", 0))
        log(f"resumed from {path} at iteration {start}")
    elif (run_dir / "checkpoints").is_dir() and any((run_dir / "checkpoints").iterdir()):
        raise RunDirError(f"{run_dir} already holds a run; pass --resume to continue it or choose another --out")
    write_run_files(run_dir, cfg, task)
    log(f"run directory: {run_dir.resolve()}  (metrics: metrics.jsonl, checkpoints: checkpoints/)")
    log(f"task {cfg.env}: {task.train.num_trajectories} expert trajectories, {expert.num_windows} windows; "
        f"{cfg.actors} workers x {cfg.envs_per_actor} envs x {cfg.horizon} steps; runtime inline")

    def checkpoint(iteration: int) -> Path:
        return save_checkpoint(run_dir, iteration, {
            "learner": learner.state_dict(), "config": cfg.to_dict(), "env_steps": env_steps,
            "expert_digest": task.train.digest(), "spec_name": spec.name,
        }, keep=cfg.keep_checkpoints)

    stop = {"flag": False}

    def on_signal(signum, frame):  # finish the iteration, checkpoint, exit
        stop["flag"] = True

    old_term = signal.signal(signal.SIGTERM, on_signal) if _main_thread() else None
    metrics: dict = {}
    it = start
    t_start = time.perf_counter()
    try:
        with open(run_dir / "metrics.jsonl", "a") as mlog:
            for it in range(start + 1, cfg.iterations + 1):
                t0 = time.perf_counter()
                weights = learner.actor_weights()
                worker.set_weights(weights, learner.version)
                rollouts = worker.rollout_split(cfg.horizon, cfg.actors)
                t_roll = time.perf_counter() - t0
                metrics = learner.update(rollouts)
                steps = sum(r.num_steps for r in rollouts)
                env_steps += steps
                dt = time.perf_counter() - t0
                metrics.update({"iteration": it, "env_steps": env_steps, "time/rollout_s": t_roll,
                                "time/iteration_s": dt, "throughput/steps_per_s": steps / dt,
                                "time/wall_s": time.perf_counter() - t_start})
                mlog.write(json.dumps(metrics) + "\n")
                if it % cfg.log_every == 0 or it == cfg.iterations or it == start + 1:
                    mlog.flush()
                    log(progress_line(it, cfg.iterations, metrics, steps / dt))
                if it % cfg.checkpoint_every == 0:
                    checkpoint(it)
                if stop["flag"]:
                    log(f"stop requested: checkpointing at iteration {it}")
                    break
    except KeyboardInterrupt:
        log(f"interrupted: checkpointing at iteration {it}")
        it = max(it - 1, start)   # the interrupted iteration may be half-applied; rewind the count
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    if it > start and (it % cfg.checkpoint_every != 0):
        checkpoint(it)
    log(f"done: {it} iterations, {env_steps:,} env steps; checkpoints in {run_dir / 'checkpoints'}")
    return metrics


def _main_thread() -> bool:
    import threading
    return threading.current_thread() is threading.main_thread()
