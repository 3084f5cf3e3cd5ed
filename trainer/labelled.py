"""Which files to train or evaluate on: labelled motion files of one or several folders.

``motiond train`` and ``motiond evaluate`` both take their files from here,
so a file is found, labelled, grouped and read (at its table's rate) the same
way on both sides. A table's row may annotate a span of its file
(:class:`~motiond.io.labels.Span`); its :class:`LabelledFile` then stands
for that span alone, and a file of several spans is several items (one per
row, in the table's order).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from motiond.errors import ConfigError
from motiond.io.labels import SKELETON_LABEL, Span, read_index
from motiond.io.loader import SUPPORTED_SUFFIXES, load_motion
from motiond.models.motion import Motion

__all__ = ["LabelledFile", "by_file", "find_labelled", "load_items"]


@dataclass(frozen=True)
class LabelledFile:
    """One training or test motion file.

    Attributes
    ----------
    path : Path
    label : str
    group : str
        Its subject (from a ``subject`` column) or, without one, its folder.
    frame_rate : float or None
        Frames per second from the labels table's ``fps`` column; None: the
        file's own rate (120 for AMC, which states none).
    span : Span or None
        The annotated part of the file (``start`` and ``end`` columns);
        None: the whole file.
    """

    path: Path
    label: str
    group: str
    frame_rate: float | None = None
    span: Span | None = None

    def __str__(self) -> str:
        """The path, and the span where there is one (``a.amc[2-4.5 s]``)."""
        return str(self.path) if self.span is None else f"{self.path}[{self.span.describe()}]"

    def load(self) -> Motion:
        """The item's motion (its span), at the table's rate where it gives one."""
        return self.cut(self.load_file())

    def load_file(self) -> Motion:
        """The whole file's motion, whatever the span."""
        return load_motion(self.path, frame_rate=self.frame_rate)

    def frame_range(self, motion: Motion) -> tuple[int, int]:
        """Frames ``[i0, i1)`` of the whole file's ``motion`` that the item covers.

        Raises
        ------
        ConfigError
            The span runs past the file's end or holds no frame (naming the
            file and the table's row).
        """
        if self.span is None:
            return 0, motion.n_frames
        return self.span.frame_range(motion.frame_rate, motion.n_frames, self.path)

    def cut(self, motion: Motion) -> Motion:
        """The item's part of the whole file's ``motion`` (all of it without a span).

        A span is its own trial piece: its windows never reach across its
        boundaries, so none mixes two labels.
        """
        if self.span is None:
            return motion
        i0, i1 = self.frame_range(motion)
        return motion.replace(frames=motion.frames[i0:i1])


PathLike = str | Path


def _as_list(value: PathLike | Sequence[PathLike] | None) -> list[Path]:
    if value is None:
        return []
    if isinstance(value, str | Path):
        return [Path(value)]
    return [Path(v) for v in value]


def _from_table(root: Path, table: Path) -> list[LabelledFile]:
    # read_index refuses a file twice without spans, or spans that overlap: twice
    # would weigh one trial double; under two labels it is both.
    items = []
    for row in read_index(table):
        if row.label == SKELETON_LABEL:
            continue
        group = row.subject or str(Path(row.file).parent)
        items.append(LabelledFile(root / row.file, row.label, group, row.fps, row.span))
    return items


def load_items(
    items: Sequence[LabelledFile], motions: Mapping[Path, Motion] | None = None
) -> dict[LabelledFile, Motion]:
    """Each item's motion (its span): every file read once, or taken from ``motions``.

    Parameters
    ----------
    items : sequence of LabelledFile
    motions : mapping of path -> Motion, optional
        Whole files already loaded (others are read).
    """
    files: dict[Path, Motion] = dict(motions or {})
    out: dict[LabelledFile, Motion] = {}
    for it in items:
        if it.path not in files:
            files[it.path] = it.load_file()
        out[it] = it.cut(files[it.path])
    return out


def by_file(items: Sequence[LabelledFile]) -> dict[Path, list[LabelledFile]]:
    """The items of each file (its spans), files in first-seen order, spans in time order."""
    out: dict[Path, list[LabelledFile]] = {}
    for it in items:
        out.setdefault(it.path, []).append(it)
    for spans in out.values():
        spans.sort(key=lambda it: (it.span.start or 0.0) if it.span is not None else 0.0)
    return out


def _from_folders(root: Path) -> list[LabelledFile]:
    return [
        LabelledFile(f, sub.name, str(f.parent.relative_to(root)))
        for sub in sorted(p for p in root.iterdir() if p.is_dir())
        for f in sorted(sub.rglob("*"))
        if f.suffix.lower() in SUPPORTED_SUFFIXES and f.is_file()
    ]


def find_labelled(
    data: PathLike | Sequence[PathLike] | None,
    labels: PathLike | Sequence[PathLike] | None = None,
    *,
    classes: Sequence[str] | None = None,
    exclude: Sequence[str] = (),
) -> list[LabelledFile]:
    """Labelled motion files of one or several data folders.

    Parameters
    ----------
    data : folder, sequence of folders, or None
        With ``labels``: the folders the tables' paths are relative to, one
        per table, in the same order; None: each table's own folder.
        Without ``labels``: folders of one subfolder per class holding its
        motion files (``.amc .bvh .csv .npz .npy``; ASF skeletons are found
        beside AMCs).
    labels : TSV file, sequence of them, or None
        Columns ``file`` and ``label``; ``subject`` and ``fps`` optional
        (:func:`~motiond.io.labels.read_index`), others ignored.
    classes : sequence of str, optional
        Keep only these classes (in this order).
    exclude : sequence of str
        Drop these classes (``--exclude-class``, for rejection tests).

    Raises
    ------
    ConfigError
        A missing folder or file, tables and folders that do not pair up, a
        file listed twice (in one table or across them), or classes that
        have no files.
    """
    folders, tables = _as_list(data), _as_list(labels)
    if tables and not folders:
        folders = [t.parent for t in tables]
    if tables and len(tables) != len(folders):
        raise ConfigError(
            f"{len(tables)} labels tables for {len(folders)} data folders: give one --data "
            "per --labels, in the same order, or no --data to read each table's paths "
            "relative to its own folder"
        )
    if not folders:
        raise ConfigError("no data folder: give --data DIR, or --labels TSV")
    items: list[LabelledFile] = []
    source: list[int] = []
    for i, root in enumerate(folders):
        if not root.is_dir():
            raise ConfigError(f"data folder {root} does not exist")
        found = _from_table(root, tables[i]) if tables else _from_folders(root)
        items += found
        source += [i] * len(found)
    where: dict[Path, tuple[int, str]] = {}
    for it, src in zip(items, source, strict=True):
        key = it.path.resolve()
        if key in where and where[key][0] != src:
            raise ConfigError(
                f"{it.path} is listed twice, as {where[key][1]!r} and {it.label!r}: two tables or "
                "folders name one file; keep it in one of them"
            )
        where[key] = (src, it.label)
    present = list(dict.fromkeys(it.label for it in items))
    if classes:
        missing = [c for c in classes if c not in present]
        if missing:
            raise ConfigError(f"classes {missing} have no files (found {present})")
        order = {c: i for i, c in enumerate(classes)}
        items = sorted((it for it in items if it.label in order), key=lambda it: order[it.label])
    bad = [c for c in exclude if c not in present]
    if bad:
        raise ConfigError(f"--exclude-class {bad}: no such class (found {present})")
    items = [it for it in items if it.label not in set(exclude)]
    if not items:
        raise ConfigError(f"no labelled motion files found under {', '.join(map(str, folders))}")
    for it in items:
        if not it.path.is_file():
            raise ConfigError(f"{it.path}: listed in the labels table but missing")
    return items
