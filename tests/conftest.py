"""Fixtures shared by several test modules."""

from __future__ import annotations

import pytest
import trimesh


@pytest.fixture(scope="session")
def flat_ground() -> trimesh.Trimesh:
    """A 400 m x 400 m slab whose top face is the plane z = 0."""
    box = trimesh.creation.box(extents=[400.0, 400.0, 1.0])
    box.apply_translation([0, 0, -0.5])  # top face z = 0
    return box
