"""``--controller NAME``: shipped names, module:Class, entry points; every bad choice is one
error line and exit 2 before anything runs."""

from __future__ import annotations

import importlib.metadata
import sys
import textwrap
from pathlib import Path

import pytest

from testbed.cli.main import main
from testbed.controllers import SHIPPED, available, build, resolve
from testbed.errors import ConfigError
from testbed.logs.reader import read_log

WORLD = Path(__file__).resolve().parents[1] / "worlds" / "speed_bump.toml"

MODULE = textwrap.dedent('''
    from testbed.control.api import Command

    class Fine:
        version = "2.5"
        def __init__(self, speed_mps=0.5):
            self.speed_mps = speed_mps
        def reset(self, context):
            pass
        def step(self, observation):
            return Command(self.speed_mps, 0.0)

    class NoStep:
        def reset(self, context):
            pass

    class BadReset(Fine):
        def reset(self, context):
            raise RuntimeError("no licence for the solver")

    NOT_A_CLASS = 3
''')


@pytest.fixture
def user_dir(tmp_path, monkeypatch):
    (tmp_path / "user_ctl.py").write_text(MODULE)
    (tmp_path / "broken_ctl.py").write_text("import not_a_module_anywhere\n")
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    for name in ("user_ctl", "broken_ctl"):
        sys.modules.pop(name, None)


def _fails(argv: list[str], capsys) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("testbed: error: ") and "\n" not in err and "Traceback" not in err
    return err


def test_every_shipped_controller_builds_and_is_listed() -> None:
    names = [n for n, _, _ in available()]
    assert names[: len(SHIPPED)] == list(SHIPPED)
    for name in SHIPPED:
        controller, spec = build(name)
        assert spec.name == name and spec.source == "shipped" and spec.version
        assert hasattr(controller, "step") and hasattr(controller, "reset")


def test_the_controllers_command_lists_them(capsys) -> None:
    assert main(["controllers"]) == 0
    out = capsys.readouterr().out
    for name in SHIPPED:
        assert name in out
    assert "(default)" in out.splitlines()[0]


def test_module_class_from_the_current_directory(user_dir) -> None:
    controller, spec = build("user_ctl:Fine", {"speed_mps": 0.25})
    assert controller.speed_mps == 0.25
    assert spec.target == "user_ctl:Fine" and spec.version == "2.5"
    assert spec.options == {"speed_mps": 0.25}


@pytest.mark.parametrize("name, words", [
    ("nonsense", "unknown controller"),
    ("user_ctl:Missing", "has no Missing"),
    ("user_ctl:NoStep", "not a Controller (no step"),
    ("user_ctl:NOT_A_CLASS", "is not a class"),
    ("broken_ctl:Thing", "cannot import broken_ctl"),
    ("no_such_module:Thing", "cannot import no_such_module"),
])
def test_a_bad_controller_is_one_line_and_exit_2(user_dir, capsys, name, words) -> None:
    out = user_dir / "never.mcap"
    err = _fails(["run", str(WORLD), "--controller", name, "--out", str(out)], capsys)
    assert words in err and "--controller" in err
    assert not out.exists()  # refused before anything ran


def test_bad_options_are_refused_naming_the_key(user_dir, capsys) -> None:
    err = _fails(["run", str(WORLD), "--controller", "pure-pursuit", "--controller-option",
                  "speed_mps=-1", "--out", str(user_dir / "x.mcap")], capsys)
    assert "speed_mps" in err and "-1" in err
    err = _fails(["run", str(WORLD), "--controller", "nmpc", "--controller-option",
                  "colour=red", "--out", str(user_dir / "x.mcap")], capsys)
    assert "colour" in err and "unknown key" in err
    err = _fails(["run", str(WORLD), "--controller", "user_ctl:Fine", "--controller-option",
                  "wheels=3", "--out", str(user_dir / "x.mcap")], capsys)
    assert "refused its options" in err and "wheels" in err
    err = _fails(["run", str(WORLD), "--controller-option", "novalue",
                  "--out", str(user_dir / "x.mcap")], capsys)
    assert "KEY=VALUE" in err


def test_a_reset_that_raises_is_one_line_and_the_log_is_finished(user_dir, capsys) -> None:
    out = user_dir / "reset.mcap"
    err = _fails(["run", str(WORLD), "--controller", "user_ctl:BadReset", "--out", str(out),
                  "--duration", "1"], capsys)
    assert "reset failed" in err and "no licence for the solver" in err
    log = read_log(out)
    assert log.metadata_json("result")["outcome"] == "error"
    assert log.metadata_json("run")["controller"]["target"] == "user_ctl:BadReset"


def test_an_installed_entry_point_is_found(monkeypatch, user_dir) -> None:
    ep = importlib.metadata.EntryPoint("my-planner", "user_ctl:Fine", "testbed.controllers")

    def entry_points(group=None):
        return [ep] if group == "testbed.controllers" else []

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)
    cls, target, source = resolve("my-planner")
    assert cls.__name__ == "Fine" and target == "user_ctl:Fine" and source.startswith("entry point")
    assert ("my-planner", source, "user_ctl:Fine") in available()
    with pytest.raises(ConfigError, match="unknown controller"):
        resolve("their-planner")
