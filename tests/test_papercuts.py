"""Papercuts of the command line: no PyBullet chatter on stdout/stderr, ``testbed urdf`` (and
``python -m testbed.robot.urdf --help``), ``testbed run --log-points every-N|off``."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from testbed.cli.main import main
from testbed.errors import ConfigError
from testbed.logs.reader import read_log

ROOT = Path(__file__).resolve().parents[1]
ROBOT = ROOT / "robots" / "ackermann_car.toml"


def _testbed(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "testbed.cli.main", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout, check=False)


def _no_pybullet_chatter(proc: subprocess.CompletedProcess) -> None:
    assert "argv[0]=" not in proc.stdout
    assert "pybullet build time" not in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("controller", [
    "pure-pursuit", pytest.param("nmpc", marks=pytest.mark.slow)])
def test_run_json_prints_one_json_line_and_no_pybullet_chatter(tmp_path, controller) -> None:
    proc = _testbed("run", "--duration", "0.3", "--json", "--controller", controller,
                    "--out", str(tmp_path / "run.mcap"))
    assert proc.returncode == 0, proc.stderr
    _no_pybullet_chatter(proc)
    lines = proc.stdout.splitlines()
    assert len(lines) == 1, lines
    assert json.loads(lines[0])["sim_time_s"] == pytest.approx(0.3)


def test_connections_print_nothing() -> None:
    # every connection used to print "argv[0]=" on stdout, the first import a build-time line
    code = ("from testbed.sim.simulation import connect\n"
            "clients = [connect() for _ in range(3)]\n"
            "print('ok', flush=True)\n"
            "import os; os.write(2, b'stderr still works\\n')\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "ok\n"
    assert proc.stderr == "stderr still works\n"


def test_python_m_urdf_help_and_errors_are_the_commands() -> None:
    proc = subprocess.run([sys.executable, "-m", "testbed.robot.urdf", "--help"],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0 and "ROBOT_TOML" in proc.stdout and "--out" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "testbed.robot.urdf", "nope.toml"],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("testbed: error: ") and "nope.toml" in proc.stderr


def test_urdf_command_writes_next_to_the_toml_or_to_out(tmp_path, capsys) -> None:
    from testbed.robot import load_robot
    from testbed.robot.urdf import car_urdf

    expected = car_urdf(load_robot(ROBOT))
    assert main(["urdf", "--out", str(tmp_path / "car.urdf")]) == 0  # default robot
    assert (tmp_path / "car.urdf").read_text(encoding="utf-8") == expected
    toml = tmp_path / "robot" / "car.toml"
    toml.parent.mkdir()
    shutil.copy(ROBOT, toml)
    assert main(["urdf", str(toml)]) == 0
    written = toml.parent / load_robot(toml).urdf_file
    assert written.read_text(encoding="utf-8") == expected
    assert capsys.readouterr().out.splitlines()[-1] == f"wrote {written}"
    assert main(["urdf", "--out", "-"]) == 0
    assert capsys.readouterr().out == expected


def test_a_missing_urdf_names_the_command_that_makes_it(tmp_path) -> None:
    from testbed.robot import load_robot
    from testbed.sim import Simulation

    toml = tmp_path / "car.toml"
    shutil.copy(ROBOT, toml)
    with pytest.raises(ConfigError, match="testbed urdf"):
        Simulation(None, load_robot(toml))
    (tmp_path / load_robot(toml).urdf_file).write_text("<robot/>\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="regenerate it with testbed urdf"):
        Simulation(None, load_robot(toml))


@pytest.mark.parametrize(("text", "every"), [
    ("every", 1), ("off", 0), ("every-1", 1), ("every-5", 5), ("EVERY-12", 12)])
def test_log_points_flag_values(text: str, every: int) -> None:
    from testbed.cli.commands.run import log_points_every

    assert log_points_every(text) == every


@pytest.mark.parametrize("text", ["every-0", "every-", "every-2.5", "5", "some", "every--3"])
def test_log_points_flag_refuses(capsys, text: str) -> None:
    assert main(["run", "--log-points", text]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--log-points: must be every, every-N (N >= 1) or off" in err[0]


def test_log_points_every_is_validated() -> None:
    from testbed.loop.config import RunOptions
    from testbed.loop.perception import PerceptionSpec

    for bad in (-1, 1.5, True, "5"):
        with pytest.raises(ConfigError, match="log_points_every"):
            RunOptions(scenario_path=Path("x.toml"), out_path=Path("x.mcap"),
                       log_points_every=bad)
    assert {f for f in PerceptionSpec.__dataclass_fields__ if "point" in f} == {"log_points_every"}


@pytest.fixture(scope="module")
def point_logs(tmp_path_factory) -> dict[str, object]:
    out = tmp_path_factory.mktemp("points")
    logs = {}
    for name, flags in (("every", []), ("every-5", ["--log-points", "every-5"]),
                        ("every-5-inline", ["--log-points", "every-5", "--no-worker"]),
                        ("off-inline", ["--log-points", "off", "--no-worker"])):
        path = out / f"{name}.mcap"
        proc = _testbed("run", "--duration", "2", "--controller", "pure-pursuit",
                        "--out", str(path), *flags)
        assert proc.returncode == 0, proc.stderr
        _no_pybullet_chatter(proc)
        assert proc.stdout.startswith("outcome: ") and proc.stdout.rstrip().endswith(str(path))
        logs[name] = read_log(path)
    return logs


@pytest.mark.slow  # four 2 s closed-loop runs (the fixture's)
def test_log_points_thins_the_clouds_in_both_worker_modes(point_logs) -> None:
    n = point_logs["every"].counts["/lidar/points"]
    assert n >= 20  # 2 s of 10 Hz scans
    for name in ("every-5", "every-5-inline"):
        counts = point_logs[name].counts
        assert counts["/lidar/points"] == math.ceil(n / 5), name
        kept = [m.time_s for m in point_logs[name].topic("/lidar/points")]
        assert kept == [m.time_s for m in point_logs["every"].topic("/lidar/points")][::5]
    assert point_logs["off-inline"].counts.get("/lidar/points", 0) == 0


@pytest.mark.slow  # four 2 s closed-loop runs (the fixture's)
def test_log_points_leaves_the_grids_and_everything_else_alone(point_logs) -> None:
    ref = point_logs["every"]
    for name in ("every-5", "every-5-inline", "off-inline"):
        log = point_logs[name]
        assert {k: v for k, v in log.counts.items() if k != "/lidar/points"} == \
            {k: v for k, v in ref.counts.items() if k != "/lidar/points"}, name
        for topic in ("/map/lambda", "/map/elevation"):
            for a, b in zip(ref.topic(topic), log.topic(topic), strict=True):
                assert a.time_s == b.time_s
                assert a.data.SerializeToString() == b.data.SerializeToString(), (name, topic)
