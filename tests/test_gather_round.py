"""Pipelined gathering: each actor starts its part of the next round as soon as its rollout of
this round is in; early rollouts of the next round are kept for it; failures are re-asked."""

from __future__ import annotations

from types import SimpleNamespace

from learner.runtime.stream import Round, gather_round


class _Fleet:
    def __init__(self):
        self.calls = []          # (actor, version, round index)
        self.failures = []       # batches of actors whose call fails at the next poll
        self.inflight = {}

    def submit(self, i, weights_ref, version, seed):
        self.calls.append((i, version, seed))
        self.inflight[i] = self.inflight.get(i, 0) + 1

    def busy(self, i):
        return self.inflight.get(i, 0) > 0

    def poll(self):
        failed = self.failures.pop(0) if self.failures else []
        for i in failed:
            self.inflight[i] -= 1
        return [], failed


class _Stream:
    def __init__(self, batches):
        self.batches, self.rejected, self.versions = list(batches), [], []

    def receive(self, timeout_ms, *, current_version):
        self.versions.append(current_version)
        return self.batches.pop(0) if self.batches else []

    def reject(self, reason):
        self.rejected.append(reason)


def _r(actor, version):
    return SimpleNamespace(actor=actor, version=version)


CFG = SimpleNamespace(actors=3)
STOP = SimpleNamespace(set=False)


def _seed(index, actor):
    return index


def test_actors_start_the_next_round_on_arrival_and_early_rollouts_wait_for_it():
    a, b, c = Round("wa", 1, 10), Round("wb", 2, 11), Round("wc", 3, 12)
    fleet, early = _Fleet(), {}
    stream = _Stream([[_r(0, 1)], [_r(0, 2), _r(1, 1)], [_r(2, 1)]])
    batch = gather_round(fleet, stream, a, CFG, STOP, _seed, then=b, early=early)
    assert [(r.actor, r.version) for r in batch] == [(0, 1), (1, 1), (2, 1)]
    assert fleet.calls == [(0, 2, 11), (1, 2, 11), (2, 2, 11)]      # b, in arrival order
    assert list(early) == [0] and early[0].version == 2 and not stream.rejected
    assert set(stream.versions) == {2}                                # b's version is not "from the future"
    # the next gather starts from actor 0's early rollout of b: c goes to actor 0 at once
    stream.batches = [[_r(2, 2), _r(1, 2)]]
    batch = gather_round(fleet, stream, b, CFG, STOP, _seed, then=c, early=early)
    assert [(r.actor, r.version) for r in batch] == [(0, 2), (1, 2), (2, 2)]
    assert fleet.calls[3:] == [(0, 3, 12), (2, 3, 12), (1, 3, 12)] and not early


def test_without_a_next_round_anything_but_this_round_is_stale():
    a = Round("wa", 1, 10)
    fleet, stream = _Fleet(), _Stream([[_r(0, 1), _r(0, 1)], [_r(1, 0), _r(1, 1), _r(2, 1)]])
    batch = gather_round(fleet, stream, a, CFG, STOP, _seed)
    assert [r.actor for r in batch] == [0, 1, 2] and fleet.calls == []
    assert stream.rejected == ["stale", "stale"]


def test_a_failed_call_is_asked_again_for_the_round_it_belonged_to():
    a, b = Round("wa", 1, 10), Round("wb", 2, 11)
    fleet, early = _Fleet(), {}
    for i in range(3):
        fleet.submit(i, "wa", 1, 10)      # round a in flight
    fleet.calls.clear()
    # actor 2's call of a fails before it sent anything; actor 0's call of b fails after its a came in
    stream = _Stream([[_r(0, 1)], [_r(1, 1)], [], [_r(2, 1)]])
    fleet.failures = [[], [2], [0]]
    fleet.inflight[0] -= 1                # its call of a has answered
    batch = gather_round(fleet, stream, a, CFG, STOP, _seed, then=b, early=early)
    assert [r.actor for r in batch] == [0, 1, 2]
    assert fleet.calls == [(0, 2, 11), (1, 2, 11), (2, 1, 10), (0, 2, 11), (2, 2, 11)]


def test_a_stop_request_returns_nothing():
    a = Round("wa", 1, 10)
    assert gather_round(_Fleet(), _Stream([]), a, CFG, SimpleNamespace(set=True), _seed) is None
