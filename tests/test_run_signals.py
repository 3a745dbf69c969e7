"""A run stopped by SIGINT or SIGTERM still leaves a finished, readable MCAP log."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from testbed.errors import LogError
from testbed.logs.reader import read_log

WORLDS = Path(__file__).resolve().parents[1] / "worlds"

pytestmark = pytest.mark.slow  # closed-loop runs interrupted by a signal


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_finishes_the_log(tmp_path, sig) -> None:
    out = tmp_path / "sig.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "testbed.cli.main", "run", str(WORLDS / "speed_bump.toml"),
         "--out", str(out), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    deadline = time.monotonic() + 120
    # wait until the loop is running: vehicle states are in the flushed part of the log
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if out.exists() and out.stat().st_size > 0:
            with contextlib.suppress(LogError):
                if len(read_log(out, topics=["/vehicle/state"]).topic("/vehicle/state")) >= 3:
                    break
        time.sleep(0.3)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    log = read_log(out)
    assert log.finished and log.error is None
    assert log.metadata_json("result")["outcome"] == "interrupted"
    assert len(log.topic("/vehicle/state")) >= 3  # the loop had been running
    assert '"outcome": "interrupted"' in stdout.strip().splitlines()[-1]
