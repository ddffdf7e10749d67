"""The learner's trajectory stream without Ray: bind, receive with validation, one reject counter,
sync/async collection against a fake fleet, and closing on every path."""

from __future__ import annotations

import time
from collections import deque
from types import SimpleNamespace

import pytest
import zmq

from common.wire import encode_rollout
from learner.runtime.stream import STREAM_REJECT_REASONS, TrajectoryStream, collect_async, collect_sync
from tests.test_wire import SPEC, make_rollout


def _push(endpoint: str, *messages: bytes, keys: dict | None = None) -> None:
    """Send ``messages`` from a fresh PUSH socket (a CURVE client with ``keys``) and close it."""
    ctx = zmq.Context()
    s = ctx.socket(zmq.PUSH)
    if keys is not None:
        s.curve_secretkey, s.curve_publickey, s.curve_serverkey = (keys["client_secret"], keys["client_public"],
                                                                   keys["server_public"])
    s.setsockopt(zmq.LINGER, 2000 if keys is None else 500)
    s.connect(endpoint)
    for m in messages:
        s.send(m)
    s.close()
    ctx.term()


def _receive_all(stream: TrajectoryStream, n: int, version: int = 6, budget_s: float = 5.0) -> list:
    got, t0 = [], time.monotonic()
    while len(got) + stream.rejects.total < n and time.monotonic() - t0 < budget_s:
        got += stream.receive(50, current_version=version)
    return got


def test_receive_validates_and_counts_rejects_through_one_counter():
    seen = []
    with TrajectoryStream(wire=SPEC, bind_address="127.0.0.1", curve=False, hwm=16, on_reject=seen.append) as st:
        assert st.endpoint.startswith("tcp://127.0.0.1:") and st.client_keys(0) is None
        _push(st.endpoint, encode_rollout(make_rollout(actor=1)), b"\x00not msgpack", encode_rollout(make_rollout(actor=2)))
        got = _receive_all(st, 3)
        assert sorted(r.actor for r in got) == [1, 2]
        counts = st.rejects.counts()
        assert counts["garbage"] == 1 and sum(counts.values()) == 1 and seen == ["garbage"]
        st.reject("stale")
        assert st.rejects.counts()["stale"] == 1 and seen[-1] == "stale"
        assert set(counts) == set(STREAM_REJECT_REASONS)
    assert st._sock is None and st._ctx is None


def test_a_failed_bind_leaves_nothing_open():
    st = TrajectoryStream(wire=SPEC, bind_address="256.0.0.1", curve=False, hwm=4)
    with pytest.raises(zmq.ZMQError):
        st.__enter__()
    assert st._sock is None and st._ctx is None


def test_curve_admits_only_the_run_keys_and_each_key_speaks_for_its_own_actor():
    if not zmq.has("curve"):
        pytest.skip("libzmq without CURVE")
    with TrajectoryStream(wire=SPEC, bind_address="127.0.0.1", curve=True, hwm=16) as st:
        k0, k1 = st.client_keys(0), st.client_keys(1)
        assert k0["client_public"] != k1["client_public"] and k0["server_public"] == k1["server_public"]
        _push(st.endpoint, encode_rollout(make_rollout(actor=0)), keys=k0)
        _push(st.endpoint, encode_rollout(make_rollout(actor=0)), keys=k1)     # actor 1's key, actor 0's name
        got = _receive_all(st, 2)
        assert [r.actor for r in got] == [0] and st.rejects.counts()["sender"] == 1
        # a client with a key pair of its own is refused at the handshake: nothing arrives
        public, secret = zmq.curve_keypair()
        _push(st.endpoint, encode_rollout(make_rollout(actor=2)),
              keys={"client_secret": secret, "client_public": public, "server_public": k0["server_public"]})
        late, t0 = [], time.monotonic()
        while time.monotonic() - t0 < 1.5:          # it would arrive within milliseconds if admitted
            late += st.receive(50, current_version=6)
        assert late == [] and st.rejects.total == 1


def test_receive_returns_within_its_budget_under_a_flood():
    with TrajectoryStream(wire=SPEC, bind_address="127.0.0.1", curve=False, hwm=100000,
                          receive_budget_s=0.05) as st:
        _push(st.endpoint, *([b"\x00junk"] * 20000))
        t0 = time.monotonic()
        st.receive(1000, current_version=6)
        assert time.monotonic() - t0 < 0.5
        assert 0 < st.rejects.counts()["garbage"] < 20000


class FakeFleet:
    """Submitting a rollout call makes the 'actor' push its rollout to the stream at once."""

    def __init__(self, endpoint: str, duplicate_of: int | None = None) -> None:
        self.endpoint, self.calls, self.duplicate_of = endpoint, [], duplicate_of
        self.ray = SimpleNamespace()

    def submit(self, i, weights_ref, version, seed_words) -> None:
        self.calls.append((i, version, seed_words))
        msgs = [encode_rollout(make_rollout(actor=i, version=version))]
        if i == self.duplicate_of:
            msgs.append(msgs[0])
        _push(self.endpoint, *msgs)

    def poll(self):
        return [], []

    def busy(self, i: int) -> bool:
        return False


def test_collect_sync_takes_one_rollout_per_actor_in_actor_order_and_counts_duplicates():
    cfg = SimpleNamespace(actors=3, max_policy_lag=2)
    stop = SimpleNamespace(set=False)
    with TrajectoryStream(wire=SPEC, bind_address="127.0.0.1", curve=False, hwm=16) as st:
        fleet = FakeFleet(st.endpoint, duplicate_of=1)
        batch = collect_sync(fleet, st, None, 6, cfg, stop, lambda v, i: [v, i])
        assert [r.actor for r in batch] == [0, 1, 2]
        assert [c[2] for c in fleet.calls] == [[6, 0], [6, 1], [6, 2]]
        # actor 1's second message came before actor 2's (one PUSH socket per call, in order)
        assert st.rejects.counts()["stale"] == 1


def test_collect_async_returns_none_when_stopped_and_keeps_pending():
    cfg = SimpleNamespace(actors=2, max_policy_lag=1)
    with TrajectoryStream(wire=SPEC, bind_address="127.0.0.1", curve=False, hwm=16) as st:
        fleet = FakeFleet(st.endpoint)
        pending: deque = deque()
        batch = collect_async(fleet, st, pending, None, 6, cfg, SimpleNamespace(set=False))
        assert len(batch) == 2 and {r.version for r in batch} == {6}
        pending.append(batch[1])            # a rollout left over from an earlier round
        assert collect_async(fleet, st, pending, None, 6, cfg, SimpleNamespace(set=True)) is None
        assert list(pending) == [batch[1]]  # a stop keeps it for the next call
        again = collect_async(fleet, st, pending, None, 6, cfg, SimpleNamespace(set=False))
        assert again[0] is batch[1] and len(again) == 2   # the oldest first


@pytest.mark.parametrize("env", ["circle", "traffic"])
def test_real_rollouts_are_plausible_under_the_task_bounds(env):
    """The bounds reject absurd values, never a real rollout (here 2,048 steps of each task with a
    fresh policy, whose actions are the most spread out)."""
    from actors.worker import RolloutWorker
    from common.config import TrainConfig
    from common.expert_arrays import build_expert_arrays
    from common.wire import WireSpec, decode_rollout
    from tests.learner_helper import Learner
    from learner.data.task import load_task
    from learner.runtime.stream import plausibility_bounds
    cfg = TrainConfig(env=env, demos_per_mode=8, eval_trajectories=3)
    task = load_task(cfg)
    expert = build_expert_arrays(task.train, window=cfg.window, history=task.spec.history)
    learner = Learner(cfg, task.spec, expert)
    bounds = plausibility_bounds(cfg, task.spec)
    wire = WireSpec(obs_dim=task.spec.obs_dim, act_dim=task.spec.act_dim, latent_dim=cfg.latent_dim, num_actors=1,
                    num_windows=expert.num_windows, **bounds)
    w = RolloutWorker(spec=task.spec, expert=expert, num_envs=4, latent_dim=cfg.latent_dim, actor_index=0, seed=1)
    w.set_weights(learner.actor_weights(), 0)
    for _ in range(4):
        decode_rollout(encode_rollout(w.rollout(128)), wire, current_version=0)
    assert bounds["obs_abs_max"] < 10 and bounds["logp_max"] <= 20


def test_cluster_mode_defaults_to_curve_and_refuses_ray_without_auth(monkeypatch):
    from common.config import TrainConfig
    from learner.runtime.ray_service import RayRuntimeError, _stream_security
    monkeypatch.delenv("RAY_AUTH_MODE", raising=False)
    assert _stream_security(TrainConfig(), cluster=True) is True
    assert _stream_security(TrainConfig(allow_plain_stream=True), cluster=True) is False
    assert _stream_security(TrainConfig(), cluster=False) is False
    assert _stream_security(TrainConfig(curve=True), cluster=False) is True
    monkeypatch.setenv("RAY_AUTH_MODE", "disabled")
    with pytest.raises(RayRuntimeError, match="allow_unauthenticated_ray"):
        _stream_security(TrainConfig(), cluster=True)
    assert _stream_security(TrainConfig(allow_unauthenticated_ray=True), cluster=True) is True
    assert _stream_security(TrainConfig(), cluster=False) is False      # local mode: loopback, Ray's own
