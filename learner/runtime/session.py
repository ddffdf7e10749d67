"""What every runtime shares: building the task and the learner, the run directory, resuming,
checkpoints, the metrics log and the progress line."""

from __future__ import annotations

import copy
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch

from common.atomic import atomic_write_text
from common.config import TrainConfig, parse_columns, parse_until
from common.expert_arrays import ExpertArrays, build_expert_arrays
from learner.algo.averaging import averaged_state
from learner.algo.fused import should_compile
from learner.algo.state import LearnerState
from learner.algo.trainers import make_trainer
from learner.data.checkpoint import (checkpoint_name, list_checkpoints, load_latest, remove_stray_temp_files,
                                     save_checkpoint)
from learner.data.task import Task, load_task
from learner.eval.evaluate import LoadedRun, quick_evaluation
from learner.runtime.events import EventLog


class RunDirError(RuntimeError):
    pass


def _check_run_dir(run_dir: Path) -> None:
    """Refuse a run directory that cannot be one, before anything is read or written."""
    if run_dir.exists() and not run_dir.is_dir():
        raise RunDirError(f"{run_dir} is a file, not a run directory")
    parent = run_dir
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise RunDirError(f"{run_dir}: cannot be made, {parent} is a file")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise RunDirError(f"{run_dir}: {parent} is not writable")


class NonFiniteWeightsError(RunDirError):
    """The networks hold NaN or inf: nothing is checkpointed, the saved checkpoints stay."""


def progress_line(it: int, total: int, m: dict, sps: float) -> str:
    nan = float("nan")
    if "loss/bc_nll" in m:      # behaviour cloning: no rollouts, no discriminator
        parts = [f"it {it:>5}/{total}", f"{1.0 / max(m.get('time/iteration_s', 1.0), 1e-9):>7,.0f} steps/s",
                 f"bc nll {m['loss/bc_nll']:+.3f}"]
        if "loss/cvae_kl" in m:
            parts.append(f"kl {m['loss/cvae_kl']:.3f}")
        return " | ".join(parts)
    parts = [f"it {it:>5}/{total}", f"{sps:>7,.0f} steps/s",
             f"reward {m.get('reward/mean', nan):.3f}",
             f"D acc e/p {m.get('disc/acc_expert', nan):.2f}/{m.get('disc/acc_policy', nan):.2f}",
             f"ppo {m.get('loss/ppo', nan):+.3f}"]
    if "loss/cvae_nll" in m:
        parts.append(f"nll {m['loss/cvae_nll']:+.2f}")
    if "loss/contrastive" in m:
        parts.append(f"sia {m['loss/contrastive']:.3f}")
    parts.append(f"beta {m.get('disc/vail_beta', 0.0):.2e}")
    if "rollout/episode_length" in m:
        parts.append(f"ep_len {m['rollout/episode_length']:.0f}")
    if "policy/lag" in m:
        parts.append(f"lag {m['policy/lag']:.1f}")
    return " | ".join(parts)


def _log_hidden_columns(encoder, cfg, log) -> None:
    if encoder.hides:
        cols = [int(c) for c in torch.nonzero(encoder.obs_mask == 0).flatten()]
        named = parse_columns(cfg.encoder_hide)
        why = [w for w, on in (("constant within every demonstration: episode context; encoder_constants = 'hide'",
                                any(c not in named for c in cols)),
                               (f"encoder_hide = {cfg.encoder_hide!r}", bool(named))) if on]
        log(f"encoder: hides observation column(s) {', '.join(map(str, cols))} ({'; '.join(why)})")


@dataclass
class TrainingSession:
    cfg: TrainConfig
    run_dir: Path
    task: Task
    expert: ExpertArrays
    state: LearnerState      # what the trainer updates and checkpoints keep
    trainer: object          # make_trainer(state): AdversarialTrainer or BCTrainer
    log: Callable[[str], None]
    start_iteration: int = 0
    env_steps: int = 0
    last_checkpoint: Path | None = None
    _mlog: object = field(default=None, repr=False)
    _events: object = field(default=None, repr=False)
    _bars_met: int = field(default=0, repr=False)
    _t_start: float = field(default_factory=time.perf_counter, repr=False)
    _eval_seconds: float = field(default=0.0, repr=False)
    _evaluations: int = field(default=0, repr=False)

    @classmethod
    def open(cls, cfg: TrainConfig, run_dir: str | Path, *, resume: bool, runtime: str,
             log: Callable[[str], None] = print) -> "TrainingSession":
        run_dir = Path(run_dir)
        _check_run_dir(run_dir)
        torch.set_num_threads(cfg.torch_threads)
        have_ckpt = bool(list_checkpoints(run_dir))
        if not resume and (have_ckpt or (run_dir / "config.toml").exists()):
            raise RunDirError(f"{run_dir} already holds a run ({'checkpoints' if have_ckpt else 'config.toml'}); "
                              "pass --resume to continue it or choose another --out")
        for tmp in remove_stray_temp_files(run_dir):
            log(f"removed {tmp}, left by a checkpoint write that did not finish")
        resume_from_checkpoint = resume and have_ckpt
        task = load_task(cfg, run_dir, log=log, must_have_manifold=resume_from_checkpoint)
        expert = build_expert_arrays(task.train, window=cfg.window, history=task.spec.history)
        state = LearnerState(cfg, task.spec, expert)
        s = cls(cfg=cfg, run_dir=run_dir, task=task, expert=expert, state=state, trainer=make_trainer(state),
                log=log)
        if resume and not resume_from_checkpoint:
            s._trim_metrics_log(0)
            log(f"{run_dir} has no checkpoint yet: starting at iteration 0 with its saved config")
        if resume_from_checkpoint:
            path, saved = load_latest(run_dir, warn=log)
            if saved.get("expert_digest") != task.train.digest():
                raise RunDirError(f"{path}: trained on another expert set (digest differs); refusing to resume")
            state.load_state_dict(saved["learner"])
            s.start_iteration, s.env_steps = int(saved["iteration"]), int(saved.get("env_steps", 0))
            s._trim_metrics_log(s.start_iteration)
            log(f"resumed from {path} at iteration {s.start_iteration}")
        if hasattr(s.trainer, "use_fused_steps") and should_compile(cfg.compile, s.total_iterations - s.start_iteration):
            s.trainer.use_fused_steps(log=log)
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run_dir / "config.toml", cfg.to_toml())
        info = {
            "train_digest": task.train.digest(), "train_source": task.train.source,
            "train_trajectories": task.train.num_trajectories,
            "heldout_digest": task.heldout.digest(), "heldout_source": task.heldout.source,
            "heldout_trajectories": task.heldout.num_trajectories,
        }
        atomic_write_text(run_dir / "expert.json", json.dumps(info, indent=2) + "\n")
        s._mlog = open(run_dir / "metrics.jsonl", "a")
        s._events = EventLog(run_dir, start_iteration=s.start_iteration, enabled=cfg.tensorboard, log=log)
        log(f"run directory: {run_dir.resolve()}  (metrics: metrics.jsonl, checkpoints: checkpoints/)")
        log(f"task {cfg.env}: {task.train.num_trajectories} expert trajectories, {expert.num_windows} windows; "
            f"{cfg.actors} actors x {cfg.envs_per_actor} envs x {cfg.horizon} steps; runtime {runtime}")
        _log_hidden_columns(s.state.nets.encoder, s.cfg, log)
        return s

    @property
    def total_iterations(self) -> int:
        """Iterations of the run: PPO iterations, or gradient steps for bc / cvae-bc."""
        return self.cfg.total_iterations

    def _trim_metrics_log(self, upto: int) -> None:
        """Drop log lines of iterations after the checkpoint we resume from (they will be redone)."""
        path = self.run_dir / "metrics.jsonl"
        if not path.is_file():
            return
        keep = []
        for line in path.read_text().splitlines():
            try:
                if int(json.loads(line).get("iteration", 0)) <= upto:
                    keep.append(line)
            except (ValueError, AttributeError):
                continue   # a torn last line from a crash
        atomic_write_text(path, "".join(k + "\n" for k in keep))

    def record(self, it: int, metrics: dict, steps: int, dt: float) -> dict:
        self.maybe_evaluate(it, metrics)
        self.env_steps += steps
        metrics.update({"iteration": it, "env_steps": self.env_steps, "time/iteration_s": dt,
                        "throughput/steps_per_s": steps / dt if dt > 0 else 0.0,
                        "time/wall_s": time.perf_counter() - self._t_start})
        self._mlog.write(json.dumps(metrics) + "\n")
        self._events.write(it, metrics)
        cfg = self.cfg
        total = self.total_iterations
        if it % cfg.log_every == 0 or it == total or it == self.start_iteration + 1:
            self._mlog.flush()
            self._events.flush()
            self.log(progress_line(it, total, metrics, metrics["throughput/steps_per_s"]))
        return metrics

    def quality_reached(self, it: int, metrics: dict) -> bool:
        """With ``until``: whether this iteration's quick evaluation met every bar, and the one
        before it too (an iteration without an evaluation changes nothing)."""
        if not self.cfg.until or "eval/s_mse" not in metrics:
            return False
        bars = parse_until(self.cfg.until)
        missing = [name for name, _, _ in bars if f"eval/{name}" not in metrics]
        if missing:
            if self._bars_met >= 0:
                self.log(f"warning: until: the quick evaluation gives no {', '.join(missing)} on this task; "
                         "the run goes to its last iteration")
            self._bars_met = -1
            return False
        met = all(metrics[f"eval/{n}"] >= v if op == ">=" else metrics[f"eval/{n}"] <= v
                  for n, op, v in bars)
        self._bars_met = self._bars_met + 1 if met else 0
        if self._bars_met >= 2:
            self.log(f"until {self.cfg.until}: met at two evaluations in a row (the last at iteration {it}); stopping")
            return True
        return False

    def maybe_evaluate(self, it: int, metrics: dict) -> None:
        """The quick in-training evaluation (``eval_every``); adds ``eval/*`` to ``metrics``."""
        cfg = self.cfg
        if not cfg.eval_every or it % cfg.eval_every:
            return
        t0 = time.perf_counter()
        nets, weights = self.state.nets, "current"
        if self.state.average is not None:     # evaluate what eval and generate will use
            nets, weights = copy.deepcopy(nets), "average"
            nets.load_state_dict(averaged_state(nets.state_dict(), self.state.average.state_dict()))
        nets.eval()
        try:
            res = quick_evaluation(LoadedRun(self.run_dir, cfg, self.task, nets, None, it, weights), seed=it)
        finally:
            self.state.nets.train()
        if res["r_mse"] is not None:
            metrics["eval/r_mse"] = res["r_mse"]
        metrics["eval/s_mse"] = res["s_mse"]
        if res.get("min_mode_share") is not None:
            metrics["eval/min_mode_share"] = res["min_mode_share"]
        if res.get("silhouette") is not None:
            metrics["eval/silhouette"] = res["silhouette"]
        metrics["eval/precision"] = res["precision"]
        if res.get("aggregate_posterior") is not None:
            metrics["eval/posterior_mmd2"] = res["aggregate_posterior"]["mmd2"]
        seconds = time.perf_counter() - t0
        metrics["eval/seconds"] = seconds
        self._eval_seconds += seconds
        self._evaluations += 1
        r = "n/a (no encoder)" if res["r_mse"] is None else f"{res['r_mse']:.3e}"
        self.log(f"eval at iteration {it}: r_mse {r}  s_mse {res['s_mse']:.3e}  precision {res['precision']:.3f}"
                 f"  ({seconds:.1f} s)")

    def checkpoint(self, iteration: int) -> Path:
        bad = [n for n, t in self.state.nets.state_dict().items() if t.is_floating_point() and not torch.isfinite(t).all()]
        if bad:
            keep = self.last_checkpoint or "the run's existing checkpoints"
            raise NonFiniteWeightsError(f"iteration {iteration}: non-finite weights in {', '.join(bad[:4])}"
                                        f"{' ...' if len(bad) > 4 else ''}; not checkpointed ({keep} kept)")
        self._mlog.flush()
        self.last_checkpoint = save_checkpoint(self.run_dir, iteration, {
            "learner": self.state.state_dict(), "config": self.cfg.to_dict(), "env_steps": self.env_steps,
            "expert_digest": self.task.train.digest(), "spec_name": self.task.spec.name,
        }, keep=self.cfg.keep_checkpoints)
        return self.last_checkpoint

    def eval_cost(self) -> str | None:
        """What the quick evaluations cost this session, in words (None if there were none)."""
        if not self._evaluations:
            return None
        wall = time.perf_counter() - self._t_start
        return (f"quick evaluations: {self._evaluations}, {self._eval_seconds:.1f} s, "
                f"{100 * self._eval_seconds / max(wall, 1e-9):.1f} % of this session's {wall:.0f} s")

    def finish(self, done: int) -> None:
        """Checkpoint the last finished iteration unless that is already saved, log what the
        quick evaluations cost, then close."""
        cost = self.eval_cost()
        if cost is not None:
            self.log(cost)
        saved = self.last_checkpoint is not None and self.last_checkpoint.name == checkpoint_name(done)
        try:
            if done > self.start_iteration and not saved:
                self.checkpoint(done)
        except NonFiniteWeightsError as exc:
            self.log(f"error: {exc}")
        finally:
            self.close()

    def close(self) -> None:
        if self._mlog is not None:
            self._mlog.close()
            self._mlog = None
        if self._events is not None:
            self._events.close()

