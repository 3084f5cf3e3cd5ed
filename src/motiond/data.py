"""Where motiond finds the shared motion-capture data.

The data never ships with motiond; ``MOTIOND_DATA`` names the folder that
holds ``cmu/`` (default: ``../shared/data`` relative to the working directory).
The labels table those folders carry is read by :mod:`motiond.io.labels`.
"""

from __future__ import annotations

import os
from pathlib import Path

DATA_ENV = "MOTIOND_DATA"


def data_root() -> Path:
    """The data folder: ``$MOTIOND_DATA`` or ``../shared/data``."""
    return Path(os.environ.get(DATA_ENV, "../shared/data")).expanduser().resolve()
