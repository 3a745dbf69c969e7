"""``testbed run [SCENARIO] [--risk J] [--out FILE] [--seed N] [--duration S] [--gui] [--json]``.

The main job: a headless closed-loop run (lidar -> Lambda-Field -> NMPC -> PyBullet car) that
writes an MCAP log and prints a summary (``--json``: one JSON object on the last line).

``testbed run FAMILY --sample K [--seed S]`` runs sample K of seed S (default 0) of a scenario
family (the file ``testbed generate FAMILY --seed S`` writes as ``<name>-K.toml``); with
``--sample``, ``--seed`` is the family's seed and the run's generator seed is the sample's
``run.seed``. The sample is written next to the log as ``<log stem>.scenario.toml`` (the log
names it as its scenario file).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

from testbed import startup
from testbed.cli import note
from testbed.cli.commands.worlds import WORLDS_DIR
from testbed.errors import ConfigError

# Nothing heavy at import: `testbed run --help` and a refused flag answer at once (the simulator
# stack is imported by the handler once the flags are checked).
DEFAULT_SCENARIO = WORLDS_DIR / "speed_bump.toml"
DEFAULT_LOG_DIR = Path("logs")
#: testbed.compiled.NATIVE_MODES (that module imports numpy; a test keeps the two equal)
NATIVE_MODES = ("off", "cached", "build")


def _number(flag: str, text: str | None, *, minimum: float, integer: bool = False):
    if text is None:
        return None
    try:
        value = int(text) if integer else float(text)
    except ValueError:
        kind = "an integer" if integer else "a number"
        raise ConfigError("command line", flag, f"must be {kind}", text) from None
    if not math.isfinite(value):
        raise ConfigError("command line", flag, "must be finite", text)
    if value < minimum:
        raise ConfigError("command line", flag, f"must be >= {minimum:g}", text)
    return value


def controller_options(items: list[str]) -> dict:
    """``KEY=VALUE`` flags as a mapping; VALUE is read as a TOML value (``1.5``, ``true``,
    ``"text"``, ``[1, 2]``), else kept as a string."""
    import tomllib

    out: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError("command line", "--controller-option", "must be KEY=VALUE", item)
        try:
            out[key] = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = text
    return out


def log_points_every(text: str) -> int:
    """``--log-points``: ``every`` (each scan, 1), ``every-N`` (each N-th scan, N >= 1) or
    ``off`` (0) as :attr:`~testbed.loop.config.RunOptions.log_points_every`."""
    value = text.strip().lower()
    if value == "off":
        return 0
    if value == "every":
        return 1
    head, sep, n = value.partition("-")
    if head == "every" and sep and n.isdigit() and int(n) >= 1:
        return int(n)
    raise ConfigError("command line", "--log-points", "must be every, every-N (N >= 1) or off",
                      text)


def default_log_path(scenario: Path, risk_j: float | None) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    risk = "default" if risk_j is None else f"{risk_j:g}"
    return DEFAULT_LOG_DIR / f"{scenario.stem}-{risk}J-{stamp}.mcap"


def _summary_lines(result) -> list[str]:
    ctl, info, shield = result.controller, result.controller_info, result.shield
    step = result.controller_step_ms
    lines = [
        f"outcome: {result.outcome}" + (f" ({result.stop_reason})" if result.stop_reason else "")
        + (f" ({result.collision})" if result.collision else "")
        + (f" ({result.error})" if result.error else ""),
        f"scenario: {result.scenario}  threshold {result.risk_threshold_j:g} J  seed {result.seed}",
        f"time: {result.sim_time_s:.2f} s simulated in {result.wall_time_s:.2f} s wall "
        f"({result.sim_time_s / max(result.wall_time_s, 1e-9):.1f}x real time; the loop after "
        f"{result.setup_s:.1f} s of setup: "
        f"{result.sim_time_s / max(result.wall_time_s - result.setup_s, 1e-9):.1f}x)",
        f"controller: {ctl.get('name', '?')} ({ctl.get('target', '?')}, version "
        f"{ctl.get('version', '?')})" + (f"; functions: {info['functions']}"
                                         if info.get("functions") else ""),
        f"shield: {'on' if shield.get('enabled', True) else 'OFF (bare run)'}; "
        f"{shield.get('fallbacks', 0)} fallbacks, {shield.get('rejected', 0)} commands "
        f"rejected, {shield.get('faults', 0)} controller faults, "
        f"{shield.get('over_threshold', 0)} executed plans over the threshold",
        f"max predicted risk of an executed plan: {result.max_predicted_risk_j:.3f} J",
        *([f"controller step: p50 {step['p50']:.1f} ms, p99 {step['p99']:.1f} ms, max "
           f"{step['max']:.1f} ms ({step['n']} steps); shield p50 "
           f"{result.shield_ms.get('p50', 0.0):.2f} ms"] if step else []),
        f"max measured wheel energy: {result.max_wheel_energy_j:.3f} J",
    ]
    for name, speed in sorted(result.obstacle_speeds_mps.items()):
        lines.append(f"speed over {name}: {speed:.3f} m/s (max while a wheel touches it)")
    if result.fallbacks:
        lines.append("fallbacks: " + ", ".join(f"{k} x{v}" for k, v in result.fallbacks.items()))
    lines.append(f"impacts: {len(result.impacts)}")
    for i in result.impacts:
        lines.append(
            f"  t={i['time_s']:6.2f}s {i['wheel']:<12} {i['obstacle']:<14} v={i['speed_mps']:.3f} "
            f"H={i['height_m']:.3f} predicted {i['predicted_j']:.3f} J measured "
            f"{i['measured_j']:.3f} J"
        )
    lines.append(f"log: {result.log_path}")
    return lines


def _live_address(text: str) -> str:
    """``[HOST:]PORT`` checked before the run: a port, free on that host (the server starts in
    the worker process, where a busy port could only end the run)."""
    import socket

    host, _, port_text = text.rpartition(":")
    host = host or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError("command line", "--live", "must be [HOST:]PORT", text) from None
    if not 1 <= port <= 65535:
        raise ConfigError("command line", "--live", "port must be in 1..65535", text)
    try:
        import foxglove  # noqa: F401  (the optional extra)
    except ImportError:
        raise ConfigError("command line", "--live", "needs the extra: pip install -e "
                          "'.[live]' (foxglove-sdk)", text) from None
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, port))
        except OSError as exc:
            raise ConfigError("command line", "--live", f"cannot serve on {host}:{port}: "
                              f"{exc.strerror}", text) from None
    return f"{host}:{port}"


def _handle(args: argparse.Namespace) -> int:
    try:
        return _handle_run(args)
    finally:
        startup.discard_unused()  # started early, but no run took it (refused input)


def _handle_run(args: argparse.Namespace) -> int:
    scenario = Path(args.scenario) if args.scenario else DEFAULT_SCENARIO
    risk = _number("--risk", args.risk, minimum=0.0)
    seed = _number("--seed", args.seed, minimum=0, integer=True)
    sample_index = _number("--sample", args.sample, minimum=0, integer=True)
    sample = None  # (scenario, TOML text) of the family's sample
    if sample_index is not None:
        from testbed.world.families import load_family

        family = load_family(scenario)  # a plain scenario: refused (one line)
        family_seed = seed or 0
        sample = (family.sample(sample_index, family_seed),
                  family.sample_toml(sample_index, family_seed))
        seed = None  # the run's seed: the sample's run.seed
    duration = _number("--duration", args.duration, minimum=1e-9)
    budget = _number("--nmpc-budget-ms", args.nmpc_budget_ms, minimum=1e-9)
    latency = _number("--map-latency", args.map_latency, minimum=0, integer=True)
    points_every = log_points_every(args.log_points)
    live = _live_address(args.live) if args.live is not None else None
    options = controller_options(args.controller_option)
    if args.native is not None:
        options["native"] = args.native
    # The flags are good: the worker's interpreter and, on a cold numba cache, a second
    # compiler start now, beside this process's imports (testbed.startup).
    if not args.no_worker:
        startup.prestart_worker()
    startup.start_compile_helper()
    from testbed.controllers import resolve

    resolve(args.controller)  # an unknown or broken controller: refused before anything runs
    if args.out:
        out = Path(args.out)
    else:
        # the file name carries the threshold the run will use: the scenario's when not given
        from testbed.world import load_scenario

        if sample is not None:
            named = risk if risk is not None else sample[0].run.risk_threshold_j
            out = default_log_path(Path(f"{sample[0].name}.toml"), named)
        else:
            named = risk if risk is not None else load_scenario(scenario).run.risk_threshold_j
            out = default_log_path(scenario, named)
        out.parent.mkdir(parents=True, exist_ok=True)
    if sample is not None:
        scenario = out.parent / f"{out.stem}.scenario.toml"
        try:
            scenario.parent.mkdir(parents=True, exist_ok=True)
            scenario.write_text(sample[1], encoding="utf-8")
        except OSError as exc:
            raise ConfigError(str(scenario), "", f"cannot write: {exc.strerror}") from None
        note(f"sample {sample_index} of {args.scenario or DEFAULT_SCENARIO} (seed {family_seed}): "
             f"{scenario}")
    # Imported after the flags are checked: the simulator stack takes a second to import.
    from testbed.loop.config import RunOptions
    from testbed.loop.runner import ClosedLoop

    startup.release_gc()  # the stack is imported (see startup.hold_gc)
    run_options = RunOptions(
        scenario_path=scenario,
        out_path=out,
        risk_threshold_j=risk,
        seed=seed,
        duration_s=duration,
        lidar_backend=args.lidar_backend,
        controller=args.controller,
        controller_options=options,
        shield=not args.no_shield,
        gui=args.gui,
        worker="inline" if args.no_worker else "process",
        log_points_every=points_every,
        live=live,
        **({} if budget is None else {"nmpc_time_budget_ms": budget}),
        **({} if latency is None else {"map_latency_scans": latency}),
    )
    if live is not None:
        note(f"live: ws://{live} (Foxglove: Open connection -> Foxglove WebSocket)")
    if args.json:
        loop = ClosedLoop(run_options, on_note=note)
        result = loop.run()
    else:
        result = _run_with_progress(ClosedLoop, run_options, note)
    if args.json:
        print(json.dumps(result.to_json()))
    else:
        print("\n".join(_summary_lines(result)))
    if result.outcome == "interrupted":
        return 130
    return 0 if result.outcome in ("goal", "stopped", "timeout", "collision") else 1


def _run_with_progress(loop_cls, options, note):
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:.1f}/{task.total:.0f} s sim"),
        TimeElapsedColumn(),
        TextColumn("{task.fields[status]}"),
        console=Console(stderr=True),  # on stderr, with the notes: stdout is the summary's
        transient=True,
        redirect_stdout=False,
        # rich redraws from a thread of the loop's process: 2 Hz is enough to watch, and at
        # its default 10 Hz the redraws took 5-10 % of the loop
        refresh_per_second=2,
    ) as bar:
        task = bar.add_task("run", total=1.0, status="")

        def progress(sim_t: float, total: float, status: str) -> None:
            bar.update(task, completed=sim_t, total=total, status=status)

        loop = loop_cls(options, progress=progress, on_note=note)
        bar.update(task, total=loop.duration_s, description=loop.scenario.name)
        return loop.run()


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "run",
        help="run a closed-loop scenario headless and write an MCAP log",
        description=__doc__,
    )
    p.add_argument("scenario", nargs="?", help="scenario TOML (default worlds/speed_bump.toml)")
    p.add_argument("--risk", metavar="J", help="risk threshold in Joule (default: scenario's)")
    p.add_argument(
        "--out", metavar="FILE", help="MCAP log (default logs/<scenario>-<risk>J-<time>.mcap)"
    )
    p.add_argument("--seed", metavar="N", help="seed of the run's random generator (with "
                   "--sample: the family's seed, default 0)")
    p.add_argument("--sample", metavar="K", help="SCENARIO is a family: run its sample K (as "
                   "`testbed generate` writes it)")
    p.add_argument("--duration", metavar="S", help="simulated-time limit in seconds")
    p.add_argument("--lidar-backend", choices=("embree", "pybullet"), default="embree")
    p.add_argument(
        "--controller", metavar="NAME", default="nmpc",
        help="the controller: a shipped one (nmpc, pure-pursuit, speed-cap; `testbed "
        "controllers` lists them), an installed entry point, or package.module:ClassName "
        "importable from the current directory (default nmpc)",
    )
    p.add_argument(
        "--controller-option", metavar="KEY=VALUE", action="append", default=[],
        help="an option of the controller (repeatable; VALUE parsed as TOML, else a string)",
    )
    p.add_argument(
        "--no-shield", action="store_true",
        help="run the controller bare: its commands are verified and logged but never "
        "replaced (to measure what the shield prevents)",
    )
    p.add_argument(
        "--nmpc-budget-ms", metavar="MS",
        help="wall-clock budget of one NMPC step; later plans fall back (default 5000: runs "
        "reproducible on any machine; 80 emulates the real-time deadline of the 100 ms period)",
    )
    p.add_argument(
        "--map-latency", metavar="SCANS",
        help="the planner plans on the map of the scan taken this many lidar periods earlier "
        "(default 1: the mapper runs beside the planner, in the worker process; 0: the map of "
        "the scan taken at the same instant, the mapper and the planner take turns)",
    )
    p.add_argument(
        "--no-worker", action="store_true",
        help="record and map in the loop's process instead of a worker process (same log)",
    )
    p.add_argument(
        "--native", choices=NATIVE_MODES, default=None,
        help="nmpc option: the NLP's functions as native code (same plans, faster solves): "
        "'cached' (default) if `testbed compile` built them before, 'build' compiles them "
        "first when missing (C compiler, about 10 s, once), 'off' never",
    )
    p.add_argument(
        "--log-points", metavar="every-N|off", default="every",
        help="log the lidar's point cloud (/lidar/points, most of a log's size: ~1.3 MB per "
        "simulated second) with every scan (default), every N-th scan (every-N), or never (off); "
        "the map grids are logged either way",
    )
    p.add_argument("--gui", action="store_true", help="open the PyBullet GUI (needs a display)")
    p.add_argument(
        "--live", nargs="?", const="127.0.0.1:8765", metavar="[HOST:]PORT",
        help="also stream the run to the Foxglove app (WebSocket, default 127.0.0.1:8765; "
        "needs the extra: pip install -e '.[live]')")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(handler=_handle, tuned_allocator=True, exit_when_done=True)
