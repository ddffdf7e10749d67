"""The README is a user's guide whose result tables come from the measurements in docs/."""

import importlib.util
import math
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _tables():
    spec = importlib.util.spec_from_file_location("make_tables", ROOT / "docs" / "make_tables.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod        # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_readme_tables_agree_with_the_json():
    mod = _tables()
    _, changed = mod.rewrite((ROOT / "README.md").read_text())
    assert changed == [], f"run python docs/make_tables.py: {changed}"


def test_a_table_edited_by_hand_is_caught():
    mod = _tables()
    text = (ROOT / "README.md").read_text()
    block = re.search(r"<!-- table:circle -->\n(.*?)<!-- /table:circle -->", text, re.S).group(1)
    edited = text.replace(block, block.replace("0.96", "0.99", 1))
    assert edited != text
    assert mod.rewrite(edited)[1] == ["circle"]


def test_summary_by_hand():
    mod = _tables()
    assert mod.summary([1.0, 2.0, 3.0], "s_mse", 3) == "2.000 ± 1.000 [3.000]"      # worst MSE: the largest
    assert mod.summary([0.9, 0.7, 0.8], "precision", 3) == "0.80 ± 0.10 [0.70]"     # worst share: the smallest
    assert mod.summary([0.25], "min_share", 3) == "0.25"


def test_a_metric_no_seed_has_is_a_dash_and_a_partial_one_an_error():
    mod = _tables()
    assert mod.summary([None, None, None], "r_mse", 3) == "–"
    try:
        mod.summary([0.1, None, 0.2], "r_mse", 3)
    except SystemExit as e:
        assert "r_mse" in str(e)
    else:
        raise AssertionError("a metric null on one seed only was accepted")


def test_a_diverged_seed_is_shown_not_dropped():
    mod = _tables()
    text = mod.summary([0.05, math.nan, 0.07], "s_mse", 3)
    assert text.startswith("diverged") and "nan" in text and "0.050" in text and "0.070" in text


def test_readme_is_a_guide_and_its_links_resolve():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 300
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert ci in readme, "the README's test command is the one .ci/run runs"
    broken = []
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "CONTRIBUTING.md"]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" not in target and not (page.parent / target).exists():
                broken.append(f"{page.relative_to(ROOT)} -> {target}")
    assert broken == []


def test_every_docs_page_is_listed_in_the_index():
    index = (ROOT / "docs" / "README.md").read_text()
    pages = {p.name for p in (ROOT / "docs").glob("*.md")} - {"README.md"}
    assert pages and {p for p in pages if p not in index} == set()


def test_commit_subjects_fit_72_characters_from_here_on():
    """Subjects after the contributing note's commit stay within 72 characters."""
    log = subprocess.run(["git", "log", "--format=%H %s", "--", "CONTRIBUTING.md"], cwd=ROOT,
                         capture_output=True, text=True)
    if log.returncode != 0 or not log.stdout.strip():
        return  # not a git checkout, or the note is not committed yet: nothing to hold the history to
    first = log.stdout.strip().splitlines()[-1].split()[0]
    subjects = subprocess.run(["git", "log", "--format=%s", f"{first}..HEAD"], cwd=ROOT, capture_output=True,
                              text=True).stdout.splitlines()
    subjects += subprocess.run(["git", "log", "-1", "--format=%s", first], cwd=ROOT, capture_output=True,
                               text=True).stdout.splitlines()
    assert subjects and [s for s in subjects if len(s) > 72] == []
