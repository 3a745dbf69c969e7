"""Benchmarks run by ``testbed bench NAME [--json]``.

Each module here defines ``NAME: str``, ``HELP: str``, optionally ``add_arguments(parser)``, and
``run(args) -> dict`` returning a JSON-serialisable result. ``testbed bench NAME --json`` prints it
as one JSON object on the last line of stdout; without ``--json`` it is printed readably.
Benchmarks measure speed; correctness lives in the tests.
"""
