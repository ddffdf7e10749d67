"""``mmgail bench``: throughput and memory measurements, printed as one JSON object.

- ``wire``: msgpack encode + decode (with full validation) of one default-size rollout message.
- ``rollout``: env steps/s of one rollout worker (numpy policy, envs_per_actor envs).
- ``learner``: learner updates/s and gradient steps/s on a fixed batch (D, PPO, cVAE, contrastive).
- ``ppo``: the reference the throughput goal is stated against: ONE process, the same rollout
  worker, networks and PPO hyperparameters (actors x envs_per_actor envs, horizon, epochs,
  minibatch), policy and value only - no discriminator, no encoder, z from the prior, reward 0
  (it measures speed, not learning). Env steps/s end to end (rollout + update).
- ``e2e``: end-to-end env steps/s of the Ray runtime in local mode, sync, pipelined and async, for each actor
  count, plus the peak RSS of the whole process tree (learner, raylet, GCS, actors), and per run
  whether the learner or the environment was the bottleneck. On a Gymnasium task also
  ``env_alone``: the environment alone in 1 process and in ``ray_num_cpus`` processes at once, and
  each run's share of the latter. Each run also says how many cores its processes used
  (``cores``: the learner, the actors, Ray's own daemons, from /proc over the measured
  iterations), and so its share of what the environment alone steps on the cores the actors
  get: the machine's cores less the learner's (``share_on_actor_cores``). The environment alone
  is measured before and after each run, and a run's share is against the mean of the two (the
  machine's speed drifts from minute to minute). ``--rounds R`` repeats
  the end-to-end runs and the environment alone R times in turns, so that a slow minute of the
  machine falls on both sides of a ratio; the summary gives each ratio's median and worst round.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np


from common.config import TrainConfig


def _proc_stats() -> dict[int, list[str]]:
    """Every process's /proc/PID/stat fields after the command name (Linux)."""
    out: dict[int, list[str]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as fh:
                out[int(d)] = fh.read().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
    return out


def _descendants(root_pid: int, stats: dict[int, list[str]]) -> list[int]:
    """``root_pid`` and all its descendants that ``stats`` holds."""
    children: dict[int, list[int]] = {}
    for pid, fields in stats.items():
        children.setdefault(int(fields[1]), []).append(pid)
    out, stack = [], [root_pid]
    while stack:
        p = stack.pop()
        if p in stats:
            out.append(p)
        stack.extend(children.get(p, []))
    return out


def _tree_rss_bytes(root_pid: int) -> int:
    """RSS summed over ``root_pid`` and all its descendants (Linux /proc)."""
    page = os.sysconf("SC_PAGE_SIZE")
    total = 0
    for pid in _descendants(root_pid, _proc_stats()):
        try:
            with open(f"/proc/{pid}/statm") as fh:
                total += int(fh.read().split()[1]) * page
        except (OSError, IndexError, ValueError):
            continue
    return total


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def cpu_role(pid: int, root_pid: int, cmdline: str) -> str:
    """Which part of a local-mode run a process is: the driver is the learner, Ray's worker
    processes (``ray::...`` in their command line) are the actors, the rest is Ray's runtime."""
    if pid == root_pid:
        return "learner"
    return "actors" if cmdline.startswith("ray::") else "ray_runtime"


def tree_cpu_seconds(root_pid: int) -> dict[int, tuple[float, str]]:
    """CPU seconds (user + system, Linux /proc) of ``root_pid`` and each of its descendants, with
    each process's role (``cpu_role``)."""
    tick = os.sysconf("SC_CLK_TCK")
    stats = _proc_stats()
    return {p: ((int(stats[p][11]) + int(stats[p][12])) / tick, cpu_role(p, root_pid, _cmdline(p)))
            for p in _descendants(root_pid, stats)}


def cores_by_role(before: dict[int, tuple[float, str]], after: dict[int, tuple[float, str]],
                  wall_s: float) -> dict[str, float]:
    """Cores each role used between two ``tree_cpu_seconds`` snapshots ``wall_s`` apart. A process
    that started in between counts from zero; one that ended in between is not seen."""
    used = {"learner": 0.0, "actors": 0.0, "ray_runtime": 0.0}
    for pid, (sec, role) in after.items():
        used[role] += sec - before.get(pid, (0.0, role))[0]
    return {k: v / wall_s for k, v in used.items()}


MACHINE_FIELDS = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")
"""The first fields of /proc/stat's ``cpu`` line, in clock ticks summed over the cores."""


def machine_ticks(stat_text: str | None = None) -> dict[str, int] | None:
    """The whole machine's CPU time by kind (``MACHINE_FIELDS``, clock ticks) from /proc/stat's
    first line; None where there is no /proc/stat."""
    if stat_text is None:
        try:
            with open("/proc/stat") as fh:
                stat_text = fh.readline()
        except OSError:
            return None
    parts = stat_text.split()
    if not parts or parts[0] != "cpu":
        return None
    return {k: int(v) for k, v in zip(MACHINE_FIELDS, parts[1:])}


def machine_cores(before: dict[str, int] | None, after: dict[str, int] | None, wall_s: float,
                  tick: float | None = None) -> dict[str, float] | None:
    """Cores of the whole machine by kind between two ``machine_ticks``: ``busy`` (user, nice,
    system, irq, softirq; nice is where the actors' time goes under ``actor_nice``), ``idle``
    (idle and iowait: no process wanted the core) and ``steal`` (the hypervisor ran something
    else), so that a run's idle cores show whether its processes waited or the machine did."""
    if before is None or after is None or wall_s <= 0:
        return None
    tick = tick or os.sysconf("SC_CLK_TCK")
    d = {k: (after[k] - before[k]) / tick / wall_s for k in MACHINE_FIELDS}
    return {"busy": d["user"] + d["nice"] + d["system"] + d["irq"] + d["softirq"], "nice": d["nice"],
            "idle": d["idle"] + d["iowait"], "steal": d["steal"]}


class PeakRss:
    def __init__(self, interval: float = 0.2) -> None:
        self.peak = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, args=(interval,), daemon=True)

    def _run(self, interval: float) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _tree_rss_bytes(os.getpid()))
            self._stop.wait(interval)

    def __enter__(self) -> "PeakRss":
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, _tree_rss_bytes(os.getpid()))


def _setup(cfg: TrainConfig):
    from common.expert_arrays import build_expert_arrays
    from learner.data.task import load_task
    from learner.algo.state import LearnerState
    task = load_task(cfg)
    expert = build_expert_arrays(task.train, window=cfg.window, history=task.spec.history)
    return task, expert, LearnerState(cfg, task.spec, expert)


def bench_wire(cfg: TrainConfig, seconds: float) -> dict:
    from actors.worker import RolloutWorker
    from common.wire import WireSpec, decode_rollout, encode_rollout
    task, expert, state = _setup(cfg)
    w = RolloutWorker(spec=task.spec, expert=expert, num_envs=cfg.envs_per_actor, latent_dim=cfg.latent_dim,
                      actor_index=0, seed=0)
    w.set_weights(state.actor_weights(), 0)
    r = w.rollout(cfg.horizon)
    spec = WireSpec(obs_dim=task.spec.obs_dim, act_dim=task.spec.act_dim, latent_dim=cfg.latent_dim,
                    num_actors=cfg.actors, num_windows=expert.num_windows)
    n, nbytes, t0 = 0, 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        buf = encode_rollout(r)
        decode_rollout(buf, spec, current_version=0)
        n += 1
        nbytes += len(buf)
    dt = time.perf_counter() - t0
    return {"message_bytes": len(buf), "messages_per_s": n / dt, "encode_decode_mb_per_s": nbytes / dt / 1e6}


def bench_rollout(cfg: TrainConfig, seconds: float) -> dict:
    from actors.worker import RolloutWorker
    task, expert, state = _setup(cfg)
    w = RolloutWorker(spec=task.spec, expert=expert, num_envs=cfg.envs_per_actor, latent_dim=cfg.latent_dim,
                      actor_index=0, seed=0)
    w.set_weights(state.actor_weights(), 0)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        steps += w.rollout(cfg.horizon).num_steps
    return {"envs_per_actor": cfg.envs_per_actor, "steps_per_s": steps / (time.perf_counter() - t0)}


def bench_learner(cfg: TrainConfig, seconds: float) -> dict:
    """Updates/s on one fixed batch, plain and with the compiled steps (the compile itself is
    timed apart), plus where one update's time goes."""
    import torch
    from actors.worker import RolloutWorker
    from learner.algo.fused import should_compile
    from learner.algo.trainers import make_trainer
    torch.set_num_threads(cfg.torch_threads)
    task, expert, state = _setup(cfg)
    trainer = make_trainer(state)
    w = RolloutWorker(spec=task.spec, expert=expert, num_envs=cfg.actors * cfg.envs_per_actor,
                      latent_dim=cfg.latent_dim, actor_index=0, seed=0)
    w.set_weights(state.actor_weights(), 0)
    batch = w.rollout_split(cfg.horizon, cfg.actors)
    per_update = cfg.epochs * -(-cfg.batch_size // cfg.minibatch) + cfg.disc_epochs * -(-cfg.batch_size // cfg.disc_minibatch)

    def rate() -> float:
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            trainer.update(batch)
            n += 1
        return n / (time.perf_counter() - t0)

    trainer.update(batch)   # warm-up
    plain = rate()
    out = {"plain_updates_per_s": plain, "gradient_steps_per_update": per_update, "torch_threads": cfg.torch_threads,
           "breakdown_ms": _update_breakdown(trainer, batch)}
    fused = None
    if should_compile(cfg.compile, cfg.total_iterations):
        trainer.use_fused_steps()
        t0 = time.perf_counter()
        trainer.update(batch)
        out["compile_s"] = time.perf_counter() - t0
        fused = rate()
        out["fused_updates_per_s"] = fused
        out["fused_breakdown_ms"] = _update_breakdown(trainer, batch)
    best = fused if fused is not None else plain
    out.update({"updates_per_s": best, "gradient_steps_per_s": best * per_update,
                "default": "fused" if fused is not None else "plain"})
    return out


def _update_breakdown(trainer, batch, n: int = 3) -> dict:
    """Milliseconds per update in its parts (the trainer's phase timer; the total is measured on its own)."""
    acc: dict[str, float] = {"discriminator": 0.0, "policy_encoder": 0.0}

    def record(phase: str, seconds: float) -> None:
        acc[phase] += seconds
    trainer.timer = record
    try:
        t0 = time.perf_counter()
        for _ in range(n):
            trainer.update(batch)
        total = (time.perf_counter() - t0) / n
    finally:
        trainer.timer = None
    out = {k: 1e3 * v / n for k, v in acc.items()}
    out["rollout_stack_rewards_gae"] = 1e3 * total - sum(out.values())
    out["total"] = 1e3 * total
    return out


def bench_ppo(cfg: TrainConfig, seconds: float) -> dict:
    import torch
    from actors.worker import RolloutWorker
    from learner.algo import losses
    from learner.algo.losses import gaussian_entropy
    torch.set_num_threads(cfg.torch_threads)
    task, expert, state = _setup(cfg)
    policy, value = state.nets.policy, state.nets.value
    params = list(policy.parameters()) + list(value.parameters())
    params = list({id(p): p for p in params}.values())
    opt = torch.optim.Adam(params, lr=cfg.lr, fused=True)
    w = RolloutWorker(spec=task.spec, expert=expert, num_envs=cfg.actors * cfg.envs_per_actor,
                      latent_dim=cfg.latent_dim, actor_index=0, seed=0)
    gen = torch.Generator().manual_seed(0)

    def iteration() -> int:
        w.set_weights(state.actor_weights(), 0)
        r = w.rollout(cfg.horizon)
        T, B = r.obs.shape[:2]
        N = T * B
        obs = torch.from_numpy(r.obs.reshape(N, -1))
        act = torch.from_numpy(r.actions.reshape(N, -1))
        z = torch.randn(N, cfg.latent_dim, generator=gen)
        logp_old = torch.from_numpy(r.logp.reshape(N))
        with torch.no_grad():
            values = value(obs, z).view(T, B)
            last = value(torch.from_numpy(r.last_obs), z.view(T, B, -1)[-1])
            adv, ret = losses.gae(torch.zeros(T, B), values, torch.from_numpy(r.dones), last,
                                  cfg.gamma, cfg.gae_lambda)
            adv, ret = adv.reshape(N), ret.reshape(N)
        for _ in range(cfg.epochs):
            perm = torch.randperm(N, generator=gen)
            for s in range(0, N, cfg.minibatch):
                mb = perm[s:s + cfg.minibatch]
                log_std = policy.clamped_log_std()
                logp = policy.log_prob_normalized(policy.act_norm(act[mb]), policy.head(obs[mb], z[mb]), log_std)
                a = (adv[mb] - adv[mb].mean()) / (adv[mb].std() + 1e-8)
                pg, _ = losses.ppo_clip_loss(logp, logp_old[mb], a, cfg.clip)
                loss = pg - cfg.ent_coef * gaussian_entropy(log_std) + losses.value_loss(value(obs[mb], z[mb]), ret[mb])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm if cfg.max_grad_norm > 0 else float("inf"))
                opt.step()
        return N

    iteration()   # warm-up
    steps, n, t0 = 0, 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        steps += iteration()
        n += 1
    dt = time.perf_counter() - t0
    return {"env_steps_per_s": steps / dt, "iterations_per_s": n / dt,
            "note": "single process, policy+value PPO only (no discriminator/encoder), reward 0"}


def _env_alone_actions(actions: str, low: np.ndarray, high: np.ndarray) -> Callable:
    """A function ``(rng, num_envs) -> actions`` for the environment alone: "random" (uniform in
    the bounds) or "zeros"."""
    if actions == "random":
        return lambda rng, n: rng.uniform(low, high, size=(n, len(low)))
    if actions == "zeros":
        return lambda rng, n: np.clip(np.zeros((n, len(low))), low, high)
    raise ValueError(f"unknown environment-alone actions {actions!r} (random, zeros or policy)")


def _env_alone_worker(spec, num_envs: int, seconds: float, seed: int, out, actions: str = "random",
                      start=None, policy=None) -> None:
    """Step ``spec``'s environment for ``seconds`` and put (steps/s, steps, episodes ended) on
    ``out``. ``actions``: "random" (uniform in the bounds), "zeros", or "policy": the untrained
    policy drives, as an actor's first rollout does (``policy``: :class:`NumpyActorModel`'s
    keyword arguments; one z from N(0, I) per episode; its forward pass is in the time, as in an
    actor's). With ``start`` (a barrier), the clock starts only when every process has built its
    environment, so that no process's window overlaps another's start-up."""
    rng = np.random.default_rng(seed)
    env = spec.make_vec_env(num_envs, rng)
    driven = actions == "policy"
    if driven:
        if policy is None:
            raise ValueError('actions="policy" needs the policy (NumpyActorModel keyword arguments)')
        from common.numpy_policy import NumpyActorModel
        model = NumpyActorModel(**policy)
        obs = env.reset()
        z = rng.standard_normal((num_envs, model.latent_dim)).astype(np.float32)
    else:
        draw = _env_alone_actions(actions, np.asarray(spec.act_low), np.asarray(spec.act_high))
    if start is not None:
        start.wait()
    steps, episodes, t0 = 0, 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a = model.act(obs, z, rng)[0] if driven else draw(rng, num_envs)
        obs, done = env.step(a)
        if done.any():
            episodes += int(done.sum())
            obs = env.reset(mask=done)
            if driven:
                z[done] = rng.standard_normal((int(done.sum()), model.latent_dim))
        steps += num_envs
    out.put((steps / (time.perf_counter() - t0), steps, episodes))


def bench_env_alone(cfg: TrainConfig, spec, seconds: float, processes: int, actions: str = "random",
                    policy=None) -> dict:
    """Steps/s of ``spec``'s environment alone (``envs_per_actor`` envs a process) in ``processes``
    processes at once: what the cores can step with no learner, no Ray and no wire. ``actions``: see
    :func:`_env_alone_worker` (the task module's ``ENV_ALONE_ACTIONS`` says which; "policy" needs
    ``policy``). Also the mean episode length, to compare with the actors'."""
    import multiprocessing as mp
    ctx = mp.get_context("spawn")
    q, start = ctx.Queue(), ctx.Barrier(processes)
    procs = [ctx.Process(target=_env_alone_worker,
                         args=(spec, cfg.envs_per_actor, seconds, i, q, actions, start, policy))
             for i in range(processes)]
    for p in procs:
        p.start()
    got = [q.get(timeout=seconds + 120) for _ in procs]
    for p in procs:
        p.join()
    rates = [g[0] for g in got]
    steps, episodes = sum(g[1] for g in got), sum(g[2] for g in got)
    out = {"processes": processes, "envs_per_process": cfg.envs_per_actor, "steps_per_s": sum(rates),
           "per_process": rates, "actions": actions}
    if episodes:
        out["episode_length"] = steps / episodes
    return out


def untrained_policy(cfg: TrainConfig, task) -> dict:
    """:class:`NumpyActorModel`'s keyword arguments for the policy a run of ``cfg`` starts with
    (its networks built from the run seed, as the learner builds them)."""
    import torch

    from common.expert_arrays import build_expert_arrays
    from learner.algo.state import build_nets
    spec = task.spec
    torch.manual_seed(cfg.seed)
    nets = build_nets(cfg, spec, build_expert_arrays(task.train, window=cfg.window, history=spec.history))
    return {"weights": nets.actor_weights(), "obs_dim": spec.obs_dim, "act_dim": spec.act_dim,
            "latent_dim": cfg.latent_dim, "window": cfg.window}


def bench_e2e(cfg: TrainConfig, actor_counts: list[int], iterations: int, run_root: Path, *,
              modes: tuple[str, ...] = ("sync", "pipelined", "async"), envs: list[int] | None = None,
              alone=None) -> dict:
    """End-to-end env steps/s of the Ray runtime in local mode for each mode and actor count (and
    envs per actor), with where an iteration's time goes (learner update vs waiting for rollouts)
    and the peak RSS of the whole process tree. The learner's steps are compiled as in a long
    training run (``compile``), the compile falling in the warm-up iterations. With ``alone`` (a
    function: the environment alone's steps/s on all cores), it is measured before the first run
    and after each, and each run carries the two that bracket it (``env_alone_before``/``_after``),
    so that its share is taken against the machine's speed of the same minutes."""
    from learner.algo.fused import should_compile
    from learner.runtime.ray_service import connect_ray, train_ray
    started = connect_ray(cfg, None, log=lambda m: None)   # sets Ray's environment before importing it
    import ray
    out: dict = {"runs": {}}
    compile_setting = "on" if should_compile(cfg.compile, cfg.iterations) else "off"
    try:
        last = alone() if alone else None
        with PeakRss() as peak:
            for mode in modes:
                for n in actor_counts:
                    for e in envs or [cfg.envs_per_actor]:
                        horizon = max(1, cfg.batch_size // (n * e))   # the same steps per update
                        c = cfg.replace(mode=mode, actors=n, envs_per_actor=e, horizon=horizon, iterations=iterations,
                                        metrics_port=-1, checkpoint_every=10**9, log_every=10**9,
                                        compile=compile_setting, minibatch=min(cfg.minibatch, n * e * horizon))
                        r = out["runs"][f"{mode}_{n}x{e}"] = _e2e_run(c, run_root / f"{mode}-{n}x{e}", train_ray)
                        if alone:
                            r["env_alone_before"], last = last, alone()
                            r["env_alone_after"] = last
        out["peak_rss_bytes"] = peak.peak
        out["peak_rss_gib"] = peak.peak / 2**30
    finally:
        if started:
            ray.shutdown()
    for key, r in out["runs"].items():
        out[f"{key}_env_steps_per_s"] = r["env_steps_per_s"]
        # pipelined/async: the learner waits for rollouts only when the actors cannot keep up
        r["bottleneck"] = "learner" if r["rollout_wait_s"] < 0.25 * r["update_s"] else "environment (actors)"
    default = f"{cfg.mode}_8x{cfg.envs_per_actor}"
    if default in out["runs"]:
        out["default_mode"] = cfg.mode
        out["default_8_actors_env_steps_per_s"] = out["runs"][default]["env_steps_per_s"]
    return out


def _e2e_run(c: TrainConfig, run_dir: Path, train_ray) -> dict:
    """One run: env steps/s over the iterations after the first 2 (warm-up, compile), and the
    mean update and rollout-wait seconds per iteration."""
    t: dict = {"upd": [], "wait": [], "ep_len": []}
    me = os.getpid()

    def on_it(it, m):
        if it == 2:
            t["t0"], t["s0"], t["cpu0"] = time.perf_counter(), m["env_steps"], tree_cpu_seconds(me)
            t["m0"] = machine_ticks()
        elif it > 2:
            t["upd"].append(m["time/update_s"])
            t["wait"].append(m["time/rollout_s"])
            if "rollout/episode_length" in m:
                t["ep_len"].append(m["rollout/episode_length"])
            t["cpu1"], t["m1"] = tree_cpu_seconds(me), machine_ticks()
        t["t1"], t["s1"] = time.perf_counter(), m["env_steps"]

    train_ray(c, run_dir, log=lambda m: None, on_iteration=on_it)
    dt = t["t1"] - t["t0"]
    iters = max(1, len(t["upd"]))
    out = {"env_steps_per_s": (t["s1"] - t["s0"]) / dt, "iteration_s": dt / iters,
           "update_s": sum(t["upd"]) / iters, "rollout_wait_s": sum(t["wait"]) / iters,
           "steps_per_update": c.batch_size, "horizon": c.horizon}
    if "cpu1" in t:
        out["cores"] = cores_by_role(t["cpu0"], t["cpu1"], dt)
        machine = machine_cores(t["m0"], t["m1"], dt)
        if machine is not None:
            out["machine_cores"] = machine
    if t["ep_len"]:
        out["episode_length"] = sum(t["ep_len"]) / len(t["ep_len"])
    return out


def env_alone_shares(runs: dict, alone_steps_per_s: float, cpus: int) -> tuple[dict, dict]:
    """Each end-to-end run's share of the environment alone on all ``cpus`` cores, and on the cores
    its actors got (``cpus`` less the learner's measured cores; the environment alone scales with
    cores, so its rate there is the rate on all cores / ``cpus`` per core). The environment alone
    is the mean of the two measurements that bracket the run where it has them, else
    ``alone_steps_per_s``."""
    whole, on_actor_cores = {}, {}
    for k, r in runs.items():
        ref = 0.5 * (r["env_alone_before"] + r["env_alone_after"]) if "env_alone_before" in r else alone_steps_per_s
        whole[k] = r["env_steps_per_s"] / ref
        if "cores" in r:
            actor_cores = max(1e-9, cpus - r["cores"]["learner"])
            on_actor_cores[k] = r["env_steps_per_s"] / (ref / cpus * actor_cores)
    return whole, on_actor_cores


def _median(xs: list[float]) -> float:
    ys = sorted(xs)
    n = len(ys)
    return ys[n // 2] if n % 2 else 0.5 * (ys[n // 2 - 1] + ys[n // 2])


def _gym_round(cfg: TrainConfig, spec, actions: str, seconds: float, actor_counts, iterations, run_root: Path,
               modes, envs, policy=None) -> dict:
    """One round on a simulator task: the environment alone on all cores before the first
    end-to-end run and after each, then alone in 1 process and on all cores once more."""
    def bracket() -> float:
        return bench_env_alone(cfg, spec, seconds, cfg.ray_num_cpus, actions, policy)["steps_per_s"]

    e2e = bench_e2e(cfg, actor_counts, iterations, run_root, modes=modes, envs=envs, alone=bracket)
    alone = {n: bench_env_alone(cfg, spec, seconds, n, actions, policy) for n in sorted({1, cfg.ray_num_cpus})}
    whole, on_actor = env_alone_shares(e2e["runs"], alone[cfg.ray_num_cpus]["steps_per_s"], cfg.ray_num_cpus)
    e2e["share_of_env_alone"] = whole
    e2e["share_on_actor_cores"] = on_actor
    return {"e2e": e2e, "env_alone": alone}


def run_bench(what: list[str], cfg: TrainConfig, *, seconds: float, actor_counts: list[int], iterations: int,
              run_root: Path, modes: tuple[str, ...] = ("sync", "pipelined", "async"),
              envs: list[int] | None = None, rounds: int = 1) -> dict:
    result: dict = {"machine": {"cpus": os.cpu_count()}, "config": {
        "env": cfg.env, "actors": cfg.actors, "envs_per_actor": cfg.envs_per_actor, "horizon": cfg.horizon,
        "epochs": cfg.epochs, "minibatch": cfg.minibatch}}
    if "wire" in what:
        result["wire"] = bench_wire(cfg, seconds)
    if "rollout" in what:
        result["rollout"] = bench_rollout(cfg, seconds)
    if "learner" in what:
        result["learner"] = bench_learner(cfg, seconds)
    if "ppo" in what:
        result["ppo"] = bench_ppo(cfg, seconds)
    if "e2e" in what:
        from learner.data.task import load_task, task_module
        task = load_task(cfg, log=lambda m: None)
        spec = task.spec
        if getattr(spec, "kind", "") != "gymnasium":
            if rounds > 1:
                from common.config import ConfigError
                raise ConfigError(f"--rounds {rounds}: repeats the runs beside the environment alone, which only a "
                                  f"simulator task (a Gymnasium environment) has; {cfg.env} is not one")
            result["e2e"] = bench_e2e(cfg, actor_counts, iterations, run_root, modes=modes, envs=envs)
            return result
        # a simulator: beside the environment alone on the same cores, in turns
        actions = getattr(task_module(cfg.env), "ENV_ALONE_ACTIONS", "random")
        policy = untrained_policy(cfg, task) if actions == "policy" else None
        done = [_gym_round(cfg, spec, actions, seconds, actor_counts, iterations, run_root / f"round{r}", modes,
                           envs, policy) for r in range(rounds)]
        result.update(done[0])
        if rounds > 1:
            result["rounds"] = done
            result["summary"] = {
                key: {k: {"median": _median([d["e2e"][key][k] for d in done]),
                          "worst": min(d["e2e"][key][k] for d in done),
                          "best": max(d["e2e"][key][k] for d in done)} for k in done[0]["e2e"][key]}
                for key in ("share_of_env_alone", "share_on_actor_cores")}
    return result


def main_bench(args) -> int:
    import tempfile
    cfg = TrainConfig.load(None, args.set, env=args.env)
    what = ["wire", "rollout", "learner", "ppo", "e2e"] if args.what == "all" else [args.what]
    with tempfile.TemporaryDirectory(prefix="mmgail-bench-") as tmp:
        res = run_bench(what, cfg, seconds=args.seconds, actor_counts=[int(a) for a in args.actors.split(",")],
                        iterations=args.iterations, run_root=Path(tmp),
                        modes=tuple(m.strip() for m in args.modes.split(",") if m.strip()),
                        envs=[int(e) for e in args.envs.split(",")] if args.envs else None,
                        rounds=args.rounds)
    print(json.dumps(res, indent=2))
    return 0


__all__ = ["main_bench", "run_bench", "PeakRss"]
