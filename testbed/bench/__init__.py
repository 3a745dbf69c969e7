"""Benchmarks run by ``testbed bench NAME [--json]``.

Each module here defines ``NAME: str``, ``HELP: str``, optionally ``add_arguments(parser)``, and
``run(args) -> dict`` returning a JSON-serialisable result. ``testbed bench NAME --json`` prints it
as one JSON object on the last line of stdout; without ``--json`` it is printed readably.
Benchmarks measure speed; correctness lives in the tests.
"""

#: The world of the terrain case of ``bench physics``, ``bench lidar`` and ``bench loop``
#: (``--terrain``; under ``worlds/`` unless a path; ``none`` skips it).
TERRAIN_WORLD = "rough_field_large.toml"


def terrain_world(value: str):
    """The ``--terrain`` argument as a path, or None for ``none``."""
    from pathlib import Path

    if value.lower() == "none":
        return None
    path = Path(value)
    if path.exists():
        return path
    from testbed.world import WORLDS_DIR

    return WORLDS_DIR / value
