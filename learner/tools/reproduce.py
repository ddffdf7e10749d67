"""``mmgail reproduce``: train every model of the paper's comparison on one task, evaluate them all
with the same code, and write ``results.json``, ``tables.md`` (Table 1: R-MSE of the models with
an encoder; Table 2: S-MSE and model size of all models) and side-by-side Fig. 5 / Fig. 7 panels.

Every model gets the same config except ``model`` and ``seed``. A model/seed whose ``eval.json``
exists is not trained again; one with checkpoints but no evaluation resumes from its latest
checkpoint; so an interrupted reproduce picks up where it stopped.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np

from common.atomic import atomic_write_text
from common.config import ConfigError, TrainConfig
from common.models import MODEL_NAMES, model_spec
from learner.data.checkpoint import checkpoint_iteration, list_checkpoints
from learner.runtime.trainer import train

MODELS = MODEL_NAMES
ENCODER_MODELS = tuple(m for m in MODEL_NAMES if model_spec(m).has_encoder)
LABELS = {m: model_spec(m).label for m in MODEL_NAMES}
def _trained_to(run_dir: Path) -> int:
    return max((checkpoint_iteration(p) for p in list_checkpoints(run_dir)), default=0)


def run_one(cfg: TrainConfig, run_dir: Path, *, address: str | None, eval_samples: int | None,
            log: Callable[[str], None]) -> dict:
    """Train (or resume, or skip) one model/seed and evaluate it; returns its eval dict."""
    done_file = run_dir / "eval.json"
    saved_cfg = run_dir / "config.toml"
    if saved_cfg.is_file():
        old = TrainConfig.load(saved_cfg, saved=True)
        if old != cfg:
            diff = [k for k, v in cfg.to_dict().items() if old.to_dict().get(k) != v]
            raise ConfigError(f"{run_dir} holds a run with other settings ({', '.join(diff)}); "
                              "use another --out or remove it")
    if done_file.is_file():
        log(f"[{cfg.model} seed {cfg.seed}] already evaluated ({done_file}); not retrained")
        return json.loads(done_file.read_text())
    total = cfg.total_iterations
    have = _trained_to(run_dir)
    t0 = time.perf_counter()
    if have < total:
        resume = saved_cfg.is_file()     # a run dir with a config resumes (from iteration 0 if no checkpoint)
        log(f"[{cfg.model} seed {cfg.seed}] {'resuming at ' + str(have) if resume else 'training'} "
            f"-> {total} {'steps' if model_spec(cfg.model).trainer == 'bc' else 'iterations'} in {run_dir}")
        train(cfg, run_dir, resume=resume, address=address, log=log)
        if _trained_to(run_dir) < total:
            raise KeyboardInterrupt   # stopped by a signal: leave the rest for the next run
    from learner.eval.evaluate import evaluate_run, load_run
    log(f"[{cfg.model} seed {cfg.seed}] evaluating")
    res = evaluate_run(load_run(run_dir), samples=eval_samples, figures_dir=run_dir, log=log)
    res["train_seconds"] = time.perf_counter() - t0
    atomic_write_text(done_file, json.dumps(res, indent=2) + "\n")
    return res


def _mean_sd(values: list) -> tuple[float | None, float | None, int]:
    """Mean and sample sd over the finite values, and how many seeds diverged (a non-finite
    value). None (a metric the model does not have) is left out; a diverged seed is counted."""
    given = [x for x in values if x is not None]
    v = [x for x in given if math.isfinite(x)]
    diverged = len(given) - len(v)
    if not v:
        return None, None, diverged
    return float(np.mean(v)), (float(np.std(v, ddof=1)) if len(v) > 1 else 0.0), diverged


def summarize(env: str, runs: dict[str, list[dict]]) -> dict:
    summary = {}
    for model, rs in runs.items():
        row = {"seeds": len(rs)}
        for key in ("precision", "success", "r_mse_x1e3", "s_mse_x1e3", "min_mode_share", "silhouette", "crash_rate"):
            mean, sd, diverged = _mean_sd([x.get(key) for x in rs])
            row[key], row[f"{key}_sd"] = mean, sd
            if diverged:
                row[f"{key}_diverged"] = diverged
        summary[model] = {**row,
                          "model_size_mb": rs[0].get("model_size_mb") if rs else None,
                          "paper_r_mse_x1e3": model_spec(model).paper("r_mse", env),
                          "paper_s_mse_x1e3": model_spec(model).paper("s_mse", env),
                          "paper_model_size_mb": model_spec(model).paper_size_mb}
    return summary


def _fmt(m: float | None, sd: float | None, digits: int = 3, diverged: int = 0, seeds: int | None = None) -> str:
    """mean ± sd; a metric with diverged seeds says how many, then the others' mean ± sd."""
    if m is None and not diverged:
        return "-"
    text = "-" if m is None else (f"{m:.{digits}f} ± {sd:.{digits}f}" if sd is not None else f"{m:.{digits}f}")
    if diverged:
        return f"diverged on {diverged} of {seeds} seed(s); the rest {text}"
    return text


def _cell(s: dict, key: str, digits: int = 3) -> str:
    return _fmt(s[key], s[f"{key}_sd"], digits, s.get(f"{key}_diverged", 0), s.get("seeds"))


def _paper(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def markdown_tables(results: dict) -> str:
    """Table 1 (R-MSE, models with an encoder) and Table 2 (S-MSE, mode coverage, model size) of
    one task, measured mean ± sample standard deviation over seeds, beside the paper's values."""
    env, summ = results["env"], results["summary"]
    n = results.get("seeds")
    lines = [f"### {env}: Table 1, R-MSE (x1e-3), mean ± sd over {n} seed(s)", "",
             "| Model | measured | paper |", "|---|---|---|"]
    for m in ENCODER_MODELS:
        if m in summ:
            lines.append(f"| {LABELS[m]} | {_cell(summ[m], 'r_mse_x1e3')} | "
                         f"{_paper(summ[m]['paper_r_mse_x1e3'])} |")
    lines += ["", f"### {env}: Table 2, S-MSE (x1e-3), mode coverage and model size", "",
              "| Model | S-MSE measured | S-MSE paper | smallest mode share | model size (MB) | paper size (MB) |",
              "|---|---|---|---|---|---|"]
    for m in MODELS:
        if m in summ:
            s = summ[m]
            size = "-" if s["model_size_mb"] is None else f"{s['model_size_mb']:.3f}"
            lines.append(f"| {LABELS[m]} | {_cell(s, 's_mse_x1e3')} | "
                         f"{_paper(s['paper_s_mse_x1e3'])} | {_cell(s, 'min_mode_share', 2)} | "
                         f"{size} | {_paper(s['paper_model_size_mb'])} |")
    if any(summ[m].get("success") is not None for m in summ):     # tasks that step a simulator
        crash = any(summ[m].get("crash_rate") is not None for m in summ)    # a task that reports crashes
        lines += ["", f"### {env}: prior samples in the environment, mean ± sd over {n} seed(s)", "",
                  "| Model | precision | success | smallest mode share |" + (" crash rate |" if crash else ""),
                  "|---|---|---|---|" + ("---|" if crash else "")]
        for m in MODELS:
            if m in summ:
                s = summ[m]
                lines.append(f"| {LABELS[m]} | {_cell(s, 'precision', 2)} | {_cell(s, 'success', 2)} | "
                             f"{_cell(s, 'min_mode_share', 2)} |" + (f" {_cell(s, 'crash_rate', 2)} |" if crash else ""))
        ref = results.get("expert_reference")
        if ref:
            lines.append(f"| the task's expert ({ref['episodes']} fresh episodes) | {ref['precision']:.2f} | "
                         f"{1 - ref['crash_rate']:.2f} | {min(ref['mode_coverage'].values()):.2f} |"
                         + (f" {ref['crash_rate']:.2f} |" if crash else ""))
    return "\n".join(lines) + "\n"


def panels(out_png: Path, run_dirs: dict[str, Path], figure: str, title: str) -> Path | None:
    """Put each model's ``figure`` PNG (seed 0) side by side in one image."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from learner.eval import figures
    items = [(m, d / figure) for m, d in run_dirs.items() if (d / figure).is_file()]
    if not items:
        return None
    fig, axes = plt.subplots(1, len(items), figsize=(4.2 * len(items), 4.0), squeeze=False)
    for ax, (m, p) in zip(axes[0], items):
        ax.imshow(plt.imread(p))
        ax.set_title(LABELS.get(m, m))
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    figures._save(fig, out_png)
    return out_png


def reproduce(*, env: str, seeds: int, out: Path, sets: list[str], runtime: str | None,
              address: str | None, models: tuple[str, ...] = MODELS, eval_samples: int | None = None,
              log: Callable[[str], None] = print) -> dict:
    if seeds < 1:
        raise ConfigError(f"--seeds {seeds}: must be >= 1")
    unknown = [m for m in models if m not in MODELS]
    if unknown:
        raise ConfigError(f"--models: unknown {', '.join(unknown)}; choose from {', '.join(MODELS)}")
    out.mkdir(parents=True, exist_ok=True)
    runs: dict[str, list[dict]] = {}
    seed0_dirs: dict[str, Path] = {}
    jobs = [(m, k) for m in models for k in range(seeds)]
    t0 = time.perf_counter()
    for j, (model, seed) in enumerate(jobs):
        cfg = TrainConfig.load(None, sets, env=env, model=model, seed=seed, runtime=runtime).with_absolute_paths()
        run_dir = out / f"{model}-seed{seed}"
        log(f"== reproduce {env}: {j + 1}/{len(jobs)} {LABELS[model]} seed {seed} "
            f"[{time.perf_counter() - t0:.0f} s elapsed]")
        res = run_one(cfg, run_dir, address=address, eval_samples=eval_samples, log=log)
        runs.setdefault(model, []).append(res)
        if seed == 0:
            seed0_dirs[model] = run_dir
    results = {"env": env, "seeds": seeds, "settings": sets, "models": list(models),
               "runs": {m: [{k: r.get(k) for k in ("iteration", "r_mse_x1e3", "s_mse_x1e3", "model_size_mb",
                                                    "mode_coverage", "min_mode_share", "silhouette",
                                                    "precision", "success",
                                                    "train_seconds", "checkpoint")} for r in rs]
                        for m, rs in runs.items()},
               "summary": summarize(env, runs)}
    # the task's expert judged as the samples are: one draw, the same for every run (same held-out
    # set, same evaluation seed)
    results["expert_reference"] = next((r["expert_reference"] for rs in runs.values() for r in rs
                                        if r.get("expert_reference")), None)
    atomic_write_text(out / "results.json", json.dumps(results, indent=2) + "\n")
    atomic_write_text(out / "tables.md", markdown_tables(results))
    figs = [panels(out / "fig5_panels.png", seed0_dirs, "fig5_reconstruction.png", f"{env}: reconstructions"),
            panels(out / "fig7_panels.png", seed0_dirs, "fig7_interpolation.png", f"{env}: interpolation"),
            panels(out / "prior_samples_panels.png", seed0_dirs, "fig_prior_samples.png", f"{env}: prior samples")]
    results["figures"] = [str(f) for f in figs if f is not None]
    log(f"reproduce {env}: results in {out / 'results.json'}, tables in {out / 'tables.md'}")
    return results
