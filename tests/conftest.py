"""Fixtures shared by several test modules."""

from __future__ import annotations

import os
import tempfile

import pytest
import trimesh

# The tests never use native NMPC libraries a user built (testbed.control.native): they get a
# cache of their own, empty at the start, inherited by the CLI runs they start.
os.environ["TESTBED_CACHE_DIR"] = tempfile.mkdtemp(prefix="testbed-test-cache-")


@pytest.fixture(scope="session")
def flat_ground() -> trimesh.Trimesh:
    """A 400 m x 400 m slab whose top face is the plane z = 0."""
    box = trimesh.creation.box(extents=[400.0, 400.0, 1.0])
    box.apply_translation([0, 0, -0.5])  # top face z = 0
    return box
