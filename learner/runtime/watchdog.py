"""The local-mode watchdog: a small process that outlives a learner killed with SIGKILL and ends
the Ray processes that learner started, by PID.

Ray's own processes of a local cluster are descendants of the learner. When the learner dies
without ``ray.shutdown()`` (SIGKILL, OOM killer), some of them (the dashboard and runtime-env
agents) stay alive, orphaned, and ignore SIGTERM. The watchdog records the learner's process tree
every second while it lives (PID and start time, so a reused PID is never touched) and, once the
learner is gone, sends SIGKILL to every recorded process still running. A learner that stops
normally stops its watchdog first.

Run as ``python -m learner.runtime.watchdog LEARNER_PID``; started by the Ray runtime only when it
started Ray itself (local mode), never in cluster mode.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

POLL_S = 1.0


def _stat(pid: int) -> tuple[int, str, int] | None:
    """(parent pid, state, start time in clock ticks) of a process, or None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return int(fields[1]), fields[0], int(fields[19])
    except (OSError, IndexError, ValueError):
        return None


def process_tree(root: int) -> dict[int, int]:
    """{pid: start time} of ``root``'s descendants (not ``root`` itself), from /proc."""
    children: dict[int, list[int]] = {}
    starts: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            st = _stat(int(d))
            if st is not None:
                children.setdefault(st[0], []).append(int(d))
                starts[int(d)] = st[2]
    out, stack = {}, list(children.get(root, []))
    while stack:
        p = stack.pop()
        out[p] = starts[p]
        stack.extend(children.get(p, []))
    return out


def alive(pid: int, start: int) -> bool:
    st = _stat(pid)
    return st is not None and st[2] == start and st[1] != "Z"


def watch(learner: int) -> int:
    me = os.getpid()
    seen: dict[int, int] = {}
    learner_start = (_stat(learner) or (0, "", -1))[2]
    while alive(learner, learner_start):
        seen.update({p: s for p, s in process_tree(learner).items() if p != me})
        time.sleep(POLL_S)
    killed = 0
    for pid, start in seen.items():
        if alive(pid, start):
            try:
                os.kill(pid, signal.SIGKILL)
                killed += 1
            except OSError:
                pass
    return killed


def start_watchdog() -> subprocess.Popen:
    """Watch this process; the caller stops it (``stop_watchdog``) once Ray is shut down."""
    return subprocess.Popen([sys.executable, "-m", "learner.runtime.watchdog", str(os.getpid())],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def stop_watchdog(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()


if __name__ == "__main__":
    sys.exit(0 if watch(int(sys.argv[1])) >= 0 else 1)
