"""``mmgail compare``: the rule for a change that rounds differently from the defaults.

A change to a default that does not reproduce the defaults bit for bit cannot be judged against
one number: the same code spreads over seeds (traffic's R-MSE spans 0.00494-0.00514 over six).
So it is judged against the defaults' own spread, measured once on several seeds (six):

- each metric's mean over the change's seeds (three) lies within the defaults' mean +- 2 sd
  (sample sd), and
- every seed of the change lies within the defaults' range (min to max) widened by 10 % of that
  range on each side.

Both tests are applied on the worse side only: a metric may be better than the defaults by any
margin (reported as ``better``), since the rule guards against losing quality. Higher is better
for precision, min_mode_share and silhouette; lower for s_mse and r_mse. A change that is
bit-identical (same weights for a fixed seed) needs no retraining and no comparison.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# metric -> +1 where higher is better, -1 where lower is
DIRECTIONS = {"precision": 1, "min_mode_share": 1, "silhouette": 1, "s_mse": -1, "r_mse": -1}
SD_WIDTH = 2.0          # the mean's band: defaults' mean +- SD_WIDTH sd
RANGE_WIDEN = 0.10      # every seed's band: the defaults' range widened by this share of it


class CompareError(ValueError):
    """A file that is not an evaluation, or sets that cannot be compared."""


@dataclass(frozen=True)
class Evaluation:
    """The scalar metrics of one ``mmgail eval`` result, with where it came from."""
    source: str
    env: str
    model: str | None
    metrics: dict[str, float]


def _evaluation(data, source: str) -> Evaluation:
    if not isinstance(data, dict) or "env" not in data:
        raise CompareError(f"{source}: not an `mmgail eval` result (no 'env')")
    metrics = {}
    for name in DIRECTIONS:
        v = data.get(name)
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise CompareError(f"{source}: {name}={v!r} is not a finite number")
        metrics[name] = float(v)
    return Evaluation(source=source, env=str(data["env"]), model=data.get("model"), metrics=metrics)


def load_evaluations(path: str | Path) -> list[Evaluation]:
    """The evaluations in ``path``: an ``eval.json``, a run directory holding one, or a set kept in
    ``docs/`` (a JSON object whose ``evaluations`` is a list of eval results, e.g. the defaults'
    six seeds); one-line errors for anything else."""
    p = Path(path)
    if p.is_dir():
        p = p / "eval.json"
    if not p.is_file():
        raise CompareError(f"{path}: no such evaluation (an eval.json, a run directory that `mmgail eval` "
                           "has written one into, or a set of them)")
    try:
        data = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise CompareError(f"{p}: not a JSON evaluation ({type(exc).__name__})") from None
    if isinstance(data, dict) and "evaluations" in data:
        items = data["evaluations"]
        if not isinstance(items, list) or not items:
            raise CompareError(f"{p}: 'evaluations' must be a non-empty list of eval results")
        return [_evaluation(item, f"{p}[{i}]") for i, item in enumerate(items)]
    return [_evaluation(data, str(p))]


def judge_metric(name: str, defaults: list[float], change: list[float]) -> dict:
    """The rule for one metric (see the module docstring): the bands, the change's mean and
    seeds, and whether it passes."""
    if name not in DIRECTIONS:
        raise CompareError(f"unknown metric {name!r}; one of {', '.join(DIRECTIONS)}")
    if len(defaults) < 2:
        raise CompareError(f"{name}: the defaults need at least 2 seeds for a spread, got {len(defaults)}")
    if not change:
        raise CompareError(f"{name}: no seed of the change")
    sign = DIRECTIONS[name]
    d, c = np.asarray(defaults, dtype=np.float64), np.asarray(change, dtype=np.float64)
    mean, sd = float(d.mean()), float(d.std(ddof=1))
    lo, hi = float(d.min()), float(d.max())
    widen = RANGE_WIDEN * (hi - lo)
    band_mean = (mean - SD_WIDTH * sd, mean + SD_WIDTH * sd)
    band_seed = (lo - widen, hi + widen)
    c_mean = float(c.mean())
    if sign > 0:       # worse is lower
        mean_ok, worse_seeds = c_mean >= band_mean[0], [float(v) for v in c if v < band_seed[0]]
        better = c_mean > band_mean[1]
    else:
        mean_ok, worse_seeds = c_mean <= band_mean[1], [float(v) for v in c if v > band_seed[1]]
        better = c_mean < band_mean[0]
    return {"metric": name, "higher_is_better": sign > 0,
            "defaults": {"seeds": len(d), "mean": mean, "sd": sd, "min": lo, "max": hi},
            "mean_band": list(band_mean), "seed_band": list(band_seed),
            "change": {"seeds": len(c), "mean": c_mean, "values": [float(v) for v in c]},
            "mean_within": bool(mean_ok), "seeds_outside": worse_seeds, "better": bool(better),
            "passes": bool(mean_ok and not worse_seeds)}


def compare(defaults: list[Evaluation], change: list[Evaluation], metrics: list[str] | None = None) -> dict:
    """Every metric that all the evaluations report (or ``metrics``) judged by the rule."""
    if not defaults or not change:
        raise CompareError("compare needs the defaults' evaluations and the change's")
    envs = {e.env for e in defaults + change}
    if len(envs) > 1:
        raise CompareError(f"the evaluations are of different tasks: {', '.join(sorted(envs))}")
    common = [m for m in DIRECTIONS if all(m in e.metrics for e in defaults + change)]
    names = common if metrics is None else metrics
    missing = [m for m in names if m not in common]
    if missing:
        raise CompareError(f"not every evaluation reports {', '.join(missing)}")
    if not names:
        raise CompareError("no metric that every evaluation reports")
    judged = [judge_metric(m, [e.metrics[m] for e in defaults], [e.metrics[m] for e in change]) for m in names]
    return {"env": envs.pop(), "rule": {"mean_band_sd": SD_WIDTH, "seed_band_widen": RANGE_WIDEN},
            "defaults": [e.source for e in defaults], "change": [e.source for e in change],
            "metrics": judged, "passes": all(j["passes"] for j in judged)}


def summary_lines(result: dict) -> list[str]:
    """One line per metric, for a person."""
    out = []
    for j in result["metrics"]:
        d, c = j["defaults"], j["change"]
        verdict = "passes" if j["passes"] else "FAILS"
        why = []
        if not j["mean_within"]:
            why.append(f"mean outside {j['mean_band'][0]:.4g}..{j['mean_band'][1]:.4g}")
        if j["seeds_outside"]:
            why.append(f"seeds {', '.join(f'{v:.4g}' for v in j['seeds_outside'])} outside "
                       f"{j['seed_band'][0]:.4g}..{j['seed_band'][1]:.4g}")
        if j["better"]:
            why.append("better than the defaults' band")
        out.append(f"{j['metric']}: change {c['mean']:.4g} ({c['seeds']} seeds) vs defaults {d['mean']:.4g} "
                   f"+- {d['sd']:.2g} ({d['seeds']} seeds): {verdict}" + (f" ({'; '.join(why)})" if why else ""))
    return out
