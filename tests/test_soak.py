"""The soak: ``mmgail train`` in Ray local mode for a long time with an actor killed every few
minutes and a fuzzer sending 100 messages/s into the learner's socket. It must never stall for
more than 10 s, its process tree's memory must not grow more than 5 % after the warm-up, and
every kill and every rejected message must be counted.

Not in the default suite (``-m slow``); ``MMGAIL_SOAK_MINUTES`` sets the length (default 45) and
``MMGAIL_SOAK_JSON`` a file for the summary. Run: ``.venv/bin/python -m pytest -m slow
tests/test_soak.py -s``.
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tree_rss(pid: int) -> int:
    from learner.runtime.watchdog import process_tree
    page = os.sysconf("SC_PAGE_SIZE")
    total = 0
    for p in [pid, *process_tree(pid)]:
        try:
            with open(f"/proc/{p}/statm") as fh:
                total += int(fh.read().split()[1]) * page
        except OSError:
            pass
    return total


def _tree_pss(pid: int) -> int:
    """Proportional set size of the tree: a page shared by k processes counts 1/k in each (the
    object store's pages, mapped by every actor, count once in total, not once per actor)."""
    from learner.runtime.watchdog import process_tree
    total = 0
    for p in [pid, *process_tree(pid)]:
        try:
            for line in Path(f"/proc/{p}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total += int(line.split()[1]) * 1024
                    break
        except OSError:
            pass
    return total


def _actor_pids(pid: int) -> list[int]:
    from learner.runtime.watchdog import process_tree
    out = []
    for p in process_tree(pid):
        try:
            if b"RolloutActor" in Path(f"/proc/{p}/cmdline").read_bytes():
                out.append(p)
        except OSError:
            pass
    return out


def _fuzz_messages(rng: random.Random):
    """Endless bad messages: random bytes, mutated valid rollouts, absurd values, other actors."""
    import msgpack

    from common.trajectory import Rollout
    from common.wire import encode_rollout
    T, B = 128, 1
    base = Rollout(actor=0, version=0, obs=np.zeros((T, B, 10), np.float32), actions=np.zeros((T, B, 2), np.float32),
                   logp=np.zeros((T, B), np.float32), dones=np.zeros((T, B), bool),
                   window_idx=np.zeros((T, B), np.int64), eps=np.zeros((T, B, 2), np.float32),
                   last_obs=np.zeros((B, 10), np.float32), episode_lengths=np.zeros(0, np.int64))
    while True:
        kind = rng.randrange(4)
        if kind == 0:
            yield bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 400)))
        elif kind == 1:
            field = rng.choice(["obs", "actions", "logp", "eps", "last_obs"])
            a = getattr(base, field).copy()
            a.flat[rng.randrange(a.size)] = rng.choice([3e38, -3e38, 1e20, float("nan")])
            yield encode_rollout(Rollout(**{**base.__dict__, field: a}))
        elif kind == 2:
            msg = msgpack.unpackb(encode_rollout(base), raw=False)
            msg[rng.choice(["schema", "actor", "version", "kind"])] = rng.choice([-1, 10**9, "x", None])
            yield msgpack.packb(msg)
        else:
            yield encode_rollout(Rollout(**{**base.__dict__, "actor": rng.randrange(9, 10**6)}))


def test_soak(tmp_path):
    minutes = float(os.environ.get("MMGAIL_SOAK_MINUTES", "45"))
    run = tmp_path / "soak"
    port = _free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("RAY_ADDRESS", None)
    proc = subprocess.Popen([sys.executable, "-m", "learner.tools.cli", "train", "--out", str(run),
                             "--iterations", "1000000", "--metrics-port", str(port), "--set", "log_every=50",
                             "--set", "checkpoint_every=200"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    endpoint = None
    for line in proc.stdout:
        if "streaming to tcp://" in line:
            endpoint = line.split("streaming to ")[1].split()[0]
            break
    assert endpoint, "the learner never said where it listens"
    threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()   # drain its output

    import zmq
    stop = threading.Event()
    sent = [0]

    def fuzz():
        ctx = zmq.Context()
        s = ctx.socket(zmq.PUSH)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.SNDHWM, 1000)
        s.connect(endpoint)
        gen = _fuzz_messages(random.Random(7))
        while not stop.is_set():
            try:
                s.send(next(gen), zmq.NOBLOCK)
                sent[0] += 1
            except zmq.Again:
                pass
            time.sleep(0.01)
        s.close()
        ctx.term()

    fuzzer = threading.Thread(target=fuzz, daemon=True)
    fuzzer.start()
    t_end = time.monotonic() + 60 * minutes
    first_kill_s, kill_every_s = min(120.0, 20.0 * minutes), min(180.0, 30.0 * minutes)   # a short run kills too
    kills, rss, next_kill = 0, [], time.monotonic() + first_kill_s
    rng = random.Random(3)
    try:
        while time.monotonic() < t_end:
            assert proc.poll() is None, "the learner died"
            if time.monotonic() >= next_kill:
                pids = _actor_pids(proc.pid)
                if pids:
                    os.kill(rng.choice(pids), signal.SIGKILL)
                    kills += 1
                next_kill = time.monotonic() + kill_every_s
            rss.append((time.monotonic(), _tree_rss(proc.pid), _tree_pss(proc.pid)))
            time.sleep(10)
    finally:
        stop.set()
        fuzzer.join(5)
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(120)
        except subprocess.TimeoutExpired:
            proc.kill()
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    walls = np.array([m["time/wall_s"] for m in lines])
    gaps = np.diff(walls)
    warmup_s = min(300.0, 30.0 * minutes)          # 5 min of a 45-min soak; less for a short smoke run
    warm = [row for row in rss if row[0] - rss[0][0] > warmup_s] or rss
    warm_rss, warm_pss = [row[1] for row in warm], [row[2] for row in warm]
    last = lines[-1]
    summary = {"minutes": minutes, "iterations": last["iteration"], "max_gap_s": float(gaps.max()),
               "actors_killed": kills, "actor_restarts_counted": last.get("actors/restarts"),
               "messages_sent": sent[0], "messages_rejected": last.get("stream/rejected"),
               "rejected_by_reason": {k.split("/")[-1]: v for k, v in last.items() if k.startswith("stream/rejected/")},
               "rss_after_warmup_first_mb": warm_rss[0] / 2**20, "rss_after_warmup_max_mb": max(warm_rss) / 2**20,
               "rss_growth": max(warm_rss) / warm_rss[0] - 1.0,
               "pss_after_warmup_first_mb": warm_pss[0] / 2**20, "pss_after_warmup_max_mb": max(warm_pss) / 2**20,
               "pss_growth": max(warm_pss) / warm_pss[0] - 1.0}
    print(json.dumps(summary, indent=2))
    if os.environ.get("MMGAIL_SOAK_JSON"):
        Path(os.environ["MMGAIL_SOAK_JSON"]).write_text(json.dumps(summary, indent=2) + "\n")
    assert summary["max_gap_s"] <= 10.0
    assert summary["rss_growth"] < 0.05
    assert summary["pss_growth"] < 0.05
    assert kills >= 1 and sent[0] >= 100, (kills, sent[0])     # the checks below are about something
    assert summary["actor_restarts_counted"] >= kills
    # every fuzz message is rejected and counted (none is valid); a few may still be in flight
    assert summary["messages_rejected"] >= 0.95 * sent[0]
