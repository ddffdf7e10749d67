"""The rollout actors of the Ray runtime: starting them, their in-flight rollout calls, and what
happens when one dies or hangs (counted; Ray restarts it ``max_restarts`` times, after that it
is replaced by a new actor with the same index)."""

from __future__ import annotations

import time

from actors.worker import EpisodeRules
from common.config import TrainConfig
from common.gym_env import GymEnvError
from learner.runtime.telemetry import Telemetry

# failed calls in a row after which an actor is given up and replaced, whatever Ray's restart
# budget says (a restart that never comes back)
REPLACE_AFTER_STREAK = 4


class Fleet:
    """The rollout actors, their in-flight calls and their failures."""

    def __init__(self, cfg: TrainConfig, *, spec, expert, endpoint: str, tel: Telemetry, log,
                 curve=None, gate: list[str] | None = None) -> None:
        import ray
        from actors.ray_actor import remote_actor_class
        self.ray, self.cfg, self.log, self.tel = ray, cfg, log, tel
        self.cls = remote_actor_class(num_cpus=cfg.actor_num_cpus, max_restarts=cfg.max_restarts)
        self.task_ref = ray.put({"spec": spec, "expert": expert})   # alive for the whole run (actor restarts)
        self.endpoint = endpoint
        self.curve = curve
        self.gate = gate
        self.handles = [self._new(i) for i in range(cfg.actors)]
        self.inflight: dict = {}          # ObjectRef -> (actor, submitted_at)
        self.restarts = 0
        self.replacements = 0
        self.pids: dict[int, int] = {}
        self.failures: dict[int, int] = {}   # deaths counted since the actor was (re)created
        self.streak: dict[int, int] = {}     # calls failed in a row since its last good answer
        self.death_counted: dict[int, bool] = {}   # a restart counted since its last good answer
        self.nodes: dict[int, str | None] = {}

    def _new(self, i: int):
        return self.cls.options(name=None).remote(
            actor_index=i, endpoint=self.endpoint,
            num_envs=self.cfg.envs_per_actor, latent_dim=self.cfg.latent_dim, seed=self.cfg.seed,
            rules=EpisodeRules.from_config(self.cfg),
            curve=self.curve(i) if self.curve else None, nice=self.cfg.actor_nice, gate=self.gate)

    def submit(self, i: int, weights_ref, version: int, seed_words) -> None:
        ref = self.handles[i].rollout.remote(weights_ref, version, self.cfg.horizon, seed_words, [self.task_ref])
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
                self._answered(i, ack)
                acks.append(ack)
            except self.ray.exceptions.ActorUnavailableError:
                self._unavailable(i)
                failed.append(i)
            except self.ray.exceptions.RayActorError as exc:
                self._failed(i, f"actor {i} died ({type(exc).__name__})")
                failed.append(i)
            except self.ray.exceptions.RayTaskError as exc:
                cause = getattr(exc, "cause", None)
                if isinstance(cause, GymEnvError):     # the environment itself is broken: stop, say why
                    raise GymEnvError(f"actor {i}: {cause}") from None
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

    def _answered(self, i: int, ack: dict) -> None:
        """A good answer. One that comes from a new process although no death was seen (the
        calls in between only said "unavailable") is the restart, counted now."""
        before = self.pids.get(i)
        if before is not None and ack["pid"] != before and not self.death_counted.get(i):
            self._count_restart(i)
            self.log(f"actor {i} answered from a new process (pid {before} -> {ack['pid']}): counted as a restart")
        self.pids[i] = ack["pid"]
        self.nodes[i] = ack.get("node")
        self.streak[i] = 0
        self.death_counted[i] = False

    def _count_restart(self, i: int) -> None:
        self.restarts += 1
        self.tel.actor_restarts.labels(actor=str(i)).inc()
        self.failures[i] = self.failures.get(i, 0) + 1
        self.death_counted[i] = True

    def _unavailable(self, i: int) -> None:
        """Ray says the actor is temporarily unavailable (restarting, or unreachable under load):
        not a death by itself. It counts toward the streak that gets a silent actor replaced."""
        self.streak[i] = self.streak.get(i, 0) + 1
        if self.streak[i] >= REPLACE_AFTER_STREAK:
            self._failed(i, f"actor {i} unavailable", count=False)
        else:
            self.log(f"actor {i} unavailable (call {self.streak[i]} in a row); trying again")

    def _failed(self, i: int, why: str, *, count: bool = True) -> None:
        """A failed call of actor ``i``. Only the first failure after a good answer counts as a
        death (``actors/restarts``): calls that fail again while Ray is still restarting it are
        the same death. Ray restarts an actor ``max_restarts`` times; after that, or after
        ``REPLACE_AFTER_STREAK`` failed calls in a row, it is replaced by a new actor (same
        index, fresh restart budget)."""
        streak = self.streak.get(i, 0) + (1 if count else 0)
        self.streak[i] = streak
        first = count and not self.death_counted.get(i)
        if first:
            self._count_restart(i)
        if self.failures.get(i, 0) > self.cfg.max_restarts or streak >= REPLACE_AFTER_STREAK:
            try:
                self.ray.kill(self.handles[i], no_restart=True)
            except Exception:
                pass
            if not self.death_counted.get(i):
                self._count_restart(i)      # the replacement is the restart
            self.handles[i] = self._new(i)
            self.failures[i] = 0
            self.streak[i] = 0
            self.death_counted[i] = False   # a fresh actor: its own first death counts
            self.pids.pop(i, None)          # and its first answer is not a restart
            self.replacements += 1
            self.log(f"{why}; out of Ray restarts, replaced by a new actor" if streak == 1 else
                     f"{why}; {streak} calls failed in a row, replaced by a new actor")
        elif first:
            self.log(f"{why}; Ray restarts it ({self.failures[i]}/{self.cfg.max_restarts})")
        else:
            self.log(f"{why} again while restarting (call {streak} in a row; not counted again)")

    def alive(self) -> int:
        return len(self.handles)

    def shutdown(self) -> None:
        for h in self.handles:
            try:
                self.ray.kill(h, no_restart=True)
            except Exception:
                pass
