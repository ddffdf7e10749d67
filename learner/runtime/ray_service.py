"""The distributed runtime (``mmgail train --runtime ray``): Ray rollout actors streaming to the
learner over ZeroMQ, with Prometheus metrics, checkpoints and actor fault handling.

Local mode (no address): starts a single-node Ray itself, ``ray.init(num_cpus=2)``, on loopback.
Cluster mode (``--address auto`` or ``RAY_ADDRESS``): attaches to a running cluster.

Two planes: Ray places, starts, restarts and kills actors and carries the weights (one
``ray.put`` per version); the trajectories travel as msgpack messages over ZeroMQ PUSH -> PULL,
validated on arrival (a bad message is dropped and counted by reason, never fatal).

- sync: each iteration, every actor gets one rollout call at the current version with a seed
  derived from (run seed, version, actor); the learner waits for one valid rollout per actor,
  orders them by actor and updates. Exact on-policy PPO, reproducible for a fixed seed.
- pipelined: the actors roll out with the weights of version v while the learner builds v+1
  from the rollouts of version v-1 (one round gathered, the next submitted, then the update):
  a fixed lag of one version, so rollouts and updates overlap and a seed still gives the same
  weights. PPO's ratio uses the behaviour log-probabilities the rollouts carry.
- async: every actor always has one rollout call in flight with the newest weights; the learner
  updates as soon as it holds a batch of ``actors`` rollouts no older than ``max_policy_lag``.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections import deque
from contextlib import ExitStack
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

from common.config import TrainConfig
from common.wire import WireSpec
from learner.runtime.fleet import Fleet
from learner.runtime.loop import StepResult, run_loop
from learner.runtime.session import TrainingSession
from learner.runtime.stream import (Round, TrajectoryStream, collect_async, collect_sync, expected_message_bytes,
                                    gather_round, plausibility_bounds, submit_round)
from learner.runtime.telemetry import Telemetry
from learner.runtime.watchdog import start_watchdog, stop_watchdog

__all__ = ["RayRuntimeError", "connect_ray", "expected_message_bytes", "prepare_local_ray_env", "train_ray"]


class RayRuntimeError(RuntimeError):
    pass


def prepare_local_ray_env() -> None:
    """Environment for a loopback-only single-node Ray (must run before ``import ray``)."""
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")   # bind 127.0.0.1, not the external address
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")                # loopback only: no token file written
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")


def _drop_local_auth_notice(record) -> bool:
    return not str(record.msg).startswith("Token authentication is disabled for this Ray cluster")


def local_object_store_bytes(cfg: TrainConfig, task_bytes: int) -> int:
    """Object store of the single-node Ray that local mode starts: ``ray_object_store_mb``, or
    (0, the default) sized to what the run puts there: the task (expert arrays, shared by every
    actor) three times over plus 64 MiB for the weights of the versions in flight, at least 128
    MiB. Ray's own default (30 % of the machine's memory) lets its allocator hand out fresh pages
    for every new weights object for a long time; each actor maps every page it has read, so the
    process tree's RSS crept up (+13 % in 45 minutes, shared pages counted once per actor)."""
    if cfg.ray_object_store_mb:
        return cfg.ray_object_store_mb * 2**20
    return max(128 * 2**20, 3 * int(task_bytes) + 64 * 2**20)


def connect_ray(cfg: TrainConfig, address: str | None, log, *, object_store_bytes: int | None = None) -> bool:
    """Start (local mode) or attach to (cluster mode) Ray. Returns True if we started it.
    ``object_store_bytes`` sizes local mode's object store (None: Ray's default)."""
    if address is None:
        address = os.environ.get("RAY_ADDRESS") or None
    if address is None:
        prepare_local_ray_env()
    import ray
    if ray.is_initialized():
        return False
    if address is None:
        import logging
        # local mode switches token auth off on purpose (every port is on 127.0.0.1; see
        # prepare_local_ray_env); Ray's warning about it is the one line of known noise dropped
        logging.getLogger("ray._private.node").addFilter(_drop_local_auth_notice)
        ray.init(num_cpus=cfg.ray_num_cpus, include_dashboard=False, log_to_driver=True,
                 configure_logging=True, logging_level="warning", object_store_memory=object_store_bytes)
        log(f"local mode: started a single-node Ray with num_cpus={cfg.ray_num_cpus} on 127.0.0.1")
        return True
    ray.init(address=address, logging_level="warning")
    log(f"cluster mode: attached to Ray at {address}")
    return False


class RayRunner:
    """One iteration of the Ray runtime: publish the weights (one ``ray.put``), gather a batch in
    the configured mode, update, and export the iteration to Prometheus."""

    unit = "iteration"

    def __init__(self, s: TrainingSession, fleet: Fleet, stream: TrajectoryStream, tel: Telemetry,
                 on_iteration: Callable[[int, dict], None] | None) -> None:
        from actors.ray_actor import derive_seed_words
        self.cfg, self.state, self.trainer, self.fleet, self.stream, self.tel = s.cfg, s.state, s.trainer, fleet, stream, tel
        self.checkpoint_every = s.cfg.checkpoint_every
        self.on_iteration = on_iteration
        self.pending: deque = deque()       # accepted rollouts not yet used (async)
        self.next_round: Round | None = None  # the round the actors are rolling out (pipelined)
        self.early: dict = {}                 # rollouts of the next round that came in before this one
        self.seed_words = partial(derive_seed_words, s.cfg.seed)
        self._batch_size = 0

    def step(self, it: int, stop) -> StepResult | None:
        cfg, state, fleet = self.cfg, self.state, self.fleet
        t0 = time.perf_counter()
        version = state.version
        weights_ref = fleet.ray.put(state.actor_weights())
        if cfg.mode == "sync":
            batch = collect_sync(fleet, self.stream, weights_ref, version, cfg, stop, self.seed_words)
        elif cfg.mode == "pipelined":
            batch = self._pipelined(it, Round(weights_ref, version, it), stop)
        else:
            batch = collect_async(fleet, self.stream, self.pending, weights_ref, version, cfg, stop)
        if batch is None:
            return None
        t_wait = time.perf_counter() - t0
        metrics = self.trainer.update(batch)
        rejected = {k: v for k, v in self.stream.rejects.counts().items() if v}
        metrics.update({"time/rollout_s": t_wait, "policy/lag": float(np.mean([version - r.version for r in batch])),
                        "actors/restarts": fleet.restarts, "actors/replaced": fleet.replacements,
                        "stream/rejected": float(sum(rejected.values())),
                        "actors/nodes": float(len({n for n in fleet.nodes.values() if n})),
                        **{f"stream/rejected/{k}": float(v) for k, v in rejected.items()}})
        self._batch_size = len(batch)
        return StepResult(metrics, sum(r.num_steps for r in batch))

    def _pipelined(self, it: int, now: Round, stop) -> list | None:
        """Gather the round in flight (the first iteration of a process starts one with the current
        weights, index it-1) while each actor that is done starts the next one, with the current
        weights, index it. In the first iteration both rounds have the same version, so the next
        one starts only once the first is in (their rollouts could not be told apart)."""
        if self.next_round is None:
            self.next_round = Round(now.weights_ref, now.version, it - 1)
            submit_round(self.fleet, self.next_round, self.cfg, self.seed_words)
        then = now if now.version != self.next_round.version else None
        batch = gather_round(self.fleet, self.stream, self.next_round, self.cfg, stop, self.seed_words,
                             then=then, early=self.early)
        if batch is not None:
            self.next_round = now
            if then is None:
                submit_round(self.fleet, now, self.cfg, self.seed_words)
        return batch

    def recorded(self, it: int, metrics: dict) -> None:
        tel = self.tel
        tel.env_steps.inc(metrics["rollout/steps"])
        tel.trajectories.inc(self._batch_size)
        tel.record_update(metrics)
        tel.actors_alive.set(self.fleet.alive())
        if self.on_iteration is not None:
            self.on_iteration(it, metrics)

    def checkpointed(self, it: int) -> None:
        self.tel.last_checkpoint.set(time.time())


def _core_gate(stack: ExitStack, cores: int) -> list[str]:
    """Local mode's gate (``actor_gate``): one lock file per core in a directory of its own,
    removed when the run ends."""
    import tempfile
    d = stack.enter_context(tempfile.TemporaryDirectory(prefix="mmgail-gate-"))
    return [str(Path(d) / f"core{k}") for k in range(cores)]


def _serve_metrics(tel: Telemetry, cfg: TrainConfig, log) -> int | None:
    if cfg.metrics_port < 0:
        return None
    try:
        port = tel.serve(cfg.metrics_port, cfg.metrics_address)
    except OSError as exc:
        raise RayRuntimeError(f"cannot serve metrics on {cfg.metrics_address}:{cfg.metrics_port} "
                              f"({exc.strerror or exc}); pass --metrics-port 0 (any free port), another "
                              "port, or -1 (off)") from None
    log(f"metrics: http://{cfg.metrics_address}:{port}/metrics")
    return port


def _stream_security(cfg: TrainConfig, cluster: bool) -> bool:
    """Whether the trajectory stream uses CURVE: always in cluster mode (unless
    ``allow_plain_stream``), on request in local mode (loopback only). Cluster mode also refuses
    a Ray whose token authentication is switched off, unless ``allow_unauthenticated_ray``."""
    if cluster and os.environ.get("RAY_AUTH_MODE", "").lower() == "disabled" and not cfg.allow_unauthenticated_ray:
        raise RayRuntimeError("cluster mode with RAY_AUTH_MODE=disabled: anyone who reaches the cluster can run "
                              "code on it; enable Ray's token authentication, or pass "
                              "--set allow_unauthenticated_ray=true if the network is private")
    return cfg.curve or (cluster and not cfg.allow_plain_stream)


def _advertised_host(cfg: TrainConfig) -> str | None:
    """The address actors connect to when the socket binds every interface: this node's Ray IP."""
    if cfg.bind_address not in ("0.0.0.0", "*"):
        return None
    import ray
    return ray.util.get_node_ip_address()


def train_ray(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False, address: str | None = None,
              log: Callable[[str], None] = print, on_ready: Callable[[dict], None] | None = None,
              on_iteration: Callable[[int, dict], None] | None = None) -> dict:
    """Train on Ray until ``cfg.iterations``; returns the last metrics dict.

    ``on_ready({"endpoint", "metrics_port", "fleet"})`` and ``on_iteration(it, metrics)`` are
    observation hooks (tests use them to inject faults); they must not change the config.
    Whatever started (metrics server, Ray in local mode, the socket, the actors) is stopped on the
    way out, also when start-up fails halfway.
    """
    cluster = (address or os.environ.get("RAY_ADDRESS")) is not None
    curve = _stream_security(cfg, cluster)      # before anything is written or started
    with ExitStack() as stack:
        tel = Telemetry()
        stack.callback(tel.close)
        mport = _serve_metrics(tel, cfg, log)   # first: a busy port fails before the run dir is written
        s = TrainingSession.open(cfg, run_dir, resume=resume, runtime=f"ray ({cfg.mode})", log=log)
        stack.callback(s.close)
        sigterm = signal.getsignal(signal.SIGTERM) if threading.current_thread() is threading.main_thread() else None
        if sigterm is not None:
            # ray.init installs its own SIGTERM handler (sys.exit) and leaves it after shutdown
            stack.callback(signal.signal, signal.SIGTERM, sigterm)
        if connect_ray(cfg, address, log, object_store_bytes=local_object_store_bytes(cfg, s.expert.nbytes)):
            import ray
            stack.callback(stop_watchdog, start_watchdog())   # runs after ray.shutdown (LIFO)
            stack.callback(ray.shutdown)
        spec = s.task.spec
        wire = WireSpec(obs_dim=spec.obs_dim, act_dim=spec.act_dim, latent_dim=cfg.latent_dim,
                        num_actors=cfg.actors, num_windows=s.expert.num_windows, max_horizon=cfg.horizon,
                        max_envs=cfg.envs_per_actor, max_bytes=expected_message_bytes(cfg, spec) * 2,
                        prior_codes=cfg.prior_episodes > 0, between_codes=cfg.between_episodes > 0,
                        **plausibility_bounds(cfg, spec))
        stream = stack.enter_context(TrajectoryStream(
            wire=wire, bind_address=cfg.bind_address, curve=curve, hwm=4 * cfg.actors, host=_advertised_host(cfg),
            on_reject=lambda reason: tel.rejected.labels(reason=reason).inc()))
        gate = None if cluster or not cfg.actor_gate else _core_gate(stack, cfg.ray_num_cpus)
        fleet = Fleet(cfg, spec=spec, expert=s.expert, endpoint=stream.endpoint, tel=tel, log=log,
                      curve=stream.client_keys if curve else None, gate=gate)
        stack.callback(fleet.shutdown)
        tel.actors_alive.set(fleet.alive())
        log(f"{cfg.actors} rollout actors streaming to {stream.endpoint}"
            f"{' (CURVE: encrypted, one key per actor)' if curve else ' (plain, loopback)' if not cluster else ' (plain)'}")
        if on_ready is not None:
            on_ready({"endpoint": stream.endpoint, "metrics_port": mport, "fleet": fleet})
        metrics, done = run_loop(s, RayRunner(s, fleet, stream, tel, on_iteration))
    log(f"done: {done} iterations, {s.env_steps:,} env steps; checkpoints in {s.run_dir / 'checkpoints'}")
    return metrics
