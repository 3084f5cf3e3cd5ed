"""Fixtures of the daemon tests (helpers that are not fixtures: ``tests/daemon_helpers.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from motiond.io.loader import load_motion
from motiond.models.motion import Motion


@pytest.fixture(scope="module")
def motions(tiny_held_out: list[tuple[Path, str]]) -> dict[str, Motion]:
    """The held-out trial of each class, by label."""
    return {label: load_motion(path) for path, label in tiny_held_out}
