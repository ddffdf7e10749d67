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
- async: every actor always has one rollout call in flight with the newest weights; the learner
  updates as soon as it holds a batch of ``actors`` rollouts no older than ``max_policy_lag``.
"""

from __future__ import annotations

import os
import socket
import time
from collections import deque
from pathlib import Path
from typing import Callable

import numpy as np

from common.config import TrainConfig
from learner.runtime.inline import StopFlag
from learner.runtime.session import TrainingSession
from learner.runtime.telemetry import Telemetry


class RayRuntimeError(RuntimeError):
    pass


def prepare_local_ray_env() -> None:
    """Environment for a loopback-only single-node Ray (must run before ``import ray``)."""
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")   # bind 127.0.0.1, not the external address
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")                # loopback only: no token file written
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")


def connect_ray(cfg: TrainConfig, address: str | None, log) -> bool:
    """Start (local mode) or attach to (cluster mode) Ray. Returns True if we started it."""
    if address is None:
        address = os.environ.get("RAY_ADDRESS") or None
    if address is None:
        prepare_local_ray_env()
    import ray
    if ray.is_initialized():
        return False
    if address is None:
        ray.init(num_cpus=cfg.ray_num_cpus, include_dashboard=False, log_to_driver=True,
                 configure_logging=True, logging_level="warning")
        log(f"local mode: started a single-node Ray with num_cpus={cfg.ray_num_cpus} on 127.0.0.1")
        return True
    ray.init(address=address, logging_level="warning")
    log(f"cluster mode: attached to Ray at {address}")
    return False


class _Fleet:
    """The rollout actors, their in-flight calls and their failures."""

    def __init__(self, cfg: TrainConfig, s: TrainingSession, endpoint: str, tel: Telemetry, log,
                 curve: dict | None = None) -> None:
        import ray
        from actors.ray_actor import remote_actor_class
        self.ray, self.cfg, self.log, self.tel = ray, cfg, log, tel
        self.cls = remote_actor_class(num_cpus=cfg.actor_num_cpus, max_restarts=cfg.max_restarts)
        self.expert_ref = ray.put(s.expert)
        self.spec = s.task.spec
        self.endpoint = endpoint
        self.curve = curve
        self.handles = [self._new(i) for i in range(cfg.actors)]
        self.inflight: dict = {}          # ObjectRef -> (actor, submitted_at)
        self.restarts = 0
        self.replacements = 0
        self.pids: dict[int, int] = {}
        self.failures: dict[int, int] = {}
        self.nodes: dict[int, str | None] = {}

    def _new(self, i: int):
        return self.cls.options(name=None).remote(
            actor_index=i, endpoint=self.endpoint, spec=self.spec, expert=self.expert_ref,
            num_envs=self.cfg.envs_per_actor, latent_dim=self.cfg.latent_dim, seed=self.cfg.seed,
            curve=self.curve)

    def submit(self, i: int, weights_ref, version: int, seed_words) -> None:
        ref = self.handles[i].rollout.remote(weights_ref, version, self.cfg.horizon, seed_words)
        self.inflight[ref] = (i, time.monotonic())

    def busy(self, i: int) -> bool:
        return any(a == i for a, _ in self.inflight.values())

    def poll(self) -> tuple[list[dict], list[int]]:
        """Finished calls: (acks, actors whose call failed and that need a new call)."""
        if not self.inflight:
            return [], []
        ready, _ = self.ray.wait(list(self.inflight), num_returns=len(self.inflight), timeout=0)
        acks, failed = [], []
        for ref in ready:
            i, _ = self.inflight.pop(ref)
            try:
                ack = self.ray.get(ref)
                self.pids[i] = ack["pid"]
                self.nodes[i] = ack.get("node")
                acks.append(ack)
            except self.ray.exceptions.RayActorError as exc:
                self._failed(i, f"actor {i} died ({type(exc).__name__})")
                failed.append(i)
            except self.ray.exceptions.RayTaskError as exc:
                self.log(f"warning: actor {i} rollout raised: {exc}")
                failed.append(i)
        now = time.monotonic()
        for ref, (i, t0) in list(self.inflight.items()):
            if now - t0 > self.cfg.actor_timeout_s:
                self.inflight.pop(ref)
                self.log(f"warning: actor {i} did not answer for {now - t0:.0f} s; killing it")
                self.ray.kill(self.handles[i], no_restart=False)
                self._failed(i, f"actor {i} hung")
                failed.append(i)
        return acks, failed

    def _failed(self, i: int, why: str) -> None:
        """Count a failure; Ray restarts the actor ``max_restarts`` times, after that it is
        replaced by a new actor (same index, fresh restart budget)."""
        self.restarts += 1
        self.tel.actor_restarts.labels(actor=str(i)).inc()
        self.failures[i] = self.failures.get(i, 0) + 1
        if self.failures[i] > self.cfg.max_restarts:
            try:
                self.ray.kill(self.handles[i], no_restart=True)
            except Exception:
                pass
            self.handles[i] = self._new(i)
            self.failures[i] = 0
            self.replacements += 1
            self.log(f"{why}; out of Ray restarts, replaced by a new actor")
        else:
            self.log(f"{why}; Ray restarts it ({self.failures[i]}/{self.cfg.max_restarts})")

    def alive(self) -> int:
        return len(self.handles)

    def shutdown(self) -> None:
        for h in self.handles:
            try:
                self.ray.kill(h, no_restart=True)
            except Exception:
                pass


def expected_message_bytes(cfg: TrainConfig, spec) -> int:
    """Upper estimate of one rollout message of this config (arrays plus msgpack overhead)."""
    T, B = cfg.horizon, cfg.envs_per_actor
    per_step = 4 * (spec.obs_dim + spec.act_dim + 1 + cfg.latent_dim) + 8 + 1 + 8
    return T * B * per_step + 4 * B * spec.obs_dim + 4096


def train_ray(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False, address: str | None = None,
              log: Callable[[str], None] = print, on_ready: Callable[[dict], None] | None = None,
              on_iteration: Callable[[int, dict], None] | None = None) -> dict:
    """Train on Ray until ``cfg.iterations``; returns the last metrics dict.

    ``on_ready({"endpoint", "metrics_port", "fleet"})`` and ``on_iteration(it, metrics)`` are
    observation hooks (tests use them to inject faults); they must not change the config.
    """
    import zmq

    from actors.ray_actor import derive_seed_words
    from common.wire import WireError, WireSpec, decode_rollout

    s = TrainingSession.open(cfg, run_dir, resume=resume, runtime=f"ray ({cfg.mode})", log=log)
    tel = Telemetry()
    mport = None
    if cfg.metrics_port >= 0:   # first, so a busy port fails before Ray starts
        try:
            mport = tel.serve(cfg.metrics_port, cfg.metrics_address)
        except OSError as exc:
            s.close()
            raise RayRuntimeError(f"cannot serve metrics on {cfg.metrics_address}:{cfg.metrics_port} "
                                  f"({exc.strerror or exc}); pass --metrics-port 0 (any free port), another "
                                  "port, or -1 (off)") from None
        log(f"metrics: http://{cfg.metrics_address}:{mport}/metrics")
    try:
        started = connect_ray(cfg, address, log)
    except Exception:
        tel.close()
        s.close()
        raise
    ctx = zmq.Context()
    pull = ctx.socket(zmq.PULL)
    wspec = WireSpec(obs_dim=s.task.spec.obs_dim, act_dim=s.task.spec.act_dim, latent_dim=cfg.latent_dim,
                     num_actors=cfg.actors, num_windows=s.expert.num_windows, max_horizon=cfg.horizon,
                     max_envs=cfg.envs_per_actor, max_bytes=expected_message_bytes(cfg, s.task.spec) * 2)
    pull.setsockopt(zmq.RCVHWM, 4 * cfg.actors)
    # beyond this ZeroMQ itself drops the message and the connection; between max_bytes and this
    # the decoder rejects it and counts it as "oversize"
    pull.setsockopt(zmq.MAXMSGSIZE, wspec.max_bytes * 8)
    pull.setsockopt(zmq.LINGER, 0)
    curve = None
    if cfg.curve:
        if not zmq.has("curve"):
            raise RayRuntimeError("curve=true but this libzmq was built without CURVE support")
        server_public, server_secret = zmq.curve_keypair()
        client_public, client_secret = zmq.curve_keypair()
        pull.curve_server = True
        pull.curve_secretkey = server_secret
        pull.curve_publickey = server_public
        curve = {"server_public": server_public, "client_public": client_public, "client_secret": client_secret}
    port = pull.bind_to_random_port(f"tcp://{cfg.bind_address}")
    host = cfg.bind_address if cfg.bind_address not in ("0.0.0.0", "*") else socket.gethostbyname(socket.gethostname())
    endpoint = f"tcp://{host}:{port}"
    fleet = None
    metrics: dict = {}
    done = s.start_iteration
    learner = s.learner
    pending: deque = deque()      # accepted rollouts not yet used (async)
    try:
        fleet = _Fleet(cfg, s, endpoint, tel, log, curve=curve)
        tel.actors_alive.set(fleet.alive())
        log(f"{cfg.actors} rollout actors streaming to {endpoint}")
        if on_ready is not None:
            on_ready({"endpoint": endpoint, "metrics_port": mport, "fleet": fleet})

        def receive(timeout_ms: int) -> list:
            out = []
            if pull.poll(timeout_ms) == 0:
                return out
            while True:
                try:
                    buf = pull.recv(zmq.NOBLOCK, copy=True)
                except zmq.Again:
                    return out
                try:
                    out.append(decode_rollout(buf, wspec, current_version=learner.version))
                except WireError as exc:
                    tel.rejected.labels(reason=exc.reason).inc()
                    s.rejected[exc.reason] = s.rejected.get(exc.reason, 0) + 1

        with StopFlag() as stop:
            for it in range(s.start_iteration + 1, cfg.iterations + 1):
                t0 = time.perf_counter()
                version = learner.version
                weights_ref = fleet.ray.put(learner.actor_weights())
                batch: list = []
                if cfg.mode == "sync":
                    got: dict[int, object] = {}
                    for i in range(cfg.actors):
                        fleet.submit(i, weights_ref, version, derive_seed_words(cfg.seed, version, i))
                    while len(got) < cfg.actors and not stop.set:
                        for r in receive(50):
                            if r.version != version or r.actor in got:
                                tel.rejected.labels(reason="stale").inc()
                                s.rejected["stale"] = s.rejected.get("stale", 0) + 1
                                continue
                            got[r.actor] = r
                        _, failed = fleet.poll()
                        for i in failed:
                            if i not in got:
                                fleet.submit(i, weights_ref, version, derive_seed_words(cfg.seed, version, i))
                    if stop.set and len(got) < cfg.actors:
                        break
                    batch = [got[i] for i in sorted(got)]
                    fleet.poll()
                else:
                    for i in range(cfg.actors):
                        if not fleet.busy(i):
                            fleet.submit(i, weights_ref, version, None)
                    while len(pending) < cfg.actors and not stop.set:
                        for r in receive(20):
                            if version - r.version > cfg.max_policy_lag:
                                tel.rejected.labels(reason="stale").inc()
                                s.rejected["stale"] = s.rejected.get("stale", 0) + 1
                            else:
                                pending.append(r)
                        acks, failed = fleet.poll()
                        for i in [a["actor"] for a in acks] + failed:
                            if not fleet.busy(i):
                                fleet.submit(i, weights_ref, version, None)
                    if stop.set and len(pending) < cfg.actors:
                        break
                    batch = [pending.popleft() for _ in range(cfg.actors)]
                lag = float(np.mean([version - r.version for r in batch]))
                steps = sum(r.num_steps for r in batch)
                t_wait = time.perf_counter() - t0
                metrics = learner.update(batch)
                metrics.update({"time/rollout_s": t_wait, "policy/lag": lag,
                                "actors/restarts": fleet.restarts, "actors/replaced": fleet.replacements,
                                "stream/rejected": float(sum(s.rejected.values())),
                                "actors/nodes": float(len({n for n in fleet.nodes.values() if n})),
                                **{f"stream/rejected/{k}": float(v) for k, v in s.rejected.items()}})
                s.record(it, metrics, steps, time.perf_counter() - t0)
                tel.env_steps.inc(steps)
                tel.trajectories.inc(len(batch))
                tel.record_update(metrics)
                tel.actors_alive.set(fleet.alive())
                done = it
                if it % cfg.checkpoint_every == 0:
                    s.checkpoint(it)
                    tel.last_checkpoint.set(time.time())
                if on_iteration is not None:
                    on_iteration(it, metrics)
                if stop.set:
                    log(f"stop requested: checkpointing at iteration {it}")
                    break
    except KeyboardInterrupt:
        log(f"interrupted: checkpointing at iteration {done}")
    finally:
        s.finish(done)
        if fleet is not None:
            fleet.shutdown()
        pull.close(linger=0)
        ctx.term()
        tel.close()
        if started:
            import ray
            ray.shutdown()
    log(f"done: {done} iterations, {s.env_steps:,} env steps; checkpoints in {s.run_dir / 'checkpoints'}")
    return metrics
