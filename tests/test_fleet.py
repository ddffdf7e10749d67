"""The fleet's failure accounting without Ray: a death is counted once however many calls fail
while the actor restarts, and an actor is replaced when Ray's restart budget is spent or when
its calls keep failing."""

from __future__ import annotations

from collections import Counter
from types import SimpleNamespace

from common.config import TrainConfig
from learner.runtime.fleet import REPLACE_AFTER_STREAK, Fleet


class _Exceptions:
    class RayActorError(Exception):
        pass

    class ActorUnavailableError(RayActorError):
        pass

    class RayTaskError(Exception):
        pass


class FakeRay:
    """Calls are string refs; ``results[ref]`` is an ack dict or an exception to raise."""

    exceptions = _Exceptions

    def __init__(self) -> None:
        self.results: dict = {}
        self.killed: list = []

    def wait(self, refs, num_returns, timeout):
        return [r for r in refs if r in self.results], []

    def get(self, ref):
        out = self.results.pop(ref)
        if isinstance(out, Exception):
            raise out
        return out

    def kill(self, handle, no_restart):
        self.killed.append((handle, no_restart))


def make_fleet(max_restarts: int = 3) -> tuple[Fleet, FakeRay, list[str]]:
    fleet = object.__new__(Fleet)
    ray, logs, counter = FakeRay(), [], Counter()
    fleet.ray, fleet.cfg, fleet.log = ray, TrainConfig(max_restarts=max_restarts, actor_timeout_s=60.0), logs.append
    fleet.tel = SimpleNamespace(actor_restarts=SimpleNamespace(
        labels=lambda actor: SimpleNamespace(inc=lambda: counter.update([actor]))))
    fleet.counter = counter
    made = Counter()

    def new(i):
        made[i] += 1
        return f"actor{i}-gen{made[i]}"
    fleet._new = new
    fleet.handles = [new(0), new(1)]
    fleet.inflight, fleet.restarts, fleet.replacements = {}, 0, 0
    fleet.pids, fleet.failures, fleet.streak, fleet.nodes, fleet.death_counted = {}, {}, {}, {}, {}
    return fleet, ray, logs


def call(fleet: Fleet, ray: FakeRay, i: int, result, n=[0]) -> None:
    n[0] += 1
    ref = f"ref{n[0]}"
    fleet.inflight[ref] = (i, 1e18)     # submitted "in the future": never times out here
    ray.results[ref] = result
    fleet.poll()


def ok(i: int, pid: int | None = None) -> dict:
    return {"pid": 100 + i if pid is None else pid, "node": None, "actor": i}


def test_calls_failing_while_an_actor_restarts_are_one_death():
    fleet, ray, logs = make_fleet()
    call(fleet, ray, 0, ok(0))
    call(fleet, ray, 0, ray.exceptions.RayActorError("died"))
    call(fleet, ray, 0, ray.exceptions.ActorUnavailableError("restarting"))
    call(fleet, ray, 0, ray.exceptions.ActorUnavailableError("restarting"))
    assert fleet.restarts == 1 and fleet.counter["0"] == 1 and fleet.replacements == 0
    assert "unavailable" in logs[-1] and "trying again" in logs[-1]
    call(fleet, ray, 0, ok(0))                      # back: the next failure is a new death
    call(fleet, ray, 0, ray.exceptions.RayActorError("died again"))
    call(fleet, ray, 1, ray.exceptions.RayActorError("other actor"))
    assert fleet.restarts == 3 and fleet.counter == Counter({"0": 2, "1": 1})
    assert fleet.failures == {0: 2, 1: 1}


def test_an_actor_past_its_restart_budget_is_replaced_with_a_fresh_budget():
    fleet, ray, logs = make_fleet(max_restarts=1)
    for _ in range(2):
        call(fleet, ray, 0, ok(0))
        call(fleet, ray, 0, ray.exceptions.RayActorError("died"))
    assert fleet.restarts == 2 and fleet.replacements == 1
    assert fleet.handles[0] == "actor0-gen2" and ray.killed == [("actor0-gen1", True)]
    assert fleet.failures[0] == 0 and "out of Ray restarts" in logs[-1]


def test_an_actor_whose_calls_keep_failing_is_replaced():
    fleet, ray, logs = make_fleet(max_restarts=100)
    call(fleet, ray, 1, ok(1))
    for k in range(REPLACE_AFTER_STREAK):
        assert fleet.replacements == 0, k
        call(fleet, ray, 1, ray.exceptions.RayActorError("still dead"))
    assert fleet.replacements == 1 and fleet.restarts == 1
    assert fleet.handles[1] == "actor1-gen2" and "in a row, replaced" in logs[-1]
    call(fleet, ray, 1, ray.exceptions.RayActorError("the new one died"))
    assert fleet.restarts == 2


def test_a_rollout_that_raises_is_not_a_death():
    fleet, ray, logs = make_fleet()
    call(fleet, ray, 0, ray.exceptions.RayTaskError("bug in rollout"))
    assert fleet.restarts == 0 and fleet.replacements == 0 and "rollout raised" in logs[-1]


def test_unavailable_alone_is_not_a_restart():
    """Under load Ray may call a live actor unavailable for a moment: its next answer comes from
    the same process, and nothing is counted."""
    fleet, ray, logs = make_fleet()
    call(fleet, ray, 0, ok(0))
    for _ in range(2):
        call(fleet, ray, 0, ray.exceptions.ActorUnavailableError("busy"))
    call(fleet, ray, 0, ok(0))
    call(fleet, ray, 0, ray.exceptions.ActorUnavailableError("busy again"))
    call(fleet, ray, 0, ok(0))
    assert fleet.restarts == 0 and fleet.counter == Counter() and fleet.replacements == 0


def test_a_restart_seen_only_as_unavailable_counts_once_by_its_new_process():
    fleet, ray, logs = make_fleet()
    call(fleet, ray, 0, ok(0, pid=500))
    call(fleet, ray, 0, ray.exceptions.ActorUnavailableError("restarting"))
    call(fleet, ray, 0, ok(0, pid=501))            # back in a new process: that was a restart
    assert fleet.restarts == 1 and fleet.counter["0"] == 1 and "new process" in logs[-1]
    call(fleet, ray, 0, ok(0, pid=501))
    assert fleet.restarts == 1


def test_a_death_and_its_new_process_count_once():
    fleet, ray, logs = make_fleet()
    call(fleet, ray, 1, ok(1, pid=600))
    call(fleet, ray, 1, ray.exceptions.RayActorError("killed"))
    call(fleet, ray, 1, ray.exceptions.ActorUnavailableError("restarting"))
    call(fleet, ray, 1, ok(1, pid=601))
    assert fleet.restarts == 1 and fleet.counter == Counter({"1": 1})


def test_an_actor_that_stays_unavailable_is_replaced_and_counted_once():
    fleet, ray, logs = make_fleet()
    call(fleet, ray, 0, ok(0, pid=700))
    for _ in range(REPLACE_AFTER_STREAK):
        call(fleet, ray, 0, ray.exceptions.ActorUnavailableError("gone quiet"))
    assert fleet.replacements == 1 and fleet.restarts == 1 and fleet.handles[0] == "actor0-gen2"
    call(fleet, ray, 0, ok(0, pid=701))            # the replacement's first answer: not another restart
    assert fleet.restarts == 1
