"""What makes ``testbed run`` start fast, in one place. Nothing here changes a number: it only
decides which process does a piece of set-up work, and when.

1. **The worker starts first.** The loop's worker process (:mod:`testbed.loop.worker`) needs
   about half a second to import the simulator stack, and the loop's process as long again for
   its own. :func:`prestart_worker` starts the worker's interpreter before this process
   imports anything heavy, so that the two import at once on the two cores; the worker then
   waits for its log's path on its pipe (:class:`~testbed.loop.worker.LoopWorker` takes it
   with :func:`worker_process`), and its perception is built by the time the controller is.
2. **A cold numba cache is compiled on two cores.** The kernels of every ``*_kernels.py``
   module of the package whose warm-up is known (a ``warm_up()`` in that module, or in the
   module of the same name without ``_kernels``) and that the run may use are compiled from
   their warm-ups. On a fresh clone that is 15-20 s of compiling in the loop's process alone
   (the worker compiles the lidar's meanwhile). :func:`start_compile_helper` starts a helper
   process that imports numba and waits; :func:`compile_kernels` (at the end of the episode's
   set-up) tells it which of the stale modules the run may use, and compiles them from the
   start of the list while the helper compiles them from the end, into numba's shared on-disk
   cache. Those are all but the simulation's (``testbed.sim``) that the set-up has not
   imported: the simulation is built by then and imports the kernels its world needs (a world
   without a terrain ground never imports the terrain contact's, ~4 s of CPU not spent); the
   controllers import theirs later, in their reset. Each module is taken under a file lock,
   so a module is compiled once, by whichever process gets to it first, and the other loads it
   from the cache. They meet in the middle; a module added later (any new ``*_kernels.py``
   with a warm-up) joins the split by itself. A module is *stale* unless a record written
   after its warm-up (:func:`record_warm`, in the testbed cache) still names the same sources
   and numba's index files are still there; on a warm cache nothing is started and nothing
   changes.
3. **The command imports without the garbage collector** (:func:`hold_gc`, :func:`release_gc`)
   **and exits without the interpreter's teardown** (:func:`exit_now`): once the log is
   finished and the summary printed, unloading numba's, CasADi's and PyBullet's state took
   ~0.5 s that nobody waits for (the worker skips it too).

Only the standard library at import: the command line calls this before it imports numpy.
"""

from __future__ import annotations

import contextlib
import fcntl
import gc
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, NoReturn

# as imported (not resolved): numba keys a NUMBA_CACHE_DIR folder by the path a module has
_PACKAGE_DIR = Path(os.path.abspath(__file__)).parent
_F_SETPIPE_SZ = 1031  # fcntl.F_SETPIPE_SZ
_PIPE_BYTES = 1 << 20  # the default /proc/sys/fs/pipe-max-size


def cache_dir() -> Path:
    """The testbed cache (``$TESTBED_CACHE_DIR``, else the XDG cache): the rule of
    :func:`testbed.control.native.cache_dir`, which imports CasADi (a test keeps them equal)."""
    env = os.environ.get("TESTBED_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "testbed"


def _child_env() -> dict[str, str]:
    """The environment of this package's child interpreters: this package first on the path
    (with ``python -P``, they import this very package, never one in the current directory)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(_PACKAGE_DIR.parent), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
    return env


# -- 1. the worker's interpreter, started early ------------------------------------------------
@dataclass
class WorkerProcess:
    """A started worker interpreter (:func:`testbed.loop.worker._worker_entry`) and this
    process's ends of its two pipes (file descriptors): it waits for its log's path."""

    proc: subprocess.Popen
    to_worker: int
    from_worker: int


_prestarted: WorkerProcess | None = None


def spawn_worker() -> WorkerProcess:
    """Start a worker interpreter (raises OSError when it cannot be started).

    A fresh ``python -c`` interpreter: unlike ``multiprocessing``'s spawn it never re-runs the
    caller's ``__main__``, unlike a fork it copies no solver or compiler threads; it imports
    this very package (:func:`_child_env`). Its own session: a Ctrl-C in the terminal reaches
    the loop's process only, even while the worker is still starting (before it can ignore
    signals)."""
    to_worker_r, to_worker_w = os.pipe()
    from_worker_r, from_worker_w = os.pipe()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-P", "-c", "from testbed.loop.worker import _worker_entry; "
             f"_worker_entry({to_worker_r}, {from_worker_w})"],
            pass_fds=(to_worker_r, from_worker_w), stdin=subprocess.DEVNULL, env=_child_env(),
            start_new_session=True,
        )
    except OSError:
        os.close(to_worker_w)
        os.close(from_worker_r)
        raise
    finally:
        # Only the worker may hold these ends: its reads see EOF when this process dies.
        os.close(to_worker_r)
        os.close(from_worker_w)
    for fd in (to_worker_w, from_worker_r):
        with contextlib.suppress(OSError):  # Linux only; elsewhere the default buffer
            fcntl.fcntl(fd, _F_SETPIPE_SZ, _PIPE_BYTES)
    return WorkerProcess(proc, to_worker_w, from_worker_r)


def prestart_worker() -> None:
    """Start the worker for this process's next run now (it imports while this process does).
    A failure is left to :func:`worker_process`, which tries again and reports it."""
    global _prestarted
    if _prestarted is None:
        with contextlib.suppress(OSError):
            _prestarted = spawn_worker()


def worker_process() -> WorkerProcess:
    """The worker started by :func:`prestart_worker` if it is still alive, else a new one."""
    global _prestarted
    started, _prestarted = _prestarted, None
    if started is not None:
        if started.proc.poll() is None:
            return started
        _close_worker(started)
    return spawn_worker()


def discard_unused() -> None:
    """Stop what was started for a run that did not take it (refused input): a prestarted
    worker (it would also exit with this process: its first read sees the pipe closed) and a
    compile helper whose kernels no run waits for."""
    global _prestarted, _helper
    started, _prestarted = _prestarted, None
    if started is not None:
        _close_worker(started)
    helper, _helper = _helper, None
    if helper is not None:
        helper.proc.kill()
        helper.proc.wait()
        _close_input(helper)
        shutil.rmtree(helper.lock_dir, ignore_errors=True)


def _close_worker(started: WorkerProcess) -> None:
    for fd in (started.to_worker, started.from_worker):
        with contextlib.suppress(OSError):
            os.close(fd)
    with contextlib.suppress(subprocess.TimeoutExpired):
        started.proc.wait(timeout=5.0)  # it exits at once on the closed pipe


# -- 2. the kernels, compiled on two cores -----------------------------------------------------
@dataclass(frozen=True)
class KernelModule:
    """A ``*_kernels.py`` module of the package: ``warm_up`` names the module whose
    ``warm_up()`` compiles its kernels with the argument types of the run (None: no known
    warm-up; its kernels are compiled where they are first used)."""

    name: str
    path: Path
    warm_up: str | None


_DEF_WARM_UP = re.compile(r"^def warm_up\(", re.MULTILINE)


def kernel_modules(package_dir: Path = _PACKAGE_DIR, package: str = "testbed"
                   ) -> list[KernelModule]:
    """Every ``*_kernels.py`` module under ``package_dir``, sorted by name: found by their
    file names, without importing them (importing one imports numba)."""
    found = []
    for path in sorted(package_dir.rglob("*_kernels.py")):
        if "__pycache__" in path.parts:
            continue
        parts = path.relative_to(package_dir).with_suffix("").parts
        name = ".".join((package, *parts))
        owner = path.with_name(path.name[:-len("_kernels.py")] + ".py")
        warm_up = None
        if _DEF_WARM_UP.search(path.read_text(encoding="utf-8")):
            warm_up = name
        elif owner.is_file() and _DEF_WARM_UP.search(owner.read_text(encoding="utf-8")):
            warm_up = name[:-len("_kernels")]
        found.append(KernelModule(name, path, warm_up))
    found.sort(key=lambda m: m.name)
    return found


def _record_path(module: KernelModule) -> Path:
    # one folder per numba cache location and source tree: a record says nothing about another
    where = f"{os.environ.get('NUMBA_CACHE_DIR', '')}|{_PACKAGE_DIR}|{sys.version}"
    key = hashlib.sha256(where.encode()).hexdigest()[:16]
    return cache_dir() / "kernels" / key / f"{module.name}.json"


def _sha256(path: str) -> str:
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


def _numba_version() -> str | None:
    from importlib import metadata

    try:
        return metadata.version("numba")
    except metadata.PackageNotFoundError:
        return None


def is_warm(module: KernelModule) -> bool:
    """Whether numba's cache holds what ``module``'s warm-up compiles: its record (written by
    :func:`record_warm`) names this numba, the same contents of every source its kernels and
    warm-up come from, and index files that are still there (numba itself checks each entry's
    source and signature when it loads it)."""
    try:
        record = json.loads(_record_path(module).read_text(encoding="utf-8"))
        return (record["numba"] == _numba_version()
                and all(_sha256(p) == h for p, h in record["sources"].items())
                and all(os.path.exists(p) for p in record["indexes"]))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False


def stale_kernel_modules() -> list[KernelModule]:
    """The kernel modules with a known warm-up whose compiled kernels are not all cached."""
    return [m for m in kernel_modules() if m.warm_up is not None and not is_warm(m)]


def _warm_up(module: KernelModule) -> None:
    import importlib

    assert module.warm_up is not None
    importlib.import_module(module.warm_up).warm_up()


def record_warm(modules: Iterable[KernelModule]) -> None:
    """Write each module's record (see :func:`is_warm`) after its warm-up ran in this process:
    the sources of its dispatchers, of the module and of its warm-up, of the package's modules
    it imports (a warm-up may compile their functions too: verify_kernels the shield's
    kinematic rollout), and numba's index files of every signature compiled. A module whose
    kernels are not all on disk gets none."""
    import importlib
    from types import ModuleType

    from numba.core.dispatcher import Dispatcher

    version = _numba_version()
    for module in modules:
        assert module.warm_up is not None
        mod = importlib.import_module(module.name)
        sources = {str(module.path), str(importlib.import_module(module.warm_up).__file__)}
        indexes = []
        for value in vars(mod).values():
            if isinstance(value, ModuleType):
                path = getattr(value, "__file__", None)
                if path and Path(path).is_relative_to(_PACKAGE_DIR):
                    sources.add(str(path))
                continue
            if not isinstance(value, Dispatcher):
                continue
            sources.add(value.py_func.__code__.co_filename)
            if value.overloads:
                index = getattr(getattr(getattr(value, "_cache", None), "_cache_file", None),
                                "_index_path", None)
                if index is not None:
                    indexes.append(str(index))
        if not all(os.path.exists(p) for p in indexes):
            continue
        record = {"numba": version, "sources": {p: _sha256(p) for p in sorted(sources)},
                  "indexes": sorted(indexes)}
        path = _record_path(module)
        with contextlib.suppress(OSError):  # an unwritable cache: the next run compiles again
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}")
            tmp.write_text(json.dumps(record, indent=1), encoding="utf-8")
            os.replace(tmp, path)


@dataclass
class _Helper:
    proc: subprocess.Popen
    lock_dir: Path
    modules: list[KernelModule]


_helper: _Helper | None = None


def start_compile_helper() -> bool:
    """On a cold cache (some :func:`stale_kernel_modules`), start the helper process that
    compiles those the run uses from the end of the list, once :func:`compile_kernels` has
    named them on its standard input (it does the rest). Returns whether it started one."""
    global _helper
    if _helper is not None:
        return True
    import importlib.util

    if importlib.util.find_spec("numba") is None:  # the numpy references run: nothing to do
        return False
    stale = stale_kernel_modules()
    if not stale:
        return False
    lock_dir = Path(tempfile.mkdtemp(prefix="testbed-kernels-"))
    try:
        proc = subprocess.Popen(
            [sys.executable, "-P", "-c",
             "from testbed.startup import _helper_main; _helper_main()",
             str(lock_dir), *(f"{m.name}={m.warm_up}" for m in reversed(stale))],
            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env=_child_env())
    except OSError:  # this process compiles them alone, as without a helper
        shutil.rmtree(lock_dir, ignore_errors=True)
        return False
    _helper = _Helper(proc, lock_dir, stale)
    return True


def _lock(lock_dir: Path, module: str) -> IO[Any]:
    return open(lock_dir / f"{module}.lock", "a+b")  # closed by its caller's with


def _done(lock_dir: Path, module: str) -> Path:
    return lock_dir / f"{module}.done"


def _close_input(helper: _Helper) -> None:
    with contextlib.suppress(OSError):
        if helper.proc.stdin is not None:
            helper.proc.stdin.close()


def _helper_main() -> None:
    """The helper process: ``argv`` is the lock folder, then ``name=warm_up_module`` in the
    order to compile; the names of the modules the run uses come on standard input (all of it:
    it waits until the run's set-up knows them; nothing when its process ended first). It
    stops at the first module this process's counterpart has taken (it goes through the list
    the other way, so the rest is its own)."""
    # any failure: the loop's process compiles what is left
    with contextlib.suppress(Exception):
        lock_dir = Path(sys.argv[1])
        import numba  # noqa: F401 - while the run sets up: every compile needs it

        used = set(sys.stdin.read().split())
        for item in sys.argv[2:]:
            name, _, warm_up = item.partition("=")
            if name not in used:
                continue
            with _lock(lock_dir, name) as fh:
                try:
                    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    break  # the loop's process is compiling it
                if _done(lock_dir, name).exists():
                    break  # the loop's process compiled it
                _warm_up(KernelModule(name, Path(), warm_up))
                _done(lock_dir, name).touch()
    exit_now(0)  # nothing to tear down: the kernels are on disk


# The packages whose kernels the episode's set-up imports when the run needs them (before
# compile_kernels): the simulation, built for its world. Other code imports its kernels later
# (a controller in its reset), so only these can be told unused by not being imported yet.
_SET_UP_IMPORTS = ("testbed.sim.",)


def compile_kernels(timeout_s: float = 600.0) -> None:
    """This process's share of a cold compile (nothing when no helper was started): of the
    stale modules, those the run may use (all but the simulation's it has not imported: see
    :data:`_SET_UP_IMPORTS`), named to the helper, then compiled from the start of the list,
    each under its lock. A module the helper holds is waited for and then loaded from the
    cache; one it never reached is compiled here. Then the records of the now warm modules are
    written, the helper is waited for (it stops as soon as it meets a module taken here) and
    the lock folder removed. A stale module the run does not use stays stale, for a run that
    does."""
    global _helper
    helper, _helper = _helper, None
    if helper is None:
        return
    used = [m for m in helper.modules
            if m.name in sys.modules or not m.name.startswith(_SET_UP_IMPORTS)]
    try:
        with contextlib.suppress(OSError):  # a helper that died: compiled here, all of them
            assert helper.proc.stdin is not None
            helper.proc.stdin.write(" ".join(m.name for m in used).encode())
        _close_input(helper)
        for module in used:
            with _lock(helper.lock_dir, module.name) as fh:
                deadline = time.monotonic() + timeout_s
                while True:  # polled: a helper that hangs must not hang the run
                    try:
                        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                        break
                    except OSError:
                        if helper.proc.poll() is not None or time.monotonic() > deadline:
                            break  # its lock died with it, or compile it here anyway
                        time.sleep(0.005)
                _warm_up(module)  # loads what the helper compiled, compiles the rest
                _done(helper.lock_dir, module.name).touch()
        record_warm(used)
    finally:
        _close_input(helper)  # (raised before it was named anything: the helper stops)
        with contextlib.suppress(subprocess.TimeoutExpired):
            helper.proc.wait(timeout=30.0)
        if helper.proc.poll() is None:  # pragma: no cover - a wedged helper
            helper.proc.kill()
        shutil.rmtree(helper.lock_dir, ignore_errors=True)


# -- 3. the imports and the exit ---------------------------------------------------------------
def hold_gc() -> None:
    """No cyclic garbage collection while the command imports the simulator stack: the imports
    create ~100k long-lived objects (modules, functions, numba's and SciPy's tables), which the
    collector's passes would scan again and again (~0.1 s of the start; none are garbage). The
    command process only (:func:`testbed.cli.main.main`); :func:`release_gc` ends it."""
    gc.disable()


def release_gc() -> None:
    """After the imports: their objects frozen (never scanned again, never collected) and the
    collector on as usual (a cold cache's compiles make garbage). Nothing when it was on."""
    if not gc.isenabled():
        gc.freeze()
        gc.enable()


def exit_now(code: int) -> NoReturn:
    """End the process with ``code`` now: streams flushed, no interpreter teardown (no atexit
    handlers, no module or extension unloading). For the command line, once its work is done
    and every file it wrote is closed."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)
