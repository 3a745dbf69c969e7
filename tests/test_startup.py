"""testbed.startup: what it starts and decides, as facts (its speed is `testbed bench loop
--end-to-end`'s): which kernel modules it finds, when numba's cache counts as warm, that a
cold cache is compiled by two processes into one cache, that a prestarted worker is the one
the run takes (or exits unused), and that the command's exit keeps what it printed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from testbed import startup

ROOT = Path(__file__).resolve().parents[1]


def _python(code: str, *args: str, env: dict[str, str] | None = None, timeout: float = 300.0
            ) -> subprocess.CompletedProcess:
    full_env = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    return subprocess.run([sys.executable, "-P", "-c", code, *args], capture_output=True,
                          text=True, env=full_env, timeout=timeout, check=False)


def test_the_shipped_kernel_modules_are_found_with_their_warm_ups() -> None:
    found = {m.name: m.warm_up for m in startup.kernel_modules()}
    assert found["testbed.control.corridor_kernels"] == "testbed.control.corridor_kernels"
    assert found["testbed.control.map_view_kernels"] == "testbed.control.map_view"
    assert found["testbed.control.verify_kernels"] == "testbed.control.verify_kernels"
    assert found["testbed.risk.path_kernels"] == "testbed.risk.path_kernels"
    # the lidar's are compiled by the worker's perception warm-up, where they are used
    assert found["testbed.sensors.lidar_kernels"] is None


def test_a_new_kernel_module_is_found_by_its_name(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "own_kernels.py").write_text("def warm_up():\n    pass\n")
    (pkg / "sub" / "owned_kernels.py").write_text("x = 1\n")
    (pkg / "sub" / "owned.py").write_text("def warm_up() -> None:\n    pass\n")
    (pkg / "none_kernels.py").write_text("def warm_up_later():\n    pass\n")
    (pkg / "__pycache__").mkdir()
    (pkg / "__pycache__" / "stale_kernels.py").write_text("def warm_up():\n    pass\n")
    found = {m.name: m.warm_up for m in startup.kernel_modules(pkg, "pkg")}
    assert found == {"pkg.none_kernels": None, "pkg.own_kernels": "pkg.own_kernels",
                     "pkg.sub.owned_kernels": "pkg.sub.owned"}


def test_the_cache_folder_is_natives(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from testbed.control import native

    for env in ({"TESTBED_CACHE_DIR": str(tmp_path / "t")}, {"XDG_CACHE_HOME": str(tmp_path)},
                {}):
        for name in ("TESTBED_CACHE_DIR", "XDG_CACHE_HOME"):
            monkeypatch.delenv(name, raising=False)
        for name, value in env.items():
            monkeypatch.setenv(name, value)
        assert startup.cache_dir() == native.cache_dir()


_RECORD = textwrap.dedent("""
    import json, os, sys
    from pathlib import Path
    from testbed import startup
    pkg = Path(sys.argv[1]) / "tinypkg"
    sys.path.insert(0, str(pkg.parent))
    (module,) = startup.kernel_modules(pkg, "tinypkg")
    facts = {"before": startup.is_warm(module)}
    startup._warm_up(module)
    startup.record_warm([module])
    facts["recorded"] = startup.is_warm(module)
    source = module.path.read_text()
    module.path.write_text(source + "# changed\\n")
    facts["source_changed"] = startup.is_warm(module)
    module.path.write_text(source)
    facts["source_back"] = startup.is_warm(module)
    record = json.loads(startup._record_path(module).read_text())
    facts["indexes"] = len(record["indexes"])
    for index in record["indexes"]:
        os.remove(index)
    facts["index_gone"] = startup.is_warm(module)
    print(json.dumps(facts))
""")


def test_a_module_is_warm_while_its_record_matches_sources_and_cache(tmp_path: Path) -> None:
    pkg = tmp_path / "tinypkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "tiny_kernels.py").write_text(textwrap.dedent("""
        import numba

        @numba.njit(cache=True)
        def twice(x):
            return 2.0 * x

        def warm_up():
            twice(1.0)
    """))
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "numba"), "TESTBED_CACHE_DIR": str(tmp_path / "c")}
    proc = _python(_RECORD, str(tmp_path), env=env)
    assert proc.returncode == 0, proc.stderr
    facts = json.loads(proc.stdout.strip().splitlines()[-1])
    assert facts == {"before": False, "recorded": True, "source_changed": False,
                     "source_back": True, "indexes": 1, "index_gone": False}


_COLD = textwrap.dedent("""
    import importlib, json, sys, time
    from numba.core import event
    from testbed import startup
    # the simulation's kernels are imported by the set-up when its world needs them: this one
    # is not (a world without a terrain ground), so it is neither compiled nor recorded; the
    # others are compiled whether imported yet or not (a controller imports its in its reset)
    unused = "testbed.sim.terrain_contact_kernels"
    importlib.import_module("testbed.control.map_view")
    assert unused not in sys.modules
    compiled = []
    class Listener(event.Listener):
        def on_start(self, ev):
            pass
        def on_end(self, ev):
            compiled.append(ev.data["dispatcher"].py_func.__module__)
    event.register("numba:compile", Listener())
    stale = [m.name for m in startup.stale_kernel_modules()]
    started = startup.start_compile_helper()
    helper = startup._helper.proc
    startup.compile_kernels()
    after = [m.name for m in startup.stale_kernel_modules()]
    n_compiled = len(compiled)
    for m in startup.kernel_modules():  # the warm-ups again: nothing left to compile
        if m.warm_up is not None and m.name != unused:
            startup._warm_up(m)
    print(json.dumps({"stale": stale, "started": started, "after": after,
                      "here": sorted(set(c for c in compiled if c.startswith("testbed"))),
                      "again": len(compiled) - n_compiled, "helper_exit": helper.poll(),
                      "unused_imported": unused in sys.modules}))
""")


@pytest.mark.slow
def test_a_cold_cache_is_compiled_once_by_two_processes(tmp_path: Path) -> None:
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "numba"), "TESTBED_CACHE_DIR": str(tmp_path)}
    proc = _python(_COLD, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    facts = json.loads(proc.stdout.strip().splitlines()[-1])
    expected = sorted(m.name for m in startup.kernel_modules() if m.warm_up is not None)
    assert sorted(facts["stale"]) == expected and facts["started"]
    # the modules the run may use are warm, each compiled once; the unused one, untouched
    assert facts["after"] == ["testbed.sim.terrain_contact_kernels"] and facts["again"] == 0
    assert facts["helper_exit"] == 0 and not facts["unused_imported"]
    assert "testbed.sim" not in {c.rsplit(".", 2)[0] for c in facts["here"]}
    # the helper took the last used module (risk.path_kernels) from the start: this process
    # loaded it
    assert "testbed.risk.path_kernels" not in facts["here"]
    assert "testbed.control.corridor_kernels" in facts["here"]


def test_a_prestarted_worker_is_the_one_the_run_takes(tmp_path: Path) -> None:
    from testbed.logs.reader import read_log
    from testbed.loop.worker import LoopWorker

    startup.prestart_worker()
    assert startup._prestarted is not None
    pid = startup._prestarted.proc.pid
    worker = LoopWorker(tmp_path / "w.mcap")
    try:
        assert worker._proc.pid == pid and startup._prestarted is None
        worker.event(0.0, "test", "x")
    finally:
        worker.close()
    assert [m.data["kind"] for m in read_log(tmp_path / "w.mcap").topic("/run/events")] == [
        "test"]


def test_an_unused_prestarted_worker_exits() -> None:
    startup.prestart_worker()
    started = startup._prestarted
    assert started is not None
    startup.discard_unused()
    assert started.proc.wait(timeout=30) == 0 and startup._prestarted is None


def test_the_quick_exit_keeps_what_was_printed() -> None:
    proc = _python("import sys\nfrom testbed.startup import exit_now\n"
                   "sys.stdout.write('out'); sys.stderr.write('err'); exit_now(3)")
    assert (proc.returncode, proc.stdout, proc.stderr) == (3, "out", "err")


def test_the_imports_run_without_the_collector_then_it_is_back() -> None:
    proc = _python("import gc\nfrom testbed import startup\nstartup.hold_gc()\n"
                   "off = not gc.isenabled()\nimport numpy\nstartup.release_gc()\n"
                   "print(off, gc.isenabled(), gc.get_freeze_count() > 0)")
    assert proc.stdout.split() == ["True", "True", "True"], proc.stderr
