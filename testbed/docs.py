"""The README's results and performance tables, generated from the commands' JSON outputs.

``testbed report measure`` runs what the tables show and writes the JSON into
``docs/results/`` with the machine and the date: the paper's runs (``paper.json``), the shipped
controllers on the paper's scene (``controllers.json``), the scenes beyond the paper's road
(``routes.json``, and the figure of a searched route, ``docs/figures/routes-*.png``, drawn from
its run's log by ``testbed plot``) and a series of every benchmark
(``bench.json``: each benchmark run ``--runs`` times as its own ``testbed bench NAME --json``
process). ``testbed report render`` rewrites the README's generated blocks from those files;
``testbed report check`` exits 1 when the README differs from what ``render`` would write
(the tests run it). A generated block is the text between the lines
``<!-- generated: NAME -->`` and ``<!-- end: NAME -->``.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import re
import statistics
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from testbed.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
README = ROOT / "README.md"
WORLDS = ROOT / "worlds"

#: (label, scenario file, threshold J) of the paper's runs
PAPER_RUNS = (("0 J", "speed_bump", 0.0), ("3 J", "speed_bump", 3.0),
              ("40 J", "speed_bump", 40.0), ("lane closed, 0 J", "speed_bump_lane_closed", 0.0))
#: (label, controller, options, shield) on the paper's scene at 3 J
CONTROLLER_RUNS = (
    ("nmpc", "nmpc", {}, True),
    ("pure-pursuit at 1.5 m/s", "pure-pursuit", {"speed_mps": 1.5}, True),
    ("pure-pursuit at 1.5 m/s", "pure-pursuit", {"speed_mps": 1.5}, False),
    ("speed-cap", "speed-cap", {}, True),
    ("speed-cap", "speed-cap", {}, False),
)
CONTROLLER_RUNS_OPTIONS = {label: options for label, _, options, _ in CONTROLLER_RUNS}
#: (scene, scenario file relative to the repository, threshold J) beyond the paper's road; the
#: first is the README's figure of a searched route
ROUTE_RUNS = (
    ("corner, bump after it", "worlds/corner_bump.toml", 0.0),
    ("corner, bump after it", "worlds/corner_bump.toml", 3.0),
    ("S-curve, bump in lane 0", "worlds/s_curve.toml", 0.0),
    ("open area, bend, bump after it", "worlds/open_area.toml", 0.0),
    ("open area, bend, bump after it", "worlds/open_area.toml", 3.0),
    ("open area, bend, bump after it", "worlds/open_area.toml", 40.0),
    ("diagonal route (30 deg)", "suites/worlds/diagonal_bump.toml", 0.0),
    ("cone in the lane", "tests/worlds/routes/lane_cone.toml", 3.0),
    ("cone behind a building's corner", "tests/worlds/routes/late_cone.toml", 0.0),
    ("bumps in lane 0 then lane 1", "tests/worlds/routes/two_bumps.toml", 0.0),
    ("chamfered curb, 1 cm per cell", "tests/worlds/routes/chamfered_curb_long.toml", 0.0),
    ("chamfered curb, 2 cm per cell", "tests/worlds/routes/chamfered_curb.toml", 0.0),
    ("bump across both lanes", "tests/worlds/routes/both_lanes_bump.toml", 0.0),
    ("bump across both lanes", "tests/worlds/routes/both_lanes_bump.toml", 3.0),
)
ROUTE_FIGURE = ROOT / "docs" / "figures" / "routes-corner_bump-0J-path_lambda.png"
BENCHMARKS = ("physics", "lidar", "mapping", "nmpc", "route", "loop", "evaluate")
#: the suites whose results the README shows (``testbed evaluate``)
SUITES = ("paper", "generalization", "terrain")
_BLOCK = re.compile(
    r"(<!-- generated: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- end: (?P=name) -->)", re.DOTALL)


def machine() -> dict[str, Any]:
    """What the figures were measured on."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "system": f"{platform.system()} {platform.release()}"}


def _stamp() -> dict[str, Any]:
    now = datetime.datetime.now(datetime.UTC)
    return {"measured_at": now.strftime("%Y-%m-%d %H:%M UTC"), "machine": machine()}


# -- measuring ------------------------------------------------------------------------------
def _closed_loop(scenario: str | Path, risk: float, controller: str = "nmpc",
                 options: dict[str, Any] | None = None, shield: bool = True,
                 figure: Path | None = None) -> dict[str, Any]:
    """One run's result (``scenario``: a shipped world's name or a scenario path); with
    ``figure``, its path-over-Lambda-Field figure is written there."""
    import shutil
    import tempfile

    from testbed.loop.config import RunOptions
    from testbed.loop.runner import ClosedLoop

    path = scenario if isinstance(scenario, Path) else WORLDS / f"{scenario}.toml"
    with tempfile.TemporaryDirectory() as tmp:
        result = ClosedLoop(RunOptions(
            scenario_path=path, out_path=Path(tmp) / "run.mcap",
            risk_threshold_j=risk, controller=controller, controller_options=options or {},
            shield=shield, log_points_every=0)).run()
        if figure is not None:
            from testbed.logs.plot import plot_log

            drawn = [p for p in plot_log(Path(tmp) / "run.mcap", tmp)
                     if p.name.endswith("path_lambda.png")]
            figure.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(drawn[0], figure)
    return result.to_json()


def measure(runs: int = 5,
            parts: tuple[str, ...] = ("paper", "controllers", "routes", "evaluate", "bench"),
            note: Callable[[str], None] = print, suites: tuple[str, ...] = SUITES) -> None:
    """Run what the tables show and write ``docs/results/*.json`` (of the evaluation part, the
    ``suites`` named)."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    if "paper" in parts:
        out = {**_stamp(), "runs": []}
        for label, scenario, risk in PAPER_RUNS:
            note(f"paper run {label}")
            out["runs"].append({"label": label, **_closed_loop(scenario, risk)})
        _write("paper.json", out)
    if "controllers" in parts:
        out = {**_stamp(), "threshold_j": 3.0, "runs": []}
        for label, name, options, shield in CONTROLLER_RUNS:
            note(f"controller {label} ({'shield' if shield else 'bare'})")
            out["runs"].append({"label": label, "shielded": shield,
                                **_closed_loop("speed_bump", 3.0, name, options, shield)})
        _write("controllers.json", out)
    if "routes" in parts:
        out = {**_stamp(), "runs": []}
        for k, (label, scenario, risk) in enumerate(ROUTE_RUNS):
            note(f"route scene {label} at {risk:g} J")
            result = _closed_loop(ROOT / scenario, risk, figure=ROUTE_FIGURE if k == 0 else None)
            out["runs"].append({"label": label, "file": scenario, **result})
        _write("routes.json", out)
    if "evaluate" in parts:
        import tempfile

        for suite in suites:
            note(f"testbed evaluate suites/{suite}.toml")
            with tempfile.TemporaryDirectory() as tmp:
                # exit 1 is a suite whose criteria failed: its summary is still the result
                proc = subprocess.run(
                    [sys.executable, "-m", "testbed.cli.main", "evaluate",
                     str(ROOT / "suites" / f"{suite}.toml"), "--jobs", "2", "--out", tmp],
                    capture_output=True, text=True, check=False, cwd=ROOT)
                if not (Path(tmp) / "summary.json").exists():
                    raise RuntimeError(f"testbed evaluate suites/{suite}.toml wrote no summary "
                                       f"(exit {proc.returncode}): {proc.stderr[-2000:]}")
                summary = json.loads((Path(tmp) / "summary.json").read_text())
            summary.pop("runs", None)  # per-run rows: in the evaluation's own runs.csv
            _write(f"evaluate-{suite}.json", {**_stamp(), "summary": summary})
    if "bench" in parts:
        out = {**_stamp(), "runs_each": runs, "bench": {}}
        for name in BENCHMARKS:
            extra = ["--controllers", "all"] if name == "loop" else []
            series = []
            for k in range(runs):
                note(f"bench {name} {k + 1}/{runs}")
                proc = subprocess.run(
                    [sys.executable, "-m", "testbed.cli.main", "bench", name, "--json", *extra],
                    capture_output=True, text=True, check=True, cwd=ROOT)
                series.append(json.loads(proc.stdout.strip().splitlines()[-1]))
            out["bench"][name] = series
        out["bench"]["end_to_end"] = end_to_end_series(runs, note)
        _write("bench.json", out)


def end_to_end_series(runs: int, note: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """``bench loop --end-to-end`` ``runs`` times: ``testbed run`` timed from the shell, warm
    and with cold caches."""
    series = []
    for k in range(runs):
        note(f"testbed run end to end, warm and with cold caches {k + 1}/{runs}")
        proc = subprocess.run(
            [sys.executable, "-m", "testbed.cli.main", "bench", "loop", "--json",
             "--backends", "embree", "--end-to-end"],
            capture_output=True, text=True, check=True, cwd=ROOT)
        series.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    return series


def _write(name: str, data: dict[str, Any]) -> None:
    (RESULTS / name).write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")


def _load(name: str) -> dict[str, Any] | None:
    path = RESULTS / name
    return json.loads(path.read_text()) if path.exists() else None


# -- rendering ------------------------------------------------------------------------------
def _bump(result: dict[str, Any]) -> str:
    hits = [i for i in result["impacts"] if i["obstacle"] == "speed_bump"]
    if not hits:
        return "never touched"
    lo, hi = (f"{f(h['speed_mps'] for h in hits):.2f}" for f in (min, max))
    return f"tyres meet it at {lo}-{hi} m/s" if lo != hi else f"tyres meet it at {lo} m/s"


def _measured(result: dict[str, Any]) -> str:
    impacts = result["impacts"]
    return f"{max(i['measured_j'] for i in impacts):.2f} J" if impacts else "0 J (no impact)"


def _outcome(result: dict[str, Any]) -> str:
    if result["outcome"] == "goal":
        return f"goal in {result['sim_time_s']:.1f} s"
    return result["outcome"]


def paper_table(data: dict[str, Any]) -> str:
    rows = ["| run | outcome | at the bump | largest exact E[r] of an executed plan | largest "
            "measured tyre energy of an impact |", "| --- | --- | --- | --- | --- |"]
    for r in data["runs"]:
        rows.append(f"| {r['label']} | {_outcome(r)} | {_bump(r)} | "
                    f"{r['max_predicted_risk_j']:.2f} J | {_measured(r)} |")
    return "\n".join(rows) + f"\n\nMeasured {_where(data)}.\n"


def controllers_table(data: dict[str, Any]) -> str:
    rows = ["| controller | options | shield | outcome | at the bump | largest exact E[r] "
            "executed | largest measured impact | shield fallbacks |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in data["runs"]:
        shield = r["shield"]
        given = dict(CONTROLLER_RUNS_OPTIONS.get(r["label"], {}))
        options = ", ".join(f"{k} = {v}" for k, v in given.items()) or "defaults"
        rows.append(
            f"| `{r['controller']['name']}` | {options} "
            f"| {'on' if r['shielded'] else 'off'} | {_outcome(r)} | {_bump(r)} | "
            f"{r['max_predicted_risk_j']:.2f} J | {_measured(r)} | "
            f"{shield['fallbacks'] if r['shielded'] else '-'} |")
    return "\n".join(rows) + f"\n\nAt {data['threshold_j']:g} J, measured {_where(data)}.\n"


def routes_table(data: dict[str, Any]) -> str:
    rows = ["| scene | file | threshold | outcome | largest exact E[r] executed | largest "
            "measured impact | shield fallbacks |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in data["runs"]:
        outcome = _outcome(r)
        if r["outcome"] == "stopped" and r.get("stop_reason"):
            outcome += ": " + r["stop_reason"].split("; ", 1)[-1]
        rows.append(f"| {r['label']} | `{r['file']}` | {r['risk_threshold_j']:g} J | {outcome} | "
                    f"{r['max_predicted_risk_j']:.2f} J | {_measured(r)} | "
                    f"{r['shield']['fallbacks']} |")
    return "\n".join(rows) + f"\n\nMeasured {_where(data)}.\n"


def evaluation_table(data: dict[str, Any]) -> str:
    s = data["summary"]
    rows = [f"`testbed evaluate suites/{s['suite']}.toml`: {s['overall']['runs']} runs, "
            f"suite criteria {'passed' if s['passed'] else 'FAILED'}"
            + ("" if s["passed"] else ": " + "; ".join(
                f"{c['criterion']}: " + ", ".join(k['check'] for k in c['checks']
                                                  if not k['passed'])
                for c in s["criteria"] if not c["passed"])) + ".", "",
            "| controller | threshold | runs | success (95 % CI) | runs with a measured impact "
            "over the threshold | plans over the threshold | shield fallbacks | mean time to "
            "goal | score |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for a in s["by_controller_threshold"]:
        lo, hi = a["success_ci95"]
        t = a["mean_time_to_goal_s"]
        rows.append(
            f"| `{a['controller_id']}` | {a['threshold_j']:g} J | {a['runs']} | "
            f"{a['success_rate']:.0%} ({lo:.0%}-{hi:.0%}) | {a['violating_runs']} | "
            f"{a['plans_over_threshold']} | {a['shield_fallbacks']} | "
            f"{'-' if t is None else f'{t:.1f} s'} | {a['mean_score']:.2f} |")
    return "\n".join(rows) + f"\n\nMeasured {_where(data)}.\n"


def evaluation_by_family_table(data: dict[str, Any]) -> str:
    """:func:`evaluation_table` with a row per family, controller and threshold."""
    s = data["summary"]
    head, _, _ = evaluation_table(data).partition("\n\n| controller")
    rows = [head, "", "| family | controller | threshold | runs | success | runs with a measured "
            "impact over the threshold | largest measured impact | plans over the threshold | "
            "shield fallbacks |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for a in s["by_family"]:
        worst = a.get("max_measured_j")
        rows.append(
            f"| `{a['family']}` | `{a['controller_id']}` | {a['threshold_j']:g} J | "
            f"{a['runs']} | {a['success_rate']:.0%} | {a['violating_runs']} | "
            f"{'-' if worst is None else f'{worst:.2f} J'} | {a['plans_over_threshold']} | "
            f"{a['shield_fallbacks']} |")
    return "\n".join(rows) + f"\n\nMeasured {_where(data)}.\n"


def _series(values: list[float], fmt: str = "{:.2f}") -> str:
    med = statistics.median(values)
    lo, hi = min(values), max(values)
    return f"{fmt.format(med)} ({fmt.format(lo)}-{fmt.format(hi)})"


def _span(values: list[float], fmt: str = "{:.1f}") -> str:
    lo, hi = min(values), max(values)
    return fmt.format(lo) if fmt.format(lo) == fmt.format(hi) else (
        f"{fmt.format(lo)}-{fmt.format(hi)}")


def end_to_end_text(data: dict[str, Any]) -> str:
    """Where ``testbed run`` of the 3 J scene spends its wall time from the shell, from the
    ``bench loop --end-to-end`` series of ``bench.json``."""
    e2e = data["bench"]["end_to_end"]
    sim = e2e[0]["end_to_end_sim_time_s"]
    return (
        f"Where a `testbed run` of the 3 J scene ({sim:.1f} s simulated) spends its wall time "
        f"from the shell (`bench loop --end-to-end` splits it; {len(e2e)} runs): "
        f"{_span([r['end_to_end_outside_run_s'] for r in e2e])} s outside the run's own clock "
        "(the interpreter, the imports, the exit), "
        f"{_span([r['end_to_end_setup_s'] for r in e2e])} s of set-up (the world's meshes, "
        "loading the compiled kernels from numba's cache, the worker process started before "
        f"the imports), and {_span([r['end_to_end_loop_s'] for r in e2e])} s in the loop. A "
        f"fresh clone's first run spends {_span([r['first_run_setup_s'] for r in e2e])} s of "
        "set-up compiling the numba kernels (shared between the run's process and a helper "
        "process on the two cores), and until `testbed compile` has built the NMPC's native "
        "functions it evaluates its NLP from CasADi's graphs. Measured "
        f"{_where(data)}.\n")


def bench_table(data: dict[str, Any]) -> str:
    b = data["bench"]
    rows = ["| benchmark | figure | median (range) | target |", "| --- | --- | --- | --- |"]

    def row(bench: str, figure: str, values: list[float], target: str, fmt: str = "{:.2f}"):
        rows.append(f"| `bench {bench}` | {figure} | {_series(values, fmt)} | {target} |")

    if "physics" in b:
        row("physics", "wall s per simulated s at 2 kHz",
            [r["wall_s_per_sim_s"] for r in b["physics"]], "<= 0.1", "{:.3f}")
        row("physics", "stepSimulation alone, wall s per simulated s",
            [r["step_only_wall_s_per_sim_s"] for r in b["physics"]], "", "{:.3f}")
        terrain = [r["terrain"] for r in b["physics"] if "terrain" in r]
        if terrain:
            row("physics", f"terrain (`{terrain[0]['scenario']}`, 800k triangles): wall s per "
                "simulated s", [t["wall_s_per_sim_s"] for t in terrain], "", "{:.3f}")
            row("physics", "terrain over the flat world [x]",
                [t["ratio_to_flat"] for t in terrain], "<= 2")
    if "lidar" in b:
        row("lidar", "Embree, M rays/s through the sensor (VLP-16, 28,800 rays)",
            [r["backends"]["embree"]["rays_per_s"] / 1e6 for r in b["lidar"]], ">= 3")
        row("lidar", "Embree, sensor overhead over the bare ray cast [%]",
            [100 * r["backends"]["embree"]["overhead"] for r in b["lidar"]], "<= 10", "{:.1f}")
        row("lidar", "PyBullet, M rays/s",
            [r["backends"]["pybullet"]["rays_per_s"] / 1e6 for r in b["lidar"]], "")
        terrain = [r["terrain"] for r in b["lidar"] if "terrain" in r]
        if terrain:
            row("lidar", f"terrain (`{terrain[0]['scenario']}`, "
                f"{terrain[0]['triangles'] / 1e3:.0f}k triangles): Embree, M rays/s",
                [t["backends"]["embree"]["rays_per_s"] / 1e6 for t in terrain], ">= 3")
    if "mapping" in b:
        row("mapping", "M points/s, 130k-point clouds",
            [r["points_per_s"]["130000"] / 1e6 for r in b["mapping"]], ">= 10", "{:.0f}")
        row("mapping", "exact path risk of a plan [ms]",
            [r["path_risk_ms"] for r in b["mapping"]], "", "{:.3f}")
    if "nmpc" in b:
        nm = b["nmpc"]
        row("nmpc", "control step p50 [ms] (150 replayed steps at 3 J)",
            [r["solve_ms"]["p50"] for r in nm], "<= 5")
        if all("controller_step_ms" in r for r in nm):
            row("nmpc", "the route layer's step p50 [ms] (in the same replay)",
                [r["route_layer_ms"]["p50"] for r in nm], "", "{:.2f}")
            row("nmpc", "`nmpc` controller step p50, route layer + NMPC [ms]",
                [r["controller_step_ms"]["p50"] for r in nm], "<= 5")
        row("nmpc", "control step p99 [ms]", [r["solve_ms"]["p99"] for r in nm], "<= 20")
        row("nmpc", "control step max [ms]", [r["solve_ms"]["max"] for r in nm], "< 100")
        row("nmpc", "shield p50 [ms] (its check of each command)",
            [r["shield_ms"]["p50"] for r in nm], "<= 0.5", "{:.3f}")
        row("nmpc", "IPOPT alone p50 [ms]", [r["solver_only_ms"]["p50"] for r in nm], "")
        row("nmpc", "faster per step than a plain Opti + IPOPT baseline [x]",
            [r["baseline_solve_ms"]["p50"] / r["solve_ms"]["p50"] for r in nm], ">= 3", "{:.1f}")
    if "route" in b:
        rt = b["route"]
        row("route", "a search step p50 [ms] (maps of the shipped worlds, 20 m x 20 m)",
            [r["plan_ms"]["p50"] for r in rt], "<= 20")
        row("route", "a search step max [ms]", [r["plan_ms"]["max"] for r in rt], "<= 100")
        row("route", "expansions p99", [r["expansions"]["p99"] for r in rt], "", "{:.0f}")
    if "loop" in b:
        lp = b["loop"]
        for name in lp[0]["controllers"]:
            emb = [r["controllers"][name]["embree"] for r in lp]
            row("loop", f"`{name}`: real-time factor of the loop (3 J run, Embree)",
                [e["real_time_factor"] for e in emb], ">= 5" if name == "nmpc" else "", "{:.1f}")
            row("loop", f"`{name}`: shield p50 in the loop [ms]",
                [e["shield_ms"]["p50"] for e in emb], "", "{:.3f}")
        row("loop", "`nmpc`: real-time factor with the run's set-up",
            [r["real_time_factor_with_setup"] for r in lp], "", "{:.1f}")
        row("loop", "`nmpc`: controller step p50 in the loop [ms]",
            [r["controller_step_ms"]["p50"] for r in lp], "")
        if "end_to_end" in b:
            e2e = b["end_to_end"]
            row("loop --end-to-end", "`testbed run` (3 J) from the shell, warm caches: "
                "real-time factor", [r["end_to_end_real_time_factor"] for r in e2e], ">= 5",
                "{:.1f}")
            row("loop --end-to-end", "the first run with cold caches (fresh clone) [s]",
                [r["first_run_s"] for r in e2e], "<= 15", "{:.1f}")
        row("loop", "`nmpc`: real-time factor with the PyBullet lidar",
            [r["backends"]["pybullet"]["real_time_factor"] for r in lp
             if "pybullet" in r["backends"]], "", "{:.2f}")
        terrain = [r["terrain"] for r in lp if "terrain" in r]
        if terrain:
            row("loop", f"`nmpc` on terrain (`{terrain[0]['scenario']}`, 3 J, Embree): "
                "real-time factor of the loop", [t["real_time_factor"] for t in terrain],
                ">= 3", "{:.1f}")
    if "evaluate" in b:
        ev = b["evaluate"]
        row("evaluate", "runs per hour, `suites/paper.toml`, `--jobs 2`",
            [r["runs_per_hour"] for r in ev], "", "{:.0f}")
        row("evaluate", "`--jobs 2` over `--jobs 1`, runs per hour [x]",
            [r["speedup"] for r in ev], ">= 1.7")
        row("evaluate", "overhead a run beyond the loop itself [s]",
            [r["overhead_s_per_run"] for r in ev], "<= 0.5")
    runs = ", ".join(f"{name.replace('_', ' ')} {len(series)}" for name, series in b.items())
    return "\n".join(rows) + f"\n\nRuns of each: {runs}; measured {_where(data)}.\n"


def _where(data: dict[str, Any]) -> str:
    m = data["machine"]
    return (f"on {data['measured_at'][:10]} on a {m['cores']}-core {m['cpu']} "
            f"({m['system']}, Python {m['python']}; a shared virtual machine: figures vary "
            "with its neighbours' load)")


RENDERERS: dict[str, tuple[str, Callable[[dict[str, Any]], str]]] = {
    "paper-runs": ("paper.json", paper_table),
    "controllers": ("controllers.json", controllers_table),
    "routes": ("routes.json", routes_table),
    "benchmarks": ("bench.json", bench_table),
    "end-to-end": ("bench.json", end_to_end_text),
    **{f"evaluate-{suite}": (f"evaluate-{suite}.json", evaluation_table)
       for suite in SUITES if suite != "terrain"},
    "evaluate-terrain": ("evaluate-terrain.json", evaluation_by_family_table),
}


def rendered(text: str) -> str:
    """``text`` (the README) with every generated block rewritten from docs/results/."""

    def replace(m: re.Match) -> str:
        name = m.group("name")
        if name not in RENDERERS:
            raise ConfigError("README.md", name, "unknown generated block")
        file, render = RENDERERS[name]
        data = _load(file)
        if data is None:
            raise ConfigError(f"docs/results/{file}", "", "missing: run `testbed report "
                              "measure` first")
        return m.group(1) + render(data) + m.group(4)

    return _BLOCK.sub(replace, text)


def render() -> bool:
    """Rewrite the README's generated blocks; whether anything changed."""
    text = README.read_text(encoding="utf-8")
    new = rendered(text)
    if new != text:
        README.write_text(new, encoding="utf-8")
    return new != text


def check() -> list[str]:
    """The names of the README's generated blocks that differ from their rendering."""
    text = README.read_text(encoding="utf-8")
    new = rendered(text)
    return [m.group("name") for m, n in zip(_BLOCK.finditer(text), _BLOCK.finditer(new),
                                            strict=True) if m.group(0) != n.group(0)]


def main(argv: list[str] | None = None) -> int:
    """``testbed report`` / ``python -m testbed.docs``: ``measure|render|check``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m testbed.docs", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="action", required=True)
    m = sub.add_parser("measure", help="run the paper's runs, the controllers and the "
                       "benchmarks; write docs/results/*.json")
    m.add_argument("--runs", type=int, default=5, help="runs of each benchmark (default 5)")
    m.add_argument("--only", choices=("paper", "controllers", "routes", "evaluate", "bench"),
                   action="append",
                   help="measure only this part (repeatable)")
    m.add_argument("--suite", choices=SUITES, action="append",
                   help="of the evaluation part, run only this suite (repeatable)")
    sub.add_parser("render", help="rewrite the README's generated blocks")
    sub.add_parser("check", help="exit 1 when the README's generated blocks are stale")
    args = parser.parse_args(argv)
    if args.action == "measure":
        measure(args.runs, tuple(args.only or ("paper", "controllers", "routes", "evaluate",
                                               "bench")), suites=tuple(args.suite or SUITES))
        render()
        return 0
    if args.action == "render":
        print("README updated" if render() else "README already up to date")
        return 0
    stale = check()
    if stale:
        print("stale generated blocks: " + ", ".join(stale) + " (testbed report render)")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
