"""``testbed worlds [DIR]``: list the scenario files (name, description, objects, path), and
the scenario families (``worlds/families/`` by default)."""

from __future__ import annotations

import argparse
from pathlib import Path

from testbed.errors import ConfigError

#: where the scenario files are (testbed.world.scenario.WORLDS_DIR, whose package imports
#: trimesh: a test keeps the two equal)
WORLDS_DIR = Path(__file__).resolve().parents[3] / "worlds"


def _run(args: argparse.Namespace) -> int:
    from testbed.world.families import FamilyError, load_family
    from testbed.world.scenario import list_scenarios, load_scenario

    directory = Path(args.directory)
    if not directory.is_dir():
        raise ConfigError(str(directory), "", "not a directory")
    paths = list_scenarios(directory)
    if directory.resolve() == WORLDS_DIR.resolve() and (directory / "families").is_dir():
        paths += list_scenarios(directory / "families")
    if not paths:
        print(f"no scenario files (*.toml) in {directory}")
        return 0
    rows = []
    failed = 0
    for path in paths:
        try:
            sc = load_scenario(path)
        except FamilyError:
            try:
                family = load_family(path)
            except ConfigError as exc:
                failed += 1
                rows.append((path.stem, f"INVALID: {exc}", "-", str(path)))
                continue
            rows.append((family.name, f"family of {len(family.distributions)} distributions "
                         "(testbed generate, or testbed run --sample K)", "-", str(path)))
            continue
        except ConfigError as exc:
            failed += 1
            rows.append((path.stem, f"INVALID: {exc}", "-", str(path)))
            continue
        rows.append((sc.name, sc.description, str(sc.obstacle_count), str(path)))
    header = ("name", "description", "objects", "path")
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(3)]
    for row in [header, *rows]:
        print("  ".join(c.ljust(w) for c, w in zip(row[:3], widths, strict=True)) + "  " + row[3])
    return 2 if failed else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("worlds", help="list the scenario files")
    parser.add_argument("directory", nargs="?", default=str(WORLDS_DIR),
                        help=f"directory of scenario files (default: {WORLDS_DIR})")
    parser.set_defaults(handler=_run)
