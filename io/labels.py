"""The labels table: which motion file holds which class (``INDEX.tsv``).

A tab-separated table with at least the columns ``file`` and ``label``; the
CMU sample's ``INDEX.tsv`` is one. Rows labelled ``skeleton`` name ASF files.
An ``fps`` column, where present, gives a file's frame rate: AMC files state
none, and a trial captured at 60 fps read at the AMC default of 120 would run
at twice its speed.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

from motiond.errors import ConfigError

__all__ = ["SKELETON_LABEL", "IndexRow", "read_index"]

#: The label of rows that name an ASF skeleton rather than a motion.
SKELETON_LABEL = "skeleton"


@dataclass(frozen=True)
class IndexRow:
    """One row of a labels table (``file``, ``label`` and whatever else it has)."""

    file: str
    label: str
    subject: str
    frames: int | None
    fields: dict[str, str]
    fps: float | None = None


def read_index(path: str | Path) -> list[IndexRow]:
    """Read a tab-separated labels table with at least ``file`` and ``label`` columns.

    ``INDEX.tsv`` of the CMU sample is such a table; rows labelled
    ``skeleton`` name ASF files. Extra columns are kept in ``fields``. UTF-8,
    with or without a byte-order mark; blank lines are skipped, and ``file``
    and ``label`` (stripped of spaces) must be set in every other row.
    ``fps``, when the table has it, is a positive number of frames per
    second, or empty or ``NA`` for "the file's own rate" (120 for AMC).

    Raises
    ------
    ConfigError
        A missing column, a row without its file or label, or an ``fps``
        that is not a positive number (naming the line).
    """
    path = Path(path)
    with path.open(newline="", encoding="utf-8-sig") as fh:
        reader = csv.DictReader(fh, delimiter="\t")
        missing = {"file", "label"} - set(reader.fieldnames or ())
        if missing:
            raise ConfigError(
                f"{path}: a labels table needs the columns 'file' and 'label'; "
                f"missing {sorted(missing)} (has {reader.fieldnames})"
            )
        rows = []
        for rec in reader:
            file, label = (str(rec.get(k) or "").strip() for k in ("file", "label"))
            if not file or not label:
                raise ConfigError(
                    f"{path}:{reader.line_num}: a row needs a file and a label, got "
                    f"file={file!r} label={label!r}; fill them in or delete the row"
                )
            frames = rec.get("frames", "")
            fps = _rate(rec.get("fps"), f"{path}:{reader.line_num}")
            rows.append(
                IndexRow(
                    file=file,
                    label=label,
                    subject=rec.get("subject", "") or "",
                    frames=int(frames) if frames and frames.isdigit() else None,
                    fields=dict(rec),
                    fps=fps,
                )
            )
    return rows


def _rate(value: str | None, where: str) -> float | None:
    text = (value or "").strip()
    if text.upper() in {"", "NA"}:
        return None
    try:
        rate = float(text)
    except ValueError:
        rate = math.nan
    if not math.isfinite(rate) or rate <= 0:
        raise ConfigError(
            f"{where}: fps must be a positive number of frames per second, or empty or NA "
            f"for the file's own rate; got {text!r}"
        )
    return rate
