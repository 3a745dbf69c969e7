"""Bad input on the command line: one clear line on stderr, exit code 2, no traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

from testbed.cli.main import main

SCENARIO = "worlds/flat.toml"


def _fails_cleanly(capsys, argv: list[str], fragment: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("testbed: error: ")
    assert fragment in err[0]
    assert "Traceback" not in err[0]


@pytest.mark.parametrize(
    ("risk", "fragment"),
    [("-1", "must be >= 0"), ("nan", "must be finite"), ("abc", "must be a number"),
     ("inf", "must be finite")],
)
def test_run_rejects_bad_risk(capsys, risk: str, fragment: str) -> None:
    _fails_cleanly(capsys, ["run", SCENARIO, "--risk", risk], f"--risk: {fragment}")


@pytest.mark.parametrize(
    ("flag", "value", "fragment"),
    [("--seed", "-3", "--seed: must be >= 0"), ("--seed", "1.5", "must be an integer"),
     ("--duration", "0", "--duration: must be >="), ("--duration", "nan", "must be finite"),
     ("--nmpc-budget-ms", "-5", "--nmpc-budget-ms: must be >="),
     ("--nmpc-budget-ms", "fast", "must be a number"),
     ("--map-latency", "-1", "--map-latency: must be >= 0"),
     ("--map-latency", "0.5", "must be an integer")],
)
def test_run_rejects_bad_numbers(capsys, flag: str, value: str, fragment: str) -> None:
    _fails_cleanly(capsys, ["run", SCENARIO, flag, value], fragment)


def test_run_missing_scenario(capsys, tmp_path) -> None:
    _fails_cleanly(capsys, ["run", str(tmp_path / "nope.toml")], "file not found")


def test_run_malformed_scenario(capsys, tmp_path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [\n")
    _fails_cleanly(capsys, ["run", str(bad)], "not valid TOML")


def test_run_unwritable_out(capsys, tmp_path) -> None:
    out = tmp_path / "missing-dir" / "x.mcap"
    _fails_cleanly(capsys, ["run", SCENARIO, "--out", str(out)], "cannot write log file")


@pytest.mark.parametrize("command", ["inspect", "plot"])
def test_log_commands_reject_non_mcap(capsys, tmp_path, command: str) -> None:
    bogus = tmp_path / "x.mcap"
    bogus.write_text("not a log")
    _fails_cleanly(capsys, [command, str(bogus)], "not an MCAP file")
    _fails_cleanly(capsys, [command, str(tmp_path / "none.mcap")], "not found")
    _fails_cleanly(capsys, [command, str(tmp_path)], "not a file")


def test_real_process_exit_code_and_no_traceback(tmp_path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "testbed.cli.main", "run", SCENARIO, "--risk", "-2"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("testbed: error: ")


def test_compile_says_why_no_library_was_built(capsys, monkeypatch, tmp_path) -> None:
    # a compiler that fails at once: exit code 1, the reason on stdout, nothing left cached
    monkeypatch.setenv("TESTBED_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", "false")
    assert main(["compile"]) == 1
    out = capsys.readouterr()
    assert "expression graphs (the C build failed" in out.out
    assert "compiling the NMPC's functions" in out.err
    assert not list(tmp_path.glob("*.so"))


def test_compile_rejects_a_missing_scenario(capsys) -> None:
    _fails_cleanly(capsys, ["compile", "worlds/nope.toml"], "nope.toml")
