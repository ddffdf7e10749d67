"""Cluster mode: attach to a running two-node Ray cluster; actors spread across both nodes."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.ray
ROOT = Path(__file__).resolve().parents[1]


def test_cluster_mode_spreads_actors_over_two_nodes():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("RAY_ADDRESS", None)
    out = subprocess.run([sys.executable, str(ROOT / "tests" / "cluster_two_nodes.py")], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=400)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["iteration"] == 3
    assert res["nodes"] == 2          # 8 actors x 0.25 CPU do not fit one 1-CPU node
    assert "cluster mode: attached to Ray" in out.stderr
    assert "(CURVE: encrypted, one key per actor)" in out.stderr    # cluster mode authenticates the stream
