"""Integration tests of the Ray runtime against one shared local Ray cluster (num_cpus=2)."""
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch

from common.config import TrainConfig
from common.trajectory import Rollout
from common.wire import encode_rollout

pytestmark = pytest.mark.ray

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def ray_cluster():
    from learner.runtime.ray_service import prepare_local_ray_env
    prepare_local_ray_env()
    import ray
    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    yield ray
    ray.shutdown()


def tiny(**kw):
    base = dict(runtime="ray", demos_per_mode=16, actors=8, horizon=32, minibatch=64, disc_minibatch=64,
                iterations=4, metrics_port=-1, checkpoint_every=2, log_every=1, eval_trajectories=6,
                eval_samples=4, seed=3)
    base.update(kw)
    return TrainConfig(**base)


def _lines(run_dir):
    return [json.loads(x) for x in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]


def test_short_run_with_8_actors(ray_cluster, tmp_path):
    from learner.runtime.ray_service import train_ray
    m = train_ray(tiny(), tmp_path / "r", log=lambda s: None)
    assert m["iteration"] == 4 and m["env_steps"] == 4 * 8 * 32
    assert m["policy/lag"] == 1.0            # the default mode, pipelined: one version behind
    assert [x["policy/lag"] for x in _lines(tmp_path / "r")] == [0.0, 1.0, 1.0, 1.0]
    assert [x["iteration"] for x in _lines(tmp_path / "r")] == [1, 2, 3, 4]
    assert sorted(p.name for p in (tmp_path / "r" / "checkpoints").iterdir()) == ["ckpt_00000002.pt", "ckpt_00000004.pt"]


def test_motion_task_and_a_prior_latent_baseline_run_on_ray(ray_cluster, tmp_path):
    """The motion task (custom spec with start points, 8-dim manifold) and gail (z from the prior,
    flagged in the published weights) both go through the actors and the wire."""
    from learner.runtime.ray_service import train_ray
    m = train_ray(tiny(env="motion", motion_clips_per_mode=6, motion_clip_frames=48, manifold_epochs=1,
                       manifold_hidden=32, iterations=2), tmp_path / "motion", log=lambda s: None)
    assert m["iteration"] == 2 and (tmp_path / "motion" / "manifold.pt").is_file()
    g = train_ray(tiny(model="gail", iterations=2), tmp_path / "gail", log=lambda s: None)
    assert g["iteration"] == 2 and "loss/cvae_nll" not in g


def test_async_mode_runs_and_bounds_lag(ray_cluster, tmp_path):
    from learner.runtime.ray_service import train_ray
    m = train_ray(tiny(mode="async", max_policy_lag=2, iterations=5), tmp_path / "r", log=lambda s: None)
    assert m["iteration"] == 5
    assert all(x["policy/lag"] <= 2 for x in _lines(tmp_path / "r"))


def test_killed_actors_are_restarted_and_training_continues(ray_cluster, tmp_path):
    from learner.runtime.ray_service import train_ray
    seen = {}

    def ready(info):
        seen["fleet"] = info["fleet"]

    def on_it(it, m):
        fleet = seen["fleet"]
        if it == 1:
            ray_cluster.kill(fleet.handles[0], no_restart=False)
        if it == 3:
            os.kill(fleet.pids[1], signal.SIGKILL)

    m = train_ray(tiny(iterations=6, actor_timeout_s=60), tmp_path / "r", log=lambda s: None,
                  on_ready=ready, on_iteration=on_it)
    assert m["iteration"] == 6
    assert m["actors/restarts"] >= 2


def _bad_messages(oversize_bytes, spec_obs=10):
    good = Rollout(actor=0, version=0, obs=np.zeros((32, 1, spec_obs), np.float32), actions=np.zeros((32, 1, 2), np.float32),
                   logp=np.zeros((32, 1), np.float32), dones=np.zeros((32, 1), bool),
                   window_idx=np.zeros((32, 1), np.int64), eps=np.zeros((32, 1, 2), np.float32),
                   last_obs=np.zeros((1, spec_obs), np.float32), episode_lengths=np.zeros(0, np.int64))
    msg = msgpack.unpackb(encode_rollout(good), raw=False)
    wrong_schema = dict(msg, schema=99)
    nan = Rollout(**{**good.__dict__, "logp": np.full((32, 1), np.nan, np.float32)})
    unknown = Rollout(**{**good.__dict__, "actor": 99})
    shapes = Rollout(**{**good.__dict__, "obs": np.zeros((32, 1, 7), np.float32),
                        "last_obs": np.zeros((1, 7), np.float32), "final_obs": np.zeros((0, 7), np.float32)})
    def absurd(field, value, where):
        a = getattr(good, field).copy()
        a[where] = value                 # finite, passes every schema check, would turn an update to NaN
        return encode_rollout(Rollout(**{**good.__dict__, field: a}))
    return {
        "implausible": [absurd("obs", 3e38, (5, 0, 3)), absurd("obs", 1e20, (0, 0, 0)),
                        absurd("actions", 3e38, (2, 0, 1)), absurd("logp", -3e38, (7, 0)),
                        absurd("eps", 3e38, (1, 0, 0)), absurd("last_obs", 3e38, (0, 2))],
        "garbage": b"\x00\xffnot msgpack at all" * 3,
        "schema_version": msgpack.packb(wrong_schema),
        "shape": encode_rollout(shapes),
        "nonfinite": encode_rollout(nan),
        "unknown_actor": encode_rollout(unknown),
        "oversize": b"\x01" * (oversize_bytes),
    }


def test_malformed_messages_are_rejected_and_counted(ray_cluster, tmp_path):
    import zmq
    from learner.data.tasks.circle import spec as circle_spec
    from learner.runtime.ray_service import expected_message_bytes, train_ray
    cfg = tiny(iterations=3)
    # over the decoder's limit (2x the expected size) but under ZeroMQ's own cut-off (8x)
    bad = _bad_messages(oversize_bytes=3 * expected_message_bytes(cfg, circle_spec()))
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)

    def ready(info):
        push.connect(info["endpoint"])
        for payload in bad.values():
            for one in (payload if isinstance(payload, list) else [payload]):
                push.send(one)

    try:
        m = train_ray(cfg, tmp_path / "r", log=lambda s: None, on_ready=ready)
    finally:
        push.close(0)
        ctx.term()
    assert m["iteration"] == 3
    for reason, payload in bad.items():
        want = len(payload) if isinstance(payload, list) else 1
        assert m.get(f"stream/rejected/{reason}", 0) >= want, (reason, {k: v for k, v in m.items() if "rejected" in k})
    from learner.data.checkpoint import load_latest
    nets = load_latest(tmp_path / "r")[1]["learner"]["nets"]
    assert all(torch.isfinite(t).all() for t in nets.values() if t.is_floating_point())


@pytest.mark.parametrize("mode", ["sync", "pipelined"])
def test_mode_is_reproducible(ray_cluster, tmp_path, mode):
    from learner.data.checkpoint import load_latest
    from learner.runtime.ray_service import train_ray
    states, lags, gates = [], [], []
    # the second run without the core gate: when actors step changes nothing that they return
    for name, gate in (("a", True), ("b", False)):
        train_ray(tiny(iterations=3, mode=mode, actor_gate=gate), tmp_path / name, log=lambda s: None,
                  on_ready=lambda info: gates.append(info["fleet"].gate),
                  on_iteration=lambda it, m: lags.append(m["policy/lag"]))
        states.append(load_latest(tmp_path / name)[1]["learner"]["nets"])
    assert len(gates[0]) == 2 and all(p.endswith(f"core{k}") for k, p in enumerate(gates[0])) and gates[1] is None
    assert not Path(gates[0][0]).parent.exists()      # the gate's directory goes with the run
    assert states[0].keys() == states[1].keys()
    for k in states[0]:
        assert torch.equal(states[0][k], states[1][k]), k
    # sync is on-policy; pipelined learns from the round before, one version behind after the first
    assert lags == ([0.0] * 6 if mode == "sync" else [0.0, 1.0, 1.0] * 2)


def test_sigkill_then_resume_continues_iteration_count(ray_cluster, tmp_path):
    address = ray_cluster.get_runtime_context().gcs_address
    run = tmp_path / "r"
    base = [sys.executable, "-m", "learner.tools.cli", "train", "--runtime", "ray", "--address", address,
            "--metrics-port", "-1"]
    # attaching by address is cluster mode: the test cluster has Ray's token auth off (loopback)
    sets = ["--set", "demos_per_mode=16", "--set", "horizon=32", "--set", "checkpoint_every=2",
            "--set", "disc_minibatch=64", "--set", "allow_unauthenticated_ray=true"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(base + ["--out", str(run), "--iterations", "200", *sets], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while time.time() < deadline:
            ck = sorted((run / "checkpoints").glob("ckpt_*.pt")) if (run / "checkpoints").exists() else []
            if ck and int(ck[-1].stem.split("_")[1]) >= 4:
                break
            time.sleep(0.5)
        else:
            pytest.fail("no checkpoint at iteration >= 4 within 240 s")
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    last = max(int(p.stem.split("_")[1]) for p in (run / "checkpoints").glob("ckpt_*.pt"))
    target = last + 3
    done = subprocess.run(base + ["--resume", str(run), "--iterations", str(target),
                                  "--set", "allow_unauthenticated_ray=true"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    its = [x["iteration"] for x in _lines(run)]
    assert its == list(range(1, target + 1))
    assert f"resumed from" in done.stdout and f"at iteration {last}" in done.stdout


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_real_prometheus_scrapes_growing_env_steps(ray_cluster, tmp_path):
    prom = shutil.which("prometheus")
    if prom is None:
        if os.environ.get("CI"):
            pytest.fail("prometheus is not installed (.ci/run installs Debian's package)")
        pytest.skip("prometheus binary not installed")
    from learner.runtime.ray_service import train_ray
    mport, pport = _free_port(), _free_port()
    cfg_file = tmp_path / "prometheus.yml"
    cfg_file.write_text(
        "global:\n  scrape_interval: 1s\nscrape_configs:\n  - job_name: mmgail\n    static_configs:\n"
        f"      - targets: ['127.0.0.1:{mport}']\n")
    proc = subprocess.Popen([prom, f"--config.file={cfg_file}", f"--storage.tsdb.path={tmp_path / 'tsdb'}",
                             f"--web.listen-address=127.0.0.1:{pport}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def query(q):
        url = f"http://127.0.0.1:{pport}/api/v1/query?query={urllib.request.quote(q)}"
        with urllib.request.urlopen(url, timeout=5) as r:
            return json.loads(r.read())["data"]["result"]

    def on_it(it, m):
        time.sleep(0.25)   # let a few scrapes land while the counter grows

    try:
        m = train_ray(tiny(iterations=30, metrics_port=mport), tmp_path / "r", log=lambda s: None,
                      on_iteration=on_it)
        deadline = time.time() + 20
        values = []
        while time.time() < deadline:
            try:
                res = query("mmgail_env_steps_total[2m]")
            except OSError:
                res = []
            if res:
                values = [float(v) for _, v in res[0]["values"]]
                if len(values) >= 2 and values[-1] > values[0]:
                    break
            time.sleep(1)
        assert len(values) >= 2 and values[-1] > values[0], values
        assert values[-1] <= m["env_steps"]
    finally:
        proc.terminate()
        proc.wait(10)


def test_curve_stream_accepts_actors_and_shuts_out_plain_senders(ray_cluster, tmp_path):
    import zmq
    from learner.runtime.ray_service import train_ray
    from zmq.utils.monitor import recv_monitor_message
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    monitor = push.get_monitor_socket()
    events = []

    def ready(info):
        push.connect(info["endpoint"])          # no CURVE keys: the handshake fails
        deadline = time.time() + 5
        while time.time() < deadline and zmq.EVENT_CONNECTED not in events:
            if monitor.poll(100):
                events.append(recv_monitor_message(monitor)["event"])
        if push.poll(0, zmq.POLLOUT):
            push.send(b"garbage from outside", zmq.NOBLOCK)

    try:
        m = train_ray(tiny(iterations=2, curve=True), tmp_path / "r", log=lambda s: None, on_ready=ready)
        while monitor.poll(200):
            events.append(recv_monitor_message(monitor)["event"])
    finally:
        push.disable_monitor()
        monitor.close(0)
        push.close(0)
        ctx.term()
    assert m["iteration"] == 2
    assert zmq.EVENT_CONNECTED in events, events                   # the plain sender reached the socket ...
    assert zmq.EVENT_HANDSHAKE_SUCCEEDED not in events, events     # ... and was never let in
    assert m["stream/rejected"] == 0.0                             # nothing of it reached the stream


def test_busy_metrics_port_is_a_clear_error_before_ray_starts(tmp_path, capsys):
    from learner.tools.cli import main
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        rc = main(["train", "--runtime", "ray", "--out", str(tmp_path / "r"), "--iterations", "1",
                   "--metrics-port", str(port), "--set", "demos_per_mode=4"])
    assert rc == 2
    err = capsys.readouterr().err
    assert f"127.0.0.1:{port}" in err and "--metrics-port" in err and "Traceback" not in err
    assert not (tmp_path / "r").exists()      # nothing written: the same command works once the port is free


def test_a_start_up_failure_after_the_stream_and_metrics_started_leaks_neither(ray_cluster, tmp_path, monkeypatch):
    import socket as _socket

    import learner.runtime.ray_service as rs
    opened = []
    real_stream = rs.TrajectoryStream

    class Recording(real_stream):
        def __enter__(self):
            opened.append(super().__enter__())
            return opened[-1]

    def broken_fleet(*a, **k):
        raise RuntimeError("no actors today")

    monkeypatch.setattr(rs, "TrajectoryStream", Recording)
    monkeypatch.setattr(rs, "Fleet", broken_fleet)
    with _socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(RuntimeError, match="no actors today"):
        rs.train_ray(tiny(metrics_port=port), tmp_path / "run", log=lambda m: None)
    assert len(opened) == 1 and opened[0]._sock is None and opened[0]._ctx is None
    with _socket.socket() as again:      # the metrics server let its port go
        again.bind(("127.0.0.1", port))
    assert ray_cluster.is_initialized()  # a cluster it did not start is left running


def test_a_local_mode_start_prints_no_ray_errors_or_warnings(tmp_path):
    """A normal local-mode run: our own lines only (the actors' constructor arguments stay out of
    the object store, and Ray's notice about the deliberately disabled token auth is filtered)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("RAY_ADDRESS", None)
    out = subprocess.run([sys.executable, "-m", "learner.tools.cli", "train", "--out", str(tmp_path / "r"),
                          "--iterations", "2", "--metrics-port", "-1", "--set", "demos_per_mode=16",
                          "--set", "horizon=32", "--set", "disc_minibatch=64"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
    noisy = [line for line in out.stderr.splitlines() if line.strip()]
    assert noisy == [], noisy
    assert "streaming to tcp://127.0.0.1:" in out.stdout


def test_sigkill_of_a_local_mode_learner_leaves_no_ray_process(tmp_path):
    """Local mode: the learner starts Ray itself; SIGKILL it mid-run and, 10 s later, none of the
    processes of its tree (Ray's and the actors') is left running (checked by PID and start time)."""
    from learner.runtime.watchdog import alive, process_tree
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("RAY_ADDRESS", None)
    proc = subprocess.Popen([sys.executable, "-m", "learner.tools.cli", "train", "--out", str(tmp_path / "r"),
                             "--iterations", "500", "--metrics-port", "-1", "--set", "demos_per_mode=16",
                             "--set", "horizon=32", "--set", "disc_minibatch=64"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        for line in proc.stdout:
            if line.startswith("it "):           # training runs: Ray, actors and watchdog are up
                break
        time.sleep(2.0)
        tree = process_tree(proc.pid)
        assert len(tree) >= 8                    # raylet, gcs, agents, 8 actors, the watchdog
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    time.sleep(10)
    left = [pid for pid, start in tree.items() if alive(pid, start)]
    assert left == [], left


def test_local_object_store_is_sized_to_the_task():
    from common.config import TrainConfig
    from learner.runtime.ray_service import local_object_store_bytes
    MiB = 2**20
    cfg = TrainConfig()
    assert local_object_store_bytes(cfg, 36 * MiB) == 3 * 36 * MiB + 64 * MiB   # circle's expert arrays
    assert local_object_store_bytes(cfg, 1 * MiB) == 128 * MiB                  # the floor
    assert local_object_store_bytes(cfg.replace(ray_object_store_mb=500), 36 * MiB) == 500 * MiB


def test_rollout_actors_report_no_task_events():
    """Task events of rollout calls would pile up in Ray's GCS (its memory grew ~85 MB in 45 min)."""
    from actors.ray_actor import remote_actor_class
    cls = remote_actor_class(num_cpus=0.25, max_restarts=1)
    assert cls._default_options.get("enable_task_events") is False
