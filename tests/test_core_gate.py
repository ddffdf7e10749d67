"""The local-mode core gate: no more holders at once than lock files, whoever asks."""

from __future__ import annotations

import threading
import time

import pytest

from actors.ray_actor import CoreGate


def test_a_holder_takes_a_free_lock_and_waits_only_when_every_lock_is_held(tmp_path):
    paths = [str(tmp_path / "core0"), str(tmp_path / "core1")]
    a, b, c = CoreGate(paths, 0), CoreGate(paths, 0), CoreGate(paths, 1)
    a.__enter__()
    b.__enter__()                    # its own lock (0) is held: it takes the free one
    assert a._held != b._held
    entered = threading.Event()

    def third():
        with c:
            entered.set()

    t = threading.Thread(target=third)
    t.start()
    assert not entered.wait(0.3)     # both held: the third waits
    b.__exit__(None, None, None)     # b held lock 1, c's own: c gets in
    assert entered.wait(5)
    t.join(5)
    a.__exit__(None, None, None)
    for g in (a, b, c):
        g.close()


def test_never_more_holders_at_once_than_locks(tmp_path):
    paths = [str(tmp_path / f"core{k}") for k in range(2)]
    inside, peak, lock = [0], [0], threading.Lock()

    def work(i):
        gate = CoreGate(paths, i)
        for _ in range(20):
            with gate:
                with lock:
                    inside[0] += 1
                    peak[0] = max(peak[0], inside[0])
                time.sleep(0.001)
                with lock:
                    inside[0] -= 1
        gate.close()

    threads = [threading.Thread(target=work, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert peak[0] == 2 and inside[0] == 0


def test_a_gate_needs_a_lock_file():
    with pytest.raises(ValueError, match="at least one"):
        CoreGate([], 0)


def test_the_gate_is_a_default_of_the_simulator_tasks_only():
    from common.config import TrainConfig
    on = {env: TrainConfig.load(None, [], env=env).actor_gate
          for env in ("circle", "traffic", "motion", "maze3", "highway-styles", "gym:Pendulum-v1")}
    assert on == {"circle": False, "traffic": False, "motion": False, "maze3": True, "highway-styles": True,
                  "gym:Pendulum-v1": True}
    assert TrainConfig.load(None, ["actor_gate=false"], env="maze3").actor_gate is False
