"""The labels table: which motion file holds which class (``INDEX.tsv``).

A tab-separated table with at least the columns ``file`` and ``label``; the
CMU sample's ``INDEX.tsv`` is one. Rows labelled ``skeleton`` name ASF files.
An ``fps`` column, where present, gives a file's frame rate: AMC files state
none, and a trial captured at 60 fps read at the AMC default of 120 would run
at twice its speed.

Optional ``start`` and ``end`` columns annotate a span of the file (a
:class:`Span`): seconds from the file's first frame (``2.5`` or ``2.5s``), or
frame indices with an ``f`` suffix (``300f``, 0-based, at the file's rate),
``end`` exclusive. A file may have any number of rows with spans, of one unit,
that do not overlap; a row without either is the whole file, and an empty
``start`` or ``end`` alone means the file's first frame or its end. Time that
no row annotates is neither trained on nor scored.
"""

from __future__ import annotations

import csv
import itertools
import math
from dataclasses import dataclass
from pathlib import Path

from motiond.errors import ConfigError

__all__ = ["SKELETON_LABEL", "IndexRow", "Span", "read_index"]

#: The label of rows that name an ASF skeleton rather than a motion.
SKELETON_LABEL = "skeleton"


#: The ``unit`` of a :class:`Span` in seconds, and of one in frame indices.
SECONDS, FRAMES = "s", "frames"
# A span end this far past the file's last frame is rounding, not an error.
_SLACK_FRAMES = 0.5


@dataclass(frozen=True)
class Span:
    """The annotated part of a file: ``[start, end)`` in seconds or frame indices.

    Attributes
    ----------
    start, end : float or None
        In ``unit``, from the file's first frame; None: the file's first
        frame (``start``) or its end (``end``).
    unit : str
        ``"s"`` (seconds) or ``"frames"`` (0-based frame indices at the
        file's rate).
    where : str
        ``table:line`` of the row, for errors.
    """

    start: float | None
    end: float | None
    unit: str
    where: str

    def frame_range(self, rate: float, n_frames: int, file: object = "") -> tuple[int, int]:
        """Frames ``[i0, i1)`` of a file of ``n_frames`` frames at ``rate`` Hz.

        Frame i is at ``i / rate`` seconds; a span covers the frames whose time
        lies in ``[start, end)``.

        Raises
        ------
        ConfigError
            The span ends past the file's end or holds no frame (naming the
            file and the row).
        """
        scale = rate if self.unit == SECONDS else 1.0
        first = 0.0 if self.start is None else self.start * scale
        last = float(n_frames) if self.end is None else self.end * scale
        if last > n_frames + _SLACK_FRAMES:
            length = f"{n_frames} frames"
            if self.unit == SECONDS:
                length = f"{n_frames / rate:g} s, {n_frames} frames at {rate:g} fps"
            raise ConfigError(
                f"{self.where}: {file}: the span {self.describe()} ends past the file's "
                f"end ({length}); fix the row's end (or the file's fps)"
            )
        i0, i1 = math.ceil(first - 1e-9), min(math.ceil(last - 1e-9), n_frames)
        if i1 <= i0:
            raise ConfigError(
                f"{self.where}: {file}: the span {self.describe()} holds no frame of the file"
            )
        return i0, i1

    def describe(self) -> str:
        """The span as the table gives it: ``2.5-4 s``, ``300-480 frames``."""
        a = "" if self.start is None else f"{self.start:g}"
        b = "end" if self.end is None else f"{self.end:g}"
        return f"{a or 0}-{b} {self.unit}"


@dataclass(frozen=True)
class IndexRow:
    """One row of a labels table (``file``, ``label`` and whatever else it has)."""

    file: str
    label: str
    subject: str
    frames: int | None
    fields: dict[str, str]
    fps: float | None = None
    span: Span | None = None
    where: str = ""


def read_index(path: str | Path) -> list[IndexRow]:
    """Read a tab-separated labels table with at least ``file`` and ``label`` columns.

    ``INDEX.tsv`` of the CMU sample is such a table; rows labelled
    ``skeleton`` name ASF files. Extra columns are kept in ``fields``. UTF-8,
    with or without a byte-order mark; blank lines are skipped, and ``file``
    and ``label`` (stripped of spaces) must be set in every other row.
    ``fps``, when the table has it, is a positive number of frames per
    second, or empty or ``NA`` for "the file's own rate" (120 for AMC).
    ``start`` and ``end``, when the table has them, give the row's
    :class:`Span` (the module docstring).

    Raises
    ------
    ConfigError
        A missing column, a row without its file or label, an ``fps`` that
        is not a positive number, a span that is no span (not a number, end
        before start, seconds and frames mixed, past the file's ``frames``),
        or spans of one file that overlap (naming the line).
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
            where = f"{path}:{reader.line_num}"
            fps = _rate(rec.get("fps"), where)
            span = _span(rec.get("start"), rec.get("end"), where)
            n = int(frames) if frames and frames.isdigit() else None
            if span is not None and n is not None and (fps or span.unit == FRAMES):
                # The table states the file's length: a span past it is refused now,
                # not after minutes of loading (LabelledFile checks it otherwise).
                span.frame_range(fps or 1.0, n, file)
            rows.append(
                IndexRow(
                    file=file,
                    label=label,
                    subject=rec.get("subject", "") or "",
                    frames=int(frames) if frames and frames.isdigit() else None,
                    fields=dict(rec),
                    fps=fps,
                    span=span,
                    where=where,
                )
            )
    _check_overlaps(rows)
    return rows


def _span(start: str | None, end: str | None, where: str) -> Span | None:
    values = [_bound(v, name, where) for v, name in ((start, "start"), (end, "end"))]
    if values[0] is None and values[1] is None:
        return None
    units = {u for v in values if v is not None for u in [v[1]]}
    if len(units) > 1:
        raise ConfigError(
            f"{where}: start and end mix seconds and frames ({start!r}, {end!r}); "
            "give both in seconds or both as frames (suffix f)"
        )
    a, b = (None if v is None else v[0] for v in values)
    if a is not None and b is not None and b <= a:
        raise ConfigError(f"{where}: the span ends ({end!r}) at or before it starts ({start!r})")
    return Span(a, b, units.pop(), where)


def _bound(value: str | None, name: str, where: str) -> tuple[float, str] | None:
    text = (value or "").strip().lower()
    if text in {"", "na"}:
        return None
    unit, number = SECONDS, text.removesuffix("s")
    if text.endswith("f"):
        unit, number = FRAMES, text[:-1]
    try:
        x = float(number)
    except ValueError:
        x = math.nan
    if not math.isfinite(x) or x < 0 or (unit == FRAMES and not x.is_integer()):
        raise ConfigError(
            f"{where}: {name} must be seconds from the file's first frame (2.5 or 2.5s) or a "
            f"frame index (300f), >= 0; got {value!r}"
        )
    return x, unit


def _check_overlaps(rows: list[IndexRow]) -> None:
    """Rows of one file must annotate disjoint spans, of one unit."""
    by_file: dict[str, list[IndexRow]] = {}
    for row in rows:
        if row.label != SKELETON_LABEL:
            by_file.setdefault(row.file, []).append(row)
    for file, mine in by_file.items():
        if len(mine) < 2:
            continue
        whole = [r for r in mine if r.span is None]
        if whole:
            other = next(r for r in mine if r is not whole[0])
            raise ConfigError(
                f"{other.where}: {file} is listed twice (as {whole[0].label!r} and "
                f"{other.label!r}) and a row without start and end is the whole file; keep "
                "one row per file, or give every row of it a start and end that do not overlap"
            )
        spans = [r.span for r in mine if r.span is not None]
        if len({s.unit for s in spans}) > 1:
            raise ConfigError(
                f"{spans[-1].where}: {file} has spans in seconds and in frames; give all "
                "the spans of one file in one unit"
            )
        ordered = sorted(spans, key=lambda s: -math.inf if s.start is None else s.start)
        for a, b in itertools.pairwise(ordered):
            a_end = math.inf if a.end is None else a.end
            if (0.0 if b.start is None else b.start) < a_end:
                raise ConfigError(
                    f"{b.where}: {file}: the span {b.describe()} overlaps {a.describe()} of "
                    f"{a.where}; a moment of a file has one label: make the spans disjoint"
                )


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
