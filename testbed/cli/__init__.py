"""The ``testbed`` command line."""

from __future__ import annotations

import sys


def note(text: str) -> None:
    """A one-line progress note on stderr (stdout stays for the result and ``--json``)."""
    print(f"testbed: {text}", file=sys.stderr, flush=True)
