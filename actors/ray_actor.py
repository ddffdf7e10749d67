"""The Ray rollout actor: a thin wrapper around :class:`actors.worker.RolloutWorker` that streams
its rollouts to the learner over ZeroMQ (PUSH -> the learner's PULL socket).

It imports neither torch nor anything that does: the policy and encoder run in numpy from the
weights the learner publishes (one ``ray.put`` per version). Every rollout call returns a small
acknowledgement through Ray; the trajectory itself travels as one msgpack message over ZeroMQ.
"""

from __future__ import annotations

import os
import time


from actors.worker import EpisodeRules, RolloutWorker
from common.wire import encode_rollout

SEND_HWM = 4            # messages queued per actor before send() blocks (backpressure)
SEND_TIMEOUT_MS = 120_000


class CoreGate:
    """At most ``len(paths)`` holders at once among the processes of one machine: one exclusive
    ``flock`` per path (the kernel lets go of a dead holder's lock). A holder takes the first free
    lock, trying its own (``first``) first, or waits for its own when none is free. Used as
    ``with gate:``."""

    def __init__(self, paths: list[str], first: int) -> None:
        if not paths:
            raise ValueError("CoreGate needs at least one lock file")
        self.paths = list(paths)
        self.first = first % len(self.paths)
        self._fds: list[int] = []
        self._held: int | None = None

    def __enter__(self) -> "CoreGate":
        import fcntl
        if not self._fds:
            self._fds = [os.open(p, os.O_RDWR | os.O_CREAT, 0o600) for p in self.paths]
        n = len(self._fds)
        for k in range(n):
            fd = self._fds[(self.first + k) % n]
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                continue
            self._held = fd
            return self
        fcntl.flock(self._fds[self.first], fcntl.LOCK_EX)
        self._held = self._fds[self.first]
        return self

    def __exit__(self, *exc) -> None:
        import fcntl
        if self._held is not None:
            fcntl.flock(self._held, fcntl.LOCK_UN)
            self._held = None

    def close(self) -> None:
        for fd in self._fds:
            os.close(fd)
        self._fds = []


class RolloutActor:
    """Plain class; :func:`remote_actor_class` turns it into a Ray actor. With ``gate`` (lock
    files, one per core: local mode), the environment steps only while the actor holds one, so
    that no more actors step at once than there are cores."""

    def __init__(self, *, actor_index: int, endpoint: str, spec=None, expert=None, num_envs: int, latent_dim: int,
                 seed: int, rules: EpisodeRules = EpisodeRules(), curve: dict | None = None,
                 nice: int = 0, gate: list[str] | None = None) -> None:
        import zmq
        if nice:
            os.nice(nice)
        self.actor_index = actor_index
        self._gate = CoreGate(gate, actor_index) if gate else None
        self._worker_args = dict(num_envs=num_envs, latent_dim=latent_dim, actor_index=actor_index, seed=seed,
                                 rules=rules)
        self.worker = None if spec is None else RolloutWorker(spec=spec, expert=expert, **self._worker_args)
        self._ctx = zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.PUSH)
        self._sock.setsockopt(zmq.SNDHWM, SEND_HWM)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.SNDTIMEO, SEND_TIMEOUT_MS)
        if curve:
            self._sock.curve_secretkey = curve["client_secret"]
            self._sock.curve_publickey = curve["client_public"]
            self._sock.curve_serverkey = curve["server_public"]
        self._sock.connect(endpoint)
        self._version = -1
        try:
            import ray
            self._node = ray.get_runtime_context().get_node_id()
        except Exception:   # outside Ray (tests of the plain class)
            self._node = None

    def rollout(self, weights: dict, version: int, horizon: int, seed_words: list[int] | None,
                task: list | None = None) -> dict:
        """One rollout with ``weights`` (of ``version``), streamed to the learner. ``task`` is
        ``[ref]`` of {"spec", "expert"} in the object store, read on the first call after the actor
        (re)started: it travels with every call, so it never sits among the constructor's
        arguments, which Ray cannot keep for restarts (ray-project/ray#53727)."""
        t0 = time.perf_counter()
        if self.worker is None:
            if task is None:
                raise RuntimeError("RolloutActor.rollout: no environment yet and no task given")
            import ray
            shared = ray.get(task[0])
            shared["expert"].touch()     # resident now, not page by page over the run (a flat RSS)
            self.worker = RolloutWorker(spec=shared["spec"], expert=shared["expert"], **self._worker_args)
            self._version = -1
        if version != self._version:
            self.worker.set_weights(weights, version)
            self._version = version
        if seed_words is not None:
            self.worker.reseed(seed_words)
        if self._gate is None:
            r = self.worker.rollout(horizon)
        else:
            with self._gate:
                r = self.worker.rollout(horizon)
        msg = encode_rollout(r)
        self._sock.send(msg, copy=False)
        return {"actor": self.actor_index, "version": version, "steps": r.num_steps, "bytes": len(msg),
                "seconds": time.perf_counter() - t0, "pid": os.getpid(), "node": self._node}

    def pid(self) -> int:
        return os.getpid()

    def close(self) -> None:
        self._sock.close(linger=0)
        if self._gate is not None:
            self._gate.close()


def remote_actor_class(*, num_cpus: float, max_restarts: int):
    """The Ray actor class. Task events are off for it: they only feed Ray's dashboard task list,
    and at several rollout calls per second the GCS kept them (up to 100,000 tasks, ~1 KB each)
    until it grew by ~85 MB in a 45-minute run."""
    import ray
    return ray.remote(num_cpus=num_cpus, max_restarts=max_restarts, max_task_retries=0,
                      enable_task_events=False)(RolloutActor)


def derive_seed_words(seed: int, version: int, actor: int) -> list[int]:
    """The seed of one rollout call in sync and pipelined mode: a function of the run seed, the
    round (the policy version in sync mode, the iteration in pipelined mode) and the actor index."""
    return [int(seed), int(version), int(actor), 0x5EED]


__all__ = ["RolloutActor", "remote_actor_class", "derive_seed_words"]
