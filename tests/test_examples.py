"""The examples run as the README says: a custom controller from the command line, and a script
that drives ``testbed.Env`` by hand."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # closed-loop runs of the examples

ROOT = Path(__file__).resolve().parents[1]


def test_the_custom_controller_runs_from_the_command_line(tmp_path) -> None:
    out = tmp_path / "mine.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "testbed.cli.main", "run", "--controller",
         "examples.my_controller:MyController", "--controller-option", "cruise_mps=1.0",
         "--risk", "3", "--duration", "14", "--out", str(out), "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["controller"]["target"] == "examples.my_controller:MyController"
    assert result["controller"]["options"] == {"cruise_mps": 1.0}
    assert result["controller"]["version"] == "1"
    # it slowed to 0.4 m/s for the bump (r = 1.7 J a border) and crossed it within 3 J
    assert result["max_predicted_risk_j"] <= 3.0
    hits = [i for i in result["impacts"] if i["obstacle"] == "speed_bump"]
    assert hits and max(h["speed_mps"] for h in hits) < 0.5
    assert max(h["measured_j"] for h in hits) <= 3.0


def test_the_env_script_drives_over_the_bump(tmp_path) -> None:
    proc = subprocess.run(
        [sys.executable, "examples/drive_env.py", "--duration", "13", "--out",
         str(tmp_path / "env.mcap")],
        cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert any("hit speed_bump" in line for line in lines), proc.stdout
    assert lines[-1].startswith("outcome: timeout")
    assert (tmp_path / "env-0.mcap").exists()
