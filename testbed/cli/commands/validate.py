"""``testbed validate [--quick] [--out DIR] [--jobs N] [--executor local|ray] [--address ADDR]``.

Physics validation of the Joule risk: the open-loop sweep (resumable: cases already in
``DIR/cases.csv`` are not recomputed), the closed-loop runs (cached in ``DIR/closed_loop.json``),
then ``impacts.csv``, the PNG plots and ``summary.md`` in DIR. Prints the headline numbers and
how far the robot file's stored fit is from the fresh one; ``--json`` prints the findings as
one JSON object on the last line (and no progress bar).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from testbed.errors import ConfigError

DEFAULT_OUT = Path("logs") / "validation"


def _handle(args: argparse.Namespace) -> int:
    from testbed.logs.writer import jsonable
    from testbed.validation.sweep import ValidateOptions, validate

    if args.jobs < 1:
        raise ConfigError("", "--jobs", "must be >= 1", args.jobs)
    out = Path(args.out) if args.out else (DEFAULT_OUT / "quick" if args.quick else DEFAULT_OUT)
    if args.robot is None:
        from testbed.robot.config import DEFAULT_ROBOT_PATH

        args.robot = str(DEFAULT_ROBOT_PATH)
    robot = Path(args.robot)
    if not robot.is_file():
        raise ConfigError(str(robot), "", "robot file not found")
    obstacles = None
    if args.obstacles is not None:
        from testbed.validation.cases import OBSTACLES, TERRAIN_OBSTACLES

        groups = {"terrain": TERRAIN_OBSTACLES,
                  "objects": tuple(o for o in OBSTACLES if o not in TERRAIN_OBSTACLES)}
        names = [n.strip() for n in args.obstacles.split(",") if n.strip()]
        bad = [n for n in names if n not in OBSTACLES and n not in groups]
        if bad or not names:
            raise ConfigError("", "--obstacles", "must name obstacle types ("
                              f"{', '.join(OBSTACLES)}) or the groups terrain, objects",
                              args.obstacles)
        obstacles = tuple(o for n in names for o in groups.get(n, (n,)))
    opts = ValidateOptions(
        out_dir=out, quick=args.quick, jobs=args.jobs, executor=args.executor,
        address=args.address, robot_path=robot, closed_loop=not args.no_closed_loop,
        progress=not (args.json or args.quiet), fresh_closed_loop=args.fresh_closed_loop,
        obstacles=obstacles,
    )
    f = validate(opts)
    if args.write_fit:
        ff = f.get("fresh_fit")
        if not ff:
            raise ConfigError(str(robot), "risk_fitted_mass_kg", "no impacts to fit")
        write_fit(robot, ff["mass_kg"], ff["error"])
    if args.json:
        print(json.dumps(jsonable(f)))
        return 0
    p = f["paper"]
    terrain = f.get("terrain") or {}
    n_terrain = sum(t["cases"] for t in terrain.values())
    print(f"{f['impacts']} impacts from {f['cases']} object cases"
          + (f" and {n_terrain} terrain cases" if n_terrain else "")
          + f" ({f['computed_cases']} computed, {f['reused_cases']} reused) -> {out}")
    if p["n"]:
        print(f"paper model, measured / predicted: median {p['median']:.3f}, p5 {p['p5']:.3f}, "
              f"p95 {p['p95']:.3f}, max {p['max']:.3f}; conservative for "
              f"{100 * p['conservative_share']:.1f} % of {p['n']} impacts")
    ff = f.get("fresh_fit")
    if ff:
        st = f["stored_fit"]
        print(f"fitted model: fresh m_fit = {ff['mass_kg']:.2f} kg (error {ff['error']:.3f}), "
              f"stored {st['mass_kg']:.2f} kg (error {st['error']:.3f}): "
              f"{100 * f['fit_drift']['mass_rel']:+.1f} % from the stored fit; selected model: "
              f"{st['selected_model']}")
    for feature, t in (f.get("terrain") or {}).items():
        r = (t.get("feature_h") or t["impact_h"]) if t["impacts"] else t["wheels"]
        which = ("impacts" if t["impacts"] else "wheels") + (
            ", feature's H" if t["impacts"] and "feature_h" in t else "")
        if r["n"]:
            print(f"{feature}: measured / predicted ({which}): median {r['median']:.3f}, "
                  f"[{r['min']:.3f}, {r['max']:.3f}], conservative for "
                  f"{100 * r['conservative_share']:.1f} % of {r['n']}")
    m = f["mapped_height"]
    if m["with_map"]:
        print(f"mapped H - true H at border impacts: median {1000 * m['median_error_m']:.1f} mm,"
              f" p95 |err| {1000 * m['p95_abs_error_m']:.1f} mm ({m['unknown']} unknown)")
    cl = f.get("closed_loop")
    if cl is not None:
        v = cl["violations"]
        print(f"closed loop: {len(cl['runs'])} runs ({f['computed_runs']} computed), "
              f"exceeding threshold x (1 + {cl['error']:.3f}): {', '.join(v) if v else 'none'}")
    if f.get("closed_loop_note"):
        print(f["closed_loop_note"])
    print(f"summary: {out / 'summary.md'}")
    return 0


def write_fit(robot_path: Path, mass_kg: float, error: float) -> None:
    """Replace the ``risk_fitted_mass_kg`` and ``risk_fitted_error`` lines of a robot TOML
    (keeping their comments). Raises ConfigError when a line is missing."""
    text = robot_path.read_text(encoding="utf-8")
    for key, value in (("risk_fitted_mass_kg", f"{mass_kg:.2f}"),
                       ("risk_fitted_error", f"{error:.3f}")):
        pattern = re.compile(rf"^{key}\s*=\s*[^#\n]*?(\s*#.*)?$", re.MULTILINE)
        if not pattern.search(text):
            raise ConfigError(str(robot_path), key, "line not found; add it to write the fit")
        text = pattern.sub(lambda m, k=key, v=value: f"{k} = {v}{m.group(1) or ''}", text,
                           count=1)
    robot_path.write_text(text, encoding="utf-8")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "validate", help="physics validation of the Joule risk (open-loop sweep + closed loop)",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    p.add_argument("--quick", action="store_true",
                   help="small sweep (21 cases, ~90 impacts) and one short closed-loop run")
    p.add_argument("--out", metavar="DIR",
                   help=f"output directory (default {DEFAULT_OUT}, {DEFAULT_OUT / 'quick'} "
                        "with --quick)")
    p.add_argument("--jobs", metavar="N", type=int, default=1,
                   help="parallel processes (local) or CPUs of a private Ray instance")
    p.add_argument("--executor", choices=("local", "ray"), default="local")
    p.add_argument("--address", metavar="ADDR",
                   help="Ray cluster to join (e.g. auto or ray://host:10001); --executor ray")
    p.add_argument("--robot", metavar="TOML", default=None,
                   help="robot file (default robots/ackermann_car.toml)")
    p.add_argument("--obstacles", metavar="LIST",
                   help="only these obstacle types, comma-separated (bump_rubber, bump_block, "
                        "curb_step, pothole, pothole_narrow, rock, slope, rough, or the groups "
                        "objects, terrain)")
    p.add_argument("--no-closed-loop", action="store_true", help="skip the closed-loop runs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--write-fit", action="store_true",
                   help="store the fresh fit (risk_fitted_mass_kg, risk_fitted_error) in the "
                        "robot file")
    p.add_argument("--fresh-closed-loop", action="store_true",
                   help="rerun the closed-loop runs even if cached")
    p.add_argument("--json", action="store_true",
                   help="print the findings as one JSON object on the last line")
    p.set_defaults(handler=_handle, tuned_allocator=True)
