"""A run stopped by SIGINT or SIGTERM still leaves a finished, readable MCAP log."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from testbed.logs.reader import read_log

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_finishes_the_log(tmp_path, sig) -> None:
    out = tmp_path / "sig.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "testbed.cli.main", "run", str(WORLDS / "speed_bump.toml"),
         "--out", str(out), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    deadline = time.monotonic() + 120
    # wait until the loop is running: the log has grown past its header and scene
    while time.monotonic() < deadline and (not out.exists() or out.stat().st_size < 200_000):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    log = read_log(out)
    assert log.finished and log.error is None
    assert log.metadata_json("result")["outcome"] == "interrupted"
    assert len(log.topic("/vehicle/state")) >= 3  # the loop had been running
    assert '"outcome": "interrupted"' in stdout.strip().splitlines()[-1]
