"""The README's results tables, generated from the measurements in ``docs/*.json``.

Each table sits in the README between ``<!-- table:NAME -->`` and ``<!-- /table:NAME -->``.

    python docs/make_tables.py            # rewrite the tables in README.md
    python docs/make_tables.py --check    # exit 1 (and name the table) where README.md disagrees

``tests/test_docs.py`` runs the check, so a table edited by hand or a JSON file changed without
regenerating fails the suite. The paper's numbers come from the model registry
(``common/models.py``), the measured ones only from the JSON files named below.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
README = HERE.parent / "README.md"


@dataclass(frozen=True)
class Row:
    label: str
    file: str          # under docs/
    key: str | None    # the entry in that file: a list of per-seed runs, or a dict seed -> run; None: the file is one run


@dataclass(frozen=True)
class Table:
    name: str
    env: str           # for the paper's numbers
    rows: tuple[Row, ...]
    columns: tuple[str, ...]
    digits: int = 3    # decimals of the MSEs (x1e-3)


TABLES = (
    Table("circle", "circle", (
        Row("defaults", "results_circle_quality.json", "defaults, per-part evaluation streams (2026-12-18)"),
        Row("the paper's configuration (`--config docs/paper.toml`)", "results_circle_quality.json",
            "paper config, per-part evaluation streams (2026-12-18)"),
    ), ("s_mse", "r_mse", "precision", "min_share")),
    Table("traffic", "traffic", (
        Row("defaults", "results_traffic_quality.json", "defaults (traffic), per-part evaluation streams (2026-12-18)"),
        Row("the paper's configuration (`--config docs/paper.toml`)", "results_traffic_quality.json",
            "paper config, per-part evaluation streams (2026-12-18)"),
    ), ("s_mse", "r_mse", "precision", "min_share"), digits=4),
    Table("maze3", "maze3", (
        Row("defaults, 3,000 iterations", "results_maze3.json", "encoder_hides_goal"),
        Row("before: the encoder saw the goal (`encoder_constants = keep`), 3,000 iterations", "results_maze3.json",
            "landed_defaults_part_streams"),
    ), ("s_mse", "r_mse", "precision", "success", "min_share")),
    Table("highway", "highway-styles", (
        Row("defaults (the lanes beside in the observation, `lane_features`), 700 iterations",
            "results_highway_lanes_2026-12-24.json", "lane_features, 700 iterations (3 seeds)"),
        Row("BC, 100,000 steps", "results_highway_lanes_2026-12-24.json", "bc, 100,000 steps (3 seeds)"),
        Row("cVAE-BC, 25,000 steps", "results_highway_lanes_2026-12-24.json", "cvae-bc, 25,000 steps (3 seeds)"),
        Row("GAIL, 700 iterations", "results_highway_lanes_2026-12-24.json", "gail, 700 iterations (3 seeds)"),
    ), ("precision", "min_share", "crash", "s_mse", "r_mse")),
    Table("motion", "motion", (
        Row("defaults (one seed so far)", "results_motion_2026-12-20.json", "defaults (2026-12-20)"),
        Row("the paper's configuration (`--config docs/paper.toml`)", "results_motion_2026-12-20.json",
            "paper config (2026-12-20)"),
    ), ("s_mse", "r_mse", "precision", "min_share")),
)

HEADERS = {"s_mse": "S-MSE ×1e-3", "r_mse": "R-MSE ×1e-3", "precision": "precision",
           "success": "success", "min_share": "smallest mode share", "crash": "crash rate"}
FIELDS = {"s_mse": "s_mse_x1e3", "r_mse": "r_mse_x1e3", "precision": "precision", "success": "success",
          "min_share": "min_mode_share", "crash": "crash_rate"}
MSE_COLUMNS = {"s_mse", "r_mse"}      # shown with the table's digits; the rest with 2
WORST_IS_MAX = {"s_mse", "r_mse", "crash"}


def runs_of(row: Row) -> list[dict]:
    data = json.loads((HERE / row.file).read_text())
    if row.key is None:
        return [data]
    entry = data[row.key]
    return list(entry.values()) if isinstance(entry, dict) else list(entry)


def summary(values: list, column: str, digits: int) -> str:
    """mean ± sample sd [worst seed]; one value as it is. A non-finite seed is shown, never dropped.
    "–" where no seed has the metric (null: R-MSE of a model without an encoder); a metric that
    some seeds have and others lack is an error."""
    missing = [v is None for v in values]
    if all(missing):
        return "–"
    if any(missing):
        raise SystemExit(f"{column}: null on some seeds only ({values})")
    values = [float(v) for v in values]
    fmt = f"{{:.{digits}f}}" if column in MSE_COLUMNS else "{:.2f}"
    if any(v != v or v in (float("inf"), float("-inf")) for v in values):
        return "diverged (" + ", ".join(fmt.format(v) for v in values) + ")"
    if len(values) == 1:
        return fmt.format(values[0])
    worst = max(values) if column in WORST_IS_MAX else min(values)
    return f"{fmt.format(statistics.fmean(values))} ± {fmt.format(statistics.stdev(values))} [{fmt.format(worst)}]"


def paper_value(env: str, column: str) -> float | None:
    sys.path.insert(0, str(HERE.parent))
    from common.models import DEFAULT_MODEL, model_spec
    return model_spec(DEFAULT_MODEL).paper(column, env) if column in ("s_mse", "r_mse") else None


def render(table: Table) -> str:
    head = ["configuration", "seeds"] + [HEADERS[c] + (" (paper)" if paper_value(table.env, c) is not None else "")
                                         for c in table.columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in table.rows:
        runs = runs_of(row)
        cells = [row.label, str(len(runs))]
        for column in table.columns:
            text = summary([r.get(FIELDS[column]) for r in runs], column, table.digits)
            paper = paper_value(table.env, column)
            cells.append(text + (f" ({paper:.3f})" if paper is not None else ""))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def rewrite(text: str) -> tuple[str, list[str]]:
    """The README with every table regenerated, and the names of the tables that changed."""
    changed = []
    for table in TABLES:
        pattern = re.compile(rf"(<!-- table:{table.name} -->\n)(.*?)(<!-- /table:{table.name} -->)", re.S)
        match = pattern.search(text)
        if match is None:
            raise SystemExit(f"README.md has no <!-- table:{table.name} --> block")
        new = render(table) + "\n"
        if match.group(2) != new:
            changed.append(table.name)
        text = text[:match.start(2)] + new + text[match.end(2):]
    return text, changed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only compare; exit 1 where README.md disagrees")
    args = ap.parse_args(argv)
    new, changed = rewrite(README.read_text())
    if args.check:
        if changed:
            print(f"README.md tables out of date: {', '.join(changed)} (run python docs/make_tables.py)")
            return 1
        return 0
    README.write_text(new)
    print(f"rewrote {', '.join(changed) or 'nothing'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
