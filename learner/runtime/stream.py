"""The learner's end of the trajectory stream, and how one batch of rollouts is gathered from it.

:class:`TrajectoryStream` owns the ZeroMQ PULL socket: bind, optional CURVE keys, size limits,
receive with validation (``common.wire.decode_rollout``), and ONE counter of rejected messages
by reason (the wire's reasons plus ``stale``). :func:`collect_sync` and :func:`collect_async` are
the two ways an iteration gathers its batch from the actors.
"""

from __future__ import annotations

import socket
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable


from common.config import TrainConfig
from common.trajectory import Rollout
from common.wire import REJECT_REASONS, RejectCounter, WireError, WireSpec, decode_rollout

STREAM_REJECT_REASONS = REJECT_REASONS + ("stale", "sender")
"""Why the learner drops a message: the wire decoder's reasons, ``stale`` (a rollout of an older
policy version than the mode accepts, or a second one from the same actor in sync mode), or
``sender`` (with CURVE: the message names an actor index that is not the sending key's)."""


class StreamError(RuntimeError):
    pass


def expected_message_bytes(cfg: TrainConfig, spec) -> int:
    """Upper estimate of one rollout message of this config (arrays plus msgpack overhead)."""
    T, B = cfg.horizon, cfg.envs_per_actor
    per_step = 4 * (spec.obs_dim + spec.act_dim + 1 + cfg.latent_dim) + 8 + 1 + 8 + 1   # ... dones, truncated
    # final observations of time-limit ends: at most one per episode of the shortest possible length
    finals = T * B // max(1, min(T, getattr(spec, "max_steps", T))) + B
    return T * B * per_step + 4 * (B + finals) * spec.obs_dim + 4096


def plausibility_bounds(cfg: TrainConfig, spec) -> dict[str, float]:
    """Bounds no rollout of this task can pass (for :class:`common.wire.WireSpec`): observations
    within the spec's ``obs_abs_max()`` (a kinematic task: its box with one box span of margin);
    raw actions within 1,000 times the action clip; behaviour log-probabilities at most the
    density peak of the narrowest policy (log-std >= ``log_std_min``) and above -1e4; epsilons are
    standard normal (|eps| > 20 has probability ~1e-88)."""
    return {"obs_abs_max": spec.obs_abs_max(),
            "action_abs_max": 1e3 * max(1.0, spec.action_abs_max()),
            "logp_min": -1e4, "logp_max": float(spec.act_dim * max(1.0, -cfg.log_std_min)),
            "eps_abs_max": 20.0}


class _KnownKeys:
    """ZAP credentials: only the run's own client keys (one per actor index) may connect."""

    def __init__(self, keys: set[bytes]) -> None:
        self.keys = keys

    def callback(self, domain: str, key: bytes) -> bool:
        return key in self.keys


class TrajectoryStream:
    """A bound PULL socket that yields validated rollouts; a context manager that closes socket and
    context on exit, also when opening failed halfway.

    With ``curve``, the stream is encrypted and authenticated: a server key pair and one client key
    pair per actor index are made for the run, a ZAP handler admits only those client keys, and a
    message is accepted only from the key of the actor index it names."""

    def __init__(self, *, wire: WireSpec, bind_address: str, curve: bool, hwm: int,
                 on_reject: Callable[[str], None] | None = None, host: str | None = None,
                 receive_budget_s: float = 0.25) -> None:
        self.wire, self.bind_address, self.curve, self.hwm = wire, bind_address, curve, hwm
        self.rejects = RejectCounter(STREAM_REJECT_REASONS)
        self._on_reject = on_reject
        self._host, self.receive_budget_s = host, receive_budget_s
        self._ctx = self._sock = self._auth = None
        self.endpoint: str | None = None
        self._server_public: bytes | None = None
        self._clients: dict[int, tuple[bytes, bytes]] = {}
        self._actor_of_key: dict[str, int] = {}

    def client_keys(self, actor: int) -> dict | None:
        """What actor ``actor`` needs to connect (None without CURVE)."""
        if not self.curve:
            return None
        public, secret = self._clients[actor]
        return {"server_public": self._server_public, "client_public": public, "client_secret": secret}

    def __enter__(self) -> "TrajectoryStream":
        try:
            self._open()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _open(self) -> None:
        import zmq
        self._ctx = zmq.Context()
        sock = self._sock = self._ctx.socket(zmq.PULL)
        sock.setsockopt(zmq.RCVHWM, self.hwm)
        # beyond this ZeroMQ itself drops the message and the connection; between max_bytes and
        # this the decoder rejects it and counts it as "oversize"
        sock.setsockopt(zmq.MAXMSGSIZE, self.wire.max_bytes * 8)
        sock.setsockopt(zmq.LINGER, 0)
        if self.curve:
            if not zmq.has("curve"):
                raise StreamError("CURVE was asked for but this libzmq was built without CURVE support")
            from zmq.auth.thread import ThreadAuthenticator
            self._server_public, server_secret = zmq.curve_keypair()
            self._clients = {i: zmq.curve_keypair() for i in range(self.wire.num_actors)}
            self._actor_of_key = {pub.decode("ascii"): i for i, (pub, _) in self._clients.items()}
            self._auth = ThreadAuthenticator(self._ctx)
            self._auth.start()
            self._auth.configure_curve_callback("*", credentials_provider=_KnownKeys(
                {pub for pub, _ in self._clients.values()}))
            sock.curve_server = True
            sock.curve_secretkey = server_secret
            sock.curve_publickey = self._server_public
        port = sock.bind_to_random_port(f"tcp://{self.bind_address}")
        host = self._host or (self.bind_address if self.bind_address not in ("0.0.0.0", "*")
                              else socket.gethostbyname(socket.gethostname()))
        self.endpoint = f"tcp://{host}:{port}"

    def reject(self, reason: str) -> None:
        self.rejects.add(reason)
        if self._on_reject is not None:
            self._on_reject(reason)

    def receive(self, timeout_ms: int, *, current_version: int) -> list[Rollout]:
        """The messages waiting (after up to ``timeout_ms`` for the first), decoded and validated;
        bad ones are counted and dropped. Returns after ``receive_budget_s`` at the latest, so a
        flood cannot keep the learner here."""
        import zmq
        out: list[Rollout] = []
        if self._sock.poll(timeout_ms) == 0:
            return out
        deadline = time.monotonic() + self.receive_budget_s
        while time.monotonic() < deadline:
            try:
                frame = self._sock.recv(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return out
            try:
                r = decode_rollout(frame.bytes, self.wire, current_version=current_version)
            except WireError as exc:
                self.reject(exc.reason)
                continue
            if self.curve and self._actor_of_key.get(frame.get("User-Id")) != r.actor:
                self.reject("sender")
                continue
            out.append(r)
        return out

    def close(self) -> None:
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None
        if self._ctx is not None:
            self._ctx.term()
            self._ctx = None


@dataclass(frozen=True)
class Round:
    """One rollout call per actor: the weights (an object ref), their version, and the round's
    index, from which each actor's rollout seed is derived."""
    weights_ref: object
    version: int
    index: int


def submit_round(fleet, rnd: Round, cfg: TrainConfig, seed_words: Callable[[int, int], list[int]]) -> None:
    for i in range(cfg.actors):
        fleet.submit(i, rnd.weights_ref, rnd.version, seed_words(rnd.index, i))


def gather_round(fleet, stream: TrajectoryStream, rnd: Round, cfg: TrainConfig, stop,
                 seed_words: Callable[[int, int], list[int]], *, then: Round | None = None,
                 early: dict[int, Rollout] | None = None) -> list[Rollout] | None:
    """Wait for one valid rollout of ``rnd.version`` from every actor (re-asking actors whose call
    failed, with the same weights and seed); return them in actor order. Another version, or a
    second message from an actor, is counted as stale. None if a stop request came first.

    With ``then`` (pipelined mode: the next round, of a newer version), each actor is given its
    part of ``then`` as soon as its rollout of ``rnd`` is in, so that no core waits for the
    round's slowest actor. A rollout of ``then`` that arrives before ``rnd`` is complete is kept
    in ``early`` (a dict carried to the next call), and the next call starts from it. What an
    actor returns does not depend on when it is asked, so the data are the same either way."""
    early = {} if early is None else early
    got: dict[int, Rollout] = {a: r for a, r in early.items() if r.version == rnd.version}
    early.clear()
    launched: set[int] = set()

    def arrived(i: int) -> None:
        if then is not None:
            fleet.submit(i, then.weights_ref, then.version, seed_words(then.index, i))
            launched.add(i)

    for i in sorted(got):
        arrived(i)
    newest = rnd.version if then is None else then.version
    while len(got) < cfg.actors and not stop.set:
        for r in stream.receive(50, current_version=newest):
            if then is not None and r.version == then.version and r.actor in launched and r.actor not in early:
                early[r.actor] = r
                continue
            if r.version != rnd.version or r.actor in got:
                stream.reject("stale")
                continue
            got[r.actor] = r
            arrived(r.actor)
        _, failed = fleet.poll()
        for i in failed:
            if i not in got:
                fleet.submit(i, rnd.weights_ref, rnd.version, seed_words(rnd.index, i))
            elif i in launched and i not in early and not fleet.busy(i):   # its call of ``then`` failed
                arrived(i)
    if len(got) < cfg.actors:
        return None
    fleet.poll()
    return [got[i] for i in sorted(got)]


def collect_sync(fleet, stream: TrajectoryStream, weights_ref, version: int, cfg: TrainConfig, stop,
                 seed_words: Callable[[int, int], list[int]]) -> list[Rollout] | None:
    """sync: one round at ``version`` (its index is the version), gathered at once: exact
    on-policy data. None if a stop request came first."""
    rnd = Round(weights_ref, version, version)
    submit_round(fleet, rnd, cfg, seed_words)
    return gather_round(fleet, stream, rnd, cfg, stop, seed_words)


def collect_async(fleet, stream: TrajectoryStream, pending: deque, weights_ref, version: int, cfg: TrainConfig,
                  stop) -> list[Rollout] | None:
    """Keep one rollout call in flight per actor with the newest weights; return the first
    ``actors`` accepted rollouts no more than ``max_policy_lag`` versions old (the rest stay in
    ``pending`` for the next iteration). None if a stop request came first."""
    for i in range(cfg.actors):
        if not fleet.busy(i):
            fleet.submit(i, weights_ref, version, None)
    while len(pending) < cfg.actors and not stop.set:
        for r in stream.receive(20, current_version=version):
            if version - r.version > cfg.max_policy_lag:
                stream.reject("stale")
            else:
                pending.append(r)
        acks, failed = fleet.poll()
        for i in [a["actor"] for a in acks] + failed:
            if not fleet.busy(i):
                fleet.submit(i, weights_ref, version, None)
    if len(pending) < cfg.actors:
        return None
    return [pending.popleft() for _ in range(cfg.actors)]
