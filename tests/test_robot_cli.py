"""``testbed check-robot`` and ``testbed bench physics`` run and report what they promise."""

from __future__ import annotations

import json

from testbed.cli.main import main


def test_check_robot_prints_calibration(capsys) -> None:
    assert main(["check-robot"]) == 0
    out = capsys.readouterr().out
    for fragment in ("measured k_r", "static load", "sum F", "drop rig", "ratio", "OK"):
        assert fragment in out
    assert out.count("_wheel ") == 4


def test_check_robot_bad_file_is_one_line_error(tmp_path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("mass_kg = 'heavy'\n")
    assert main(["check-robot", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mass_kg" in err[0] and str(bad) in err[0]


def test_bench_physics_json(capsys) -> None:
    assert main(["bench", "physics", "--json", "--skip-energy", "--sim-seconds", "0.2"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    result = json.loads(last)
    assert result["timestep_s"] == 0.0005 and result["sim_s"] == 0.2
    assert result["wall_s_per_sim_s"] > 0 and result["bump_impacts"] == []
