"""deploy/ files parse, and the names they reference exist in the code."""
import json
import shutil
import subprocess
import re
from pathlib import Path

import yaml

from common.config import TrainConfig
from learner.tools.cli import build_parser
from learner.runtime.telemetry import METRIC_NAMES, Telemetry

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


def _load(name):
    return yaml.safe_load((DEPLOY / name).read_text())


def test_yaml_files_parse_and_kuberay_api_version():
    for f in sorted(DEPLOY.rglob("*.y*ml")):
        assert yaml.safe_load(f.read_text()) is not None, f
    for name, kind in (("kuberay/raycluster.yaml", "RayCluster"), ("kuberay/rayjob.yaml", "RayJob")):
        doc = _load(name)
        assert doc["apiVersion"] == "ray.io/v1" and doc["kind"] == kind


def test_prometheus_scrapes_the_learner_default_port():
    doc = _load("prometheus.yml")
    targets = [t for job in doc["scrape_configs"] if job["job_name"] == "mmgail-learner"
               for sc in job["static_configs"] for t in sc["targets"]]
    assert targets == [f"127.0.0.1:{TrainConfig().metrics_port}"]


def test_kuberay_exposes_metrics_port_and_uses_the_entry_point():
    port = TrainConfig().metrics_port
    head = _load("kuberay/raycluster.yaml")["spec"]["headGroupSpec"]["template"]
    ports = [p["containerPort"] for c in head["spec"]["containers"] for p in c.get("ports", [])]
    assert port in ports
    assert head["metadata"]["annotations"]["prometheus.io/port"] == str(port)
    job = _load("kuberay/rayjob.yaml")
    entry = job["spec"]["entrypoint"].split()
    assert entry[:2] == ["mmgail", "train"]
    # every flag of the entry point is one the CLI knows, and every --set key exists
    args = build_parser().parse_args(entry[1:])
    TrainConfig.load(None, args.set)
    assert (DEPLOY.parent / "pyproject.toml").read_text().count('mmgail = "learner.tools.cli:main"') == 1


def test_dashboard_metric_names_exist():
    dash = json.loads((DEPLOY / "grafana" / "dashboards" / "mmgail.json").read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p["targets"]]
    used = {m for e in exprs for m in re.findall(r"mmgail_[a-z0-9_]+", e)}
    assert used and used <= set(METRIC_NAMES), used - set(METRIC_NAMES)
    # and METRIC_NAMES is exactly what Telemetry registers
    registered = {m.name for m in Telemetry().registry.collect()}
    counters = {n[: -len("_total")] for n in METRIC_NAMES if n.endswith("_total")}
    assert registered == {n for n in METRIC_NAMES if not n.endswith("_total")} | counters
    for panel in ("Env steps per second", "Policy lag (versions)", "Losses", "Discriminator accuracy",
                  "VAIL beta and KL", "Actors alive / restarts", "Rejected messages", "Seconds since last checkpoint"):
        assert panel in [p["title"] for p in dash["panels"]]


def test_grafana_provisioning_points_at_the_dashboard_datasource():
    ds = _load("grafana/provisioning/datasources/prometheus.yml")["datasources"][0]
    dash = json.loads((DEPLOY / "grafana" / "dashboards" / "mmgail.json").read_text())
    uids = {t["datasource"]["uid"] for p in dash["panels"] for t in p["targets"]}
    assert uids == {ds["uid"]}


def test_manifests_keep_the_dashboard_off_public_interfaces():
    import yaml
    launcher = (DEPLOY / "ray-cluster.yaml").read_text()
    assert "--dashboard-host=127.0.0.1" in launcher and "--dashboard-host=0.0.0.0" not in launcher
    for name in ("raycluster.yaml", "rayjob.yaml"):
        text = (DEPLOY / "kuberay" / name).read_text()
        assert "LoadBalancer" not in text and "NodePort" not in text, name   # no external Service
        for doc in yaml.safe_load_all(text):
            spec = doc["spec"].get("rayClusterSpec", doc["spec"])
            assert spec["headGroupSpec"].get("serviceType", "ClusterIP") == "ClusterIP", name


def test_gauges_without_a_measurement_have_no_sample():
    from prometheus_client import generate_latest
    tel = Telemetry()
    text = generate_latest(tel.registry).decode()
    samples = {line.split(" ")[0] for line in text.splitlines() if line and not line.startswith("#")}
    for name in ("mmgail_eval_r_mse", "mmgail_eval_s_mse", "mmgail_last_checkpoint_timestamp_seconds",
                 "mmgail_policy_lag_versions", "mmgail_eval_precision_ratio", "mmgail_eval_posterior_mmd2"):
        assert name not in samples, name          # "not measured yet" is not a 0
        assert f"# TYPE {name} gauge" in text      # but the metric is declared
    tel.record_update({"eval/r_mse": None, "eval/s_mse": 0.002, "policy/lag": 1.0, "eval/precision": 0.25,
                       "loss/mmd": 0.125, "loss/corrective_nll": -1.5})
    text = generate_latest(tel.registry).decode()
    assert "mmgail_eval_s_mse 0.002" in text and "mmgail_policy_lag_versions 1.0" in text
    assert "mmgail_eval_precision_ratio 0.25" in text and 'mmgail_loss{term="mmd"} 0.125' in text
    assert 'mmgail_loss{term="corrective_nll"} -1.5' in text
    assert not any(line.startswith("mmgail_eval_r_mse ") for line in text.splitlines())


def test_alert_rules_load_and_name_real_metrics():
    assert "alerts.yml" in _load("prometheus.yml")["rule_files"]
    rules = [r for g in _load("alerts.yml")["groups"] for r in g["rules"]]
    used = {m for r in rules for m in re.findall(r"mmgail_[a-z0-9_]+", r["expr"])}
    assert len(rules) >= 5 and used and used <= set(METRIC_NAMES), used - set(METRIC_NAMES)
    assert all(r["alert"].startswith("Mmgail") and r["annotations"]["summary"] for r in rules)
    promtool = shutil.which("promtool")
    if promtool:
        out = subprocess.run([promtool, "check", "rules", str(DEPLOY / "alerts.yml")], capture_output=True, text=True)
        assert out.returncode == 0, out.stdout + out.stderr


def test_committed_results_carry_no_machine_paths():
    files = subprocess.run(["git", "ls-files", "docs", "README.md"], cwd=DEPLOY.parent, capture_output=True,
                           text=True).stdout.split()
    assert "README.md" in files and any(f.endswith(".json") for f in files), "not a git checkout with docs"
    bad = []
    for f in files:
        if f.endswith((".json", ".md")):
            text = (DEPLOY.parent / f).read_text()
            bad += [f"{f}: {m}" for m in re.findall(r'"(/(?:work|root|home|tmp)/[^"]*)"', text)]
    assert bad == []


def test_install_takes_torch_from_the_index_it_is_given(tmp_path):
    """deploy/install.sh with MMGAIL_TORCH_INDEX hands that index to pip for torch, and only for torch."""
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    log = tmp_path / "calls"
    fake = venv / "bin" / "python"      # records every call; "import torch" fails, so torch gets installed
    fake.write_text(f'#!/bin/sh\necho "$@" >> {log}\ncase "$*" in *"import torch"*) exit 1;; esac\nexit 0\n')
    fake.chmod(0o755)
    env = {"PATH": "/usr/bin:/bin", "MMGAIL_VENV": str(venv), "MMGAIL_EXTRAS": ""}
    for index, expect in (("https://example.invalid/cpu", "--index-url https://example.invalid/cpu"), ("", None)):
        log.write_text("")
        run = subprocess.run(["bash", str(DEPLOY / "install.sh")], env={**env, "MMGAIL_TORCH_INDEX": index},
                             capture_output=True, text=True)
        assert run.returncode == 0, run.stderr
        calls = log.read_text().splitlines()
        torch_call = [c for c in calls if "install torch==2.13.0" in c]
        project_call = [c for c in calls if "install -e" in c]
        assert len(torch_call) == 1 and len(project_call) == 1, calls
        assert ("--index-url" in torch_call[0]) == (expect is not None) and (expect or "") in torch_call[0]
        assert "--index-url" not in project_call[0]
