"""The ``mmgail`` command line: train, eval, generate, demos."""

from __future__ import annotations

import argparse
import json
import math
import re
import signal
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

from common.atomic import atomic_write_text
from common.config import ConfigError, TrainConfig, describe_keys
from common.models import MODEL_NAMES, model_spec
from common.tasks import DEFAULT_TASK, describe_choices


class UserError(Exception):
    """An error the user can fix; printed without a traceback."""


def _user_errors() -> tuple[type[BaseException], ...]:
    from common.demos import DemoFileError
    from common.gym_env import GymEnvError
    from common.motion_data import MotionDataError
    from learner.data.checkpoint import CheckpointError
    from learner.eval.compare import CompareError
    from learner.data.manifold import ManifoldError
    from learner.eval.reference import ReferenceError
    from learner.runtime.ray_service import RayRuntimeError
    from learner.runtime.session import RunDirError
    from learner.runtime.stream import StreamError
    return (UserError, ConfigError, DemoFileError, CheckpointError, RunDirError, RayRuntimeError, StreamError,
            MotionDataError, ManifoldError, GymEnvError, ReferenceError, CompareError, FileNotFoundError)


MAX_CODE = 1e6
MAX_LENGTH = 1_000_000


def _parse_z(text: str, flag: str = "--z") -> list[list[float]]:
    rows = []
    for part in text.split(";"):
        fields = part.split(",")
        if any(not v.strip() for v in fields):
            raise UserError(f"{flag} {text!r}: an empty value; expected comma-separated numbers, e.g. 0.3,-1.2 "
                            "(several codes: ';')")
        try:
            row = [float(v) for v in fields]
        except ValueError:
            raise UserError(f"{flag} {text!r}: expected comma-separated numbers, e.g. 0.3,-1.2 (several codes: "
                            "';')") from None
        if not all(math.isfinite(v) and abs(v) <= MAX_CODE for v in row):
            raise UserError(f"{flag} {text!r}: every value must be a finite number within +-{MAX_CODE:g}")
        rows.append(row)
    if any(len(r) != len(rows[0]) for r in rows):
        raise UserError(f"{flag} {text!r}: every code needs the same number of values")
    return rows


def _positive(flag: str, value: int | None) -> None:
    if value is not None and value < 1:
        raise UserError(f"{flag} {value}: must be >= 1")


def cmd_bench(args) -> int:
    _positive("--rounds", args.rounds)
    from learner.tools.bench import main_bench
    return main_bench(args)


def cmd_train(args) -> int:
    if args.resume:
        conflicting = [flag for flag, given in (("--config", args.config), ("--env", args.env), ("--seed", args.seed),
                                                ("--demos", args.demos),
                                                ("--model", args.model), ("--out", args.out),
                                                ("--no-manifold", args.no_manifold or None)) if given is not None]
        if conflicting:
            raise UserError(f"--resume continues a run with its saved config; {', '.join(conflicting)} cannot change "
                            "it (use --set for the keys that may change, or start a new run)")
        run_dir = Path(args.resume)
        cfg_file = run_dir / "config.toml"
        if not cfg_file.is_file():
            raise UserError(f"--resume {run_dir}: no config.toml there; is it a run directory?")
        cfg = TrainConfig.load(cfg_file, args.set, saved=True, iterations=args.iterations, runtime=args.runtime, until=args.until,
                               actors=args.actors, metrics_port=args.metrics_port, mode=args.mode)
    else:
        cfg = TrainConfig.load(args.config, args.set, env=args.env, demos=args.demos, iterations=args.iterations,
                               until=args.until,
                               seed=args.seed, runtime=args.runtime, actors=args.actors,
                               metrics_port=args.metrics_port, mode=args.mode,
                               motion_manifold=False if args.no_manifold else None, model=args.model
                               ).with_absolute_paths()
        from learner.data.task import run_name, task_module
        if args.no_manifold and not getattr(task_module(cfg.env), "HAS_MANIFOLD", False):
            raise UserError(f"--no-manifold applies to a task with a pose manifold (motion), not {cfg.env!r}")
        model = model_spec(cfg.model).run_suffix
        run_dir = Path(args.out) if args.out else Path("runs") / f"{run_name(cfg)}{model}-seed{cfg.seed}"
    from learner.runtime.trainer import train
    train(cfg, run_dir, resume=bool(args.resume), address=args.address)
    print(f"evaluate with: mmgail eval {run_dir}")
    return 0


def _open_run(args):
    """The run directory named on the command line and its newest readable checkpoint."""
    from learner.eval.evaluate import load_run
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: no such run directory")
    return run_dir, load_run(run_dir, weights=args.weights)


def cmd_eval(args) -> int:
    import os
    from learner.eval.evaluate import evaluate_run
    _positive("--trajectories", args.trajectories)
    _positive("--samples", args.samples)
    run_dir, run = _open_run(args)
    log = (lambda m: print(m, file=sys.stderr))
    writable = os.access(run_dir, os.W_OK)
    if not writable and not args.no_figures:
        log(f"warning: {run_dir} is not writable: no figures, no eval.json (the JSON is printed)")
    result = evaluate_run(run, trajectories=args.trajectories, samples=args.samples, seed=args.seed,
                          figures_dir=run_dir if writable and not args.no_figures else None, log=log,
                          reference=args.reference)
    text = json.dumps(result, indent=2)
    print(text)
    if writable:
        atomic_write_text(run_dir / "eval.json", text + "\n")
    return 0


def cmd_compare(args) -> int:
    from learner.eval.compare import compare, load_evaluations, summary_lines
    defaults = [e for path in args.defaults for e in load_evaluations(path)]
    change = [e for path in args.change for e in load_evaluations(path)]
    metrics = [m.strip() for m in args.metrics.split(",") if m.strip()] if args.metrics else None
    result = compare(defaults, change, metrics)
    for line in summary_lines(result):
        print(line, file=sys.stderr)
    print(json.dumps(result, indent=2))
    return 0 if result["passes"] else 1


def cmd_generate(args) -> int:
    import numpy as np
    from learner.eval.evaluate import draw_codes, generate, start_point
    run_dir, run = _open_run(args)
    length = args.length
    given = [f for f, v in (("--z", args.z), ("--interpolate", args.interpolate)) if v is not None]
    if len(given) > 1:
        raise UserError("give either --z or --interpolate Z1 Z2, not both")
    if given and (args.from_demos or args.samples is not None):
        raise UserError(f"{given[0]} gives the codes; --samples / --from-demos draw them: use one or the other")
    if args.interpolate:
        z1, z2 = (np.asarray(_parse_z(t, "--interpolate"), dtype=np.float64) for t in args.interpolate)
        if len(z1) != 1 or len(z2) != 1:
            raise UserError("--interpolate takes two single codes, e.g. --interpolate -1,0 1,0")
        n = 5 if args.steps is None else args.steps
        if not 2 <= n <= 10_000:
            raise UserError(f"--steps {n}: an interpolation takes between 2 and 10,000 codes")
        alpha = np.linspace(0.0, 1.0, n)[:, None]
        z = (1.0 - alpha) * z1 + alpha * z2
    else:
        if args.steps is not None:      # without --interpolate, --steps is the trajectory length
            length = args.steps if length is None else length
        if args.z is not None:
            z = np.asarray(_parse_z(args.z), dtype=np.float64)
        else:
            n = 8 if args.samples is None else args.samples
            if not 1 <= n <= 10_000:
                raise UserError(f"--samples {n}: must be between 1 and 10,000")
            try:
                z = draw_codes(run, n, from_demos=args.from_demos, rng=np.random.default_rng(args.seed))
            except ValueError as exc:
                raise UserError(str(exc)) from None
    if z.shape[1] != run.cfg.latent_dim:
        raise UserError(f"a code has {z.shape[1]} values; this run's latent dimension is {run.cfg.latent_dim}")
    if length is not None and not 1 <= length <= MAX_LENGTH:
        raise UserError(f"--length {length}: must be between 1 and {MAX_LENGTH:,}")
    try:
        start = start_point(run, point=None if args.start is None else _parse_z(args.start, "--start")[0],
                            demo=args.start_demo)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    out = Path(args.out) if args.out else run_dir / "generated"
    existing = [p for p in (out.with_suffix(".npz"), out.with_suffix(".png")) if p.exists()]
    if existing and not args.force:
        raise UserError(f"{existing[0]} exists; pass --force to overwrite it or choose another --out")
    info = generate(run, z, steps=length, out_npz=out.with_suffix(".npz"), out_png=out.with_suffix(".png"),
                    seed=args.seed, start=start)
    print(json.dumps(info, indent=2))
    return 0


def cmd_reproduce(args) -> int:
    from learner.tools.reproduce import reproduce
    out = Path(args.out) if args.out else Path("runs") / f"reproduce-{Path(args.env).stem}"
    models = tuple(m.strip() for m in args.models.split(",") if m.strip())
    try:
        res = reproduce(env=args.env, seeds=args.seeds, out=out, sets=args.set, runtime=args.runtime,
                        address=args.address, models=models, eval_samples=args.eval_samples)
    except KeyboardInterrupt:
        print(f"reproduce interrupted; rerun the same command to continue ({out})", file=sys.stderr)
        return 130
    print((out / "tables.md").read_text())
    print(json.dumps({"results": str(out / "results.json"), "figures": res.get("figures", [])}, indent=2))
    return 0


def cmd_demos(args) -> int:
    from common.demos import save_demos
    from learner.data.task import generate_experts, task_module
    if args.suite is not None:
        return _suite_demos(args)
    mod = task_module(args.env)
    per_mode = TrainConfig.load(env=args.env).demos_per_mode if args.per_mode is None else args.per_mode
    if per_mode < 1:
        raise UserError(f"--per-mode {per_mode}: must be >= 1")
    if hasattr(mod, "record_episodes"):
        return _record_gym_demos(mod, args, per_mode)
    if not hasattr(mod, "expert_actions"):
        raise UserError(f"--env {args.env!r}: has no built-in expert to record (tasks with one: circle, traffic, maze3)")
    if args.expert is not None:
        raise UserError(f"--expert: {args.env} has one expert per mode, chosen by the mode")
    args.per_mode = per_mode
    es = generate_experts(args.env, args.per_mode, args.seed)
    save_demos(es, args.out)
    print(json.dumps({"out": str(args.out), "env": args.env, "trajectories": es.num_trajectories,
                      "per_mode": args.per_mode, "seed": args.seed, "digest": es.digest()}, indent=2))
    return 0


def _suite_demos(args) -> int:
    import numpy as np
    from common.demos import save_demos
    from learner.data import suite
    if args.suite not in suite.FAMILIES:
        raise UserError(f"--suite {args.suite!r}: choose from {', '.join(suite.FAMILIES)}")
    per_mode = 64 if args.per_mode is None else args.per_mode
    if per_mode < 1:
        raise UserError(f"--per-mode {per_mode}: must be >= 1")
    if not str(args.out).endswith(".npz"):
        raise UserError(f"--out {args.out}: a dataset of the suite is written as an .npz")
    es = suite.generate(args.suite, per_mode, args.seed)
    save_demos(es, args.out)
    counts = np.bincount(es.modes, minlength=len(es.mode_names)).tolist()
    print(json.dumps({"out": str(args.out), "suite": args.suite, "trajectories": es.num_trajectories,
                      "per_mode": dict(zip(es.mode_names, counts)), "dim": int(es.positions[0].shape[1]),
                      "seed": args.seed, "digest": es.digest()}, indent=2))
    return 0


def _record_gym_demos(mod, args, per_mode: int) -> int:
    import os
    """A Gymnasium task's scripted expert, recorded into a Minari dataset (``--out`` an id) or an
    .npz (``--out`` ending in .npz); the route of each episode goes into its metadata."""
    from learner.data.tasks.gym import save_npz
    expert = args.expert or mod.EXPERTS[0]
    out = str(args.out)
    if not out.endswith(".npz"):      # refuse an existing dataset before recording anything
        from learner.data.minari_io import check_new_dataset_id
        check_new_dataset_id(out)
    elif os.path.exists(out):
        raise UserError(f"--out {out} exists; choose another path (nothing was written)")
    spec = mod.spec()
    episodes = mod.record_episodes(per_mode, args.seed, spec.max_steps, expert)
    if out.endswith(".npz"):
        save_npz(mod.from_episodes(episodes, out), out)
        where = out
    else:
        from learner.data.minari_io import write_minari
        where = str(write_minari(out, episodes, env_id=spec.env_id, env_kwargs=spec.kwargs,
                                 max_episode_steps=spec.max_steps, mode_names=mod.MODE_NAMES,
                                 algorithm_name=f"mmgail {args.env} {expert} expert",
                                 description=f"{args.env}: {per_mode} episodes per mode of the {expert} expert "
                                             f"(seed {args.seed}); the mode of each episode is in its metadata",
                                 register=spec.register))
    print(json.dumps({"out": out, "path": where, "env": args.env, "expert": expert, "episodes": len(episodes),
                      "per_mode": per_mode, "seed": args.seed,
                      "steps": int(sum(e.length for e in episodes))}, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mmgail", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train a model", formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="config keys (--set key=value or in FILE.toml):\n" + describe_keys())
    t.add_argument("--config", metavar="FILE.toml", help="TOML file with config keys")
    t.add_argument("--env", help=f"{describe_choices()} (default: circle)")
    t.add_argument("--demos", metavar="DATASET",
                   help="demonstrations of a Gymnasium task: a local Minari dataset id or directory, or an .npz "
                   "(observations, actions, lengths); alone, the environment is the one the dataset records")
    t.add_argument("--model", choices=MODEL_NAMES,
                   help="model to train (default: ours); see the config key 'model'")
    t.add_argument("--no-manifold", action="store_true",
                   help="motion: imitate directly on the 63-dim poses (ablation; same as --set motion_manifold=false)")
    t.add_argument("--out", metavar="RUN_DIR", help="run directory (default: runs/<env>-seed<seed>)")
    t.add_argument("--iterations", type=int, help="PPO iterations (default 3000)")
    t.add_argument("--until", metavar="BARS", help="stop early once the quick evaluation meets these bars twice in "
                   "a row, e.g. precision=0.9,s_mse=1e-4 (needs --set eval_every=N; see the key 'until')")
    t.add_argument("--seed", type=int, help="seed (default 0)")
    t.add_argument("--runtime", choices=("inline", "ray"), help="inline (one process) or ray")
    t.add_argument("--actors", type=int, help="rollout actors (default 8)")
    t.add_argument("--mode", choices=("sync", "pipelined", "async"),
                   help="ray runtime: sync (on-policy, reproducible), pipelined (one-version lag, reproducible) or async")
    t.add_argument("--address", help="Ray cluster address (e.g. auto); default: RAY_ADDRESS, else local mode")
    t.add_argument("--metrics-port", type=int, help="Prometheus port (default 9400; 0 = any free port, -1 = off)")
    t.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from its last checkpoint")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="evaluate a run: prints JSON, writes figures into the run directory")
    e.add_argument("run_dir")
    e.add_argument("--weights", choices=("average", "current"), default="average",
                   help="the run's weight average where it keeps one (average_decay > 0; the default), or the "
                   "current weights")
    e.add_argument("--trajectories", type=int, help="held-out trajectories (default: the run's eval_trajectories)")
    e.add_argument("--samples", type=int, help="samples per trajectory (default: the run's eval_samples)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--no-figures", action="store_true")
    e.add_argument("--reference", metavar="FILE.npz", help="also score these trajectories as if they were the "
                   "run's samples (a noise floor: fresh draws of the generator that made the data); point tasks")
    e.set_defaults(func=cmd_eval)

    g = sub.add_parser("generate", help="generate trajectories: codes drawn from the prior (default), from the "
                       "demonstrations' codes (--from-demos), or given (--z, --interpolate)")
    g.add_argument("run_dir")
    g.add_argument("--weights", choices=("average", "current"), default="average",
                   help="the run's weight average where it keeps one (average_decay > 0; the default), or the "
                   "current weights")
    g.add_argument("--samples", type=int, help="codes to draw (default 8)")
    g.add_argument("--from-demos", action="store_true",
                   help="draw codes from the aggregate posterior of the training demonstrations (q(z | a window of "
                   "a random demonstration)) instead of N(0, I)")
    g.add_argument("--z", help="latent code, e.g. 0.3,-1.2 (several: '0,0;1,1')")
    g.add_argument("--interpolate", nargs=2, metavar=("Z1", "Z2"),
                   help="generate along the line from code Z1 to code Z2 (--steps codes, ends included)")
    g.add_argument("--interpolate-from", help=argparse.SUPPRESS)
    g.add_argument("--interpolate-to", help=argparse.SUPPRESS)
    g.add_argument("--steps", type=int, help="with --interpolate: number of codes (default 5); "
                   "otherwise: trajectory length (same as --length)")
    g.add_argument("--length", type=int, help="steps to generate (default: the task's episode length)")
    g.add_argument("--start", metavar="X,Y", help="start position (default: the task's first start point)")
    g.add_argument("--start-demo", type=int, metavar="I", help="start where training demonstration I starts")
    g.add_argument("--out", help="output path without suffix (default: RUN_DIR/generated)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--force", action="store_true", help="overwrite existing output files")
    g.set_defaults(func=cmd_generate)

    c = sub.add_parser("compare", help="judge a change against the defaults' spread over seeds (the rule for "
                       "changes that round differently); prints JSON, exit 1 when it fails")
    c.add_argument("--defaults", nargs="+", required=True, metavar="EVAL",
                   help="the defaults' evaluations: eval.json files, run directories, or a set kept in docs/")
    c.add_argument("--change", nargs="+", required=True, metavar="EVAL", help="the change's evaluations (3 seeds)")
    c.add_argument("--metrics", help="comma-separated metrics to judge (default: every one all evaluations give "
                   "of precision, min_mode_share, silhouette, s_mse, r_mse)")
    c.set_defaults(func=cmd_compare)

    b = sub.add_parser("bench", help="measure throughput and memory; prints JSON")
    b.add_argument("what", nargs="?", default="all", choices=("all", "wire", "rollout", "learner", "ppo", "e2e"))
    b.add_argument("--env", default=DEFAULT_TASK)
    b.add_argument("--seconds", type=float, default=5.0, help="duration of each micro-benchmark")
    b.add_argument("--actors", default="1,2,4,8", help="actor counts for the end-to-end runs")
    b.add_argument("--iterations", type=int, default=12, help="iterations per end-to-end run (first 2 are warm-up)")
    b.add_argument("--modes", default="sync,pipelined,async", help="runtime modes of the end-to-end runs")
    b.add_argument("--envs", help="envs per actor to try in the end-to-end runs, e.g. 1,2,4 (default: the "
                   "config's); the horizon shrinks so that every run has the same steps per update")
    b.add_argument("--rounds", type=int, default=1, help="on a simulator task: repeat the end-to-end "
                   "runs and the environment alone this many times, in turns, and summarise the ratios")
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    b.set_defaults(func=cmd_bench)

    r = sub.add_parser("reproduce", help="train and evaluate every model of the paper's comparison; tables")
    r.add_argument("--env", default=DEFAULT_TASK, help=describe_choices())
    r.add_argument("--seeds", type=int, default=3, help="seeds per model (0 .. N-1)")
    r.add_argument("--out", help="output directory (default: runs/reproduce-<env>)")
    r.add_argument("--models", default=",".join(MODEL_NAMES),
                   help="comma-separated subset of the models")
    r.add_argument("--runtime", choices=("ray", "inline"), help="runtime of the GAIL-family models (default: ray)")
    r.add_argument("--address", help="Ray cluster address (default: start a local one)")
    r.add_argument("--eval-samples", type=int, help="samples per held-out trajectory (default: eval_samples)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config for every model, e.g. iterations=500 or bc_iterations=20000")
    r.set_defaults(func=cmd_reproduce)

    d = sub.add_parser("demos", help="record a built-in task's expert demonstrations: an .npz, or a Minari dataset "
                       "for a Gymnasium task (--out DATASET_ID)")
    d.add_argument("--env", default=DEFAULT_TASK)
    d.add_argument("--expert", help="which of the task's experts (maze3: waypoint; highway-styles: idm-mobil, "
                   "idm-mobil-jitter)")
    d.add_argument("--out", default="demos.npz", help="an .npz path, or (Gymnasium tasks) a Minari dataset id "
                   "such as maze3-waypoint-v0, written under MINARI_DATASETS_PATH")
    d.add_argument("--per-mode", type=int, help="episodes per mode (default: the task's demos_per_mode)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--suite", metavar="FAMILY", help="write a dataset of the user-style suite instead "
                   "(petals, lanes, helices, slow, mixed; labels kept for evaluation only); --per-mode is then "
                   "the smallest mode's size (default 64)")
    d.set_defaults(func=cmd_demos)
    return p


_CODE = re.compile(r"^\s*-?[0-9.]")


def _protect_codes(argv: list[str]) -> list[str]:
    """Let latent codes that start with '-' follow --z / --interpolate (argparse would read
    '-1,0' as an option): rewrite them into the '--opt=value' form."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a == "--z" and i + 1 < len(argv) and _CODE.match(argv[i + 1]):
            out.append(f"--z={argv[i + 1]}")
            i += 2
            continue
        if a == "--interpolate" and i + 2 < len(argv) and all(_CODE.match(v) for v in argv[i + 1:i + 3]):
            out.extend([f"--interpolate-from={argv[i + 1]}", f"--interpolate-to={argv[i + 2]}"])
            i += 3
            continue
        out.append(a)
        i += 1
    return out


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


@contextmanager
def stop_signals():
    """SIGINT and SIGTERM end a command as Ctrl-C does (KeyboardInterrupt: cleanups run, the
    command says it was interrupted), whatever the process inherited. A job started in the
    background by a script inherits SIGINT ignored, and a Ray start leaves its own SIGTERM handler
    (``sys.exit``) behind; without this, ``kill -INT`` between two trainings of ``reproduce`` did
    nothing. Training itself replaces both with its graceful stop (``learner.runtime.loop.StopFlag``)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def main(argv: list[str] | None = None) -> int:
    argv = _protect_codes(list(sys.argv[1:] if argv is None else argv))
    args = build_parser().parse_args(argv)
    if getattr(args, "interpolate_from", None) is not None:
        args.interpolate = [args.interpolate_from, args.interpolate_to]
    try:
        with stop_signals():
            return args.func(args)
    except _user_errors() as exc:
        print(f"mmgail {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mmgail {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
