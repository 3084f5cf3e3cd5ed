"""Shared fixtures. Tests that need the CMU data fail (never skip) without it."""

from __future__ import annotations

from pathlib import Path

import pytest

from motiond.data import DATA_ENV, IndexRow, data_root, read_index


@pytest.fixture(scope="session")
def cmu_dir() -> Path:
    """The shared CMU sample folder (``$MOTIOND_DATA/cmu``)."""
    root = data_root() / "cmu"
    if not (root / "INDEX.tsv").is_file():
        pytest.fail(
            f"CMU data not found at {root}: set {DATA_ENV} to the folder that holds cmu/INDEX.tsv",
            pytrace=False,
        )
    return root


@pytest.fixture(scope="session")
def cmu_index(cmu_dir: Path) -> list[IndexRow]:
    """Rows of ``INDEX.tsv`` (skeleton rows included)."""
    return read_index(cmu_dir / "INDEX.tsv")
