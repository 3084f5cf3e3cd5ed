"""Which files to train or evaluate on: labelled motion files of one or several folders.

``motiond train`` and ``motiond evaluate`` both take their files from here,
so a file is found, labelled, grouped and read (at its table's rate) the same
way on both sides.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from motiond.errors import ConfigError
from motiond.io.labels import SKELETON_LABEL, read_index
from motiond.io.loader import SUPPORTED_SUFFIXES, load_motion
from motiond.models.motion import Motion

__all__ = ["LabelledFile", "find_labelled"]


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
    """

    path: Path
    label: str
    group: str
    frame_rate: float | None = None

    def load(self) -> Motion:
        """The file's motion, at the table's rate where it gives one."""
        return load_motion(self.path, frame_rate=self.frame_rate)


PathLike = str | Path


def _as_list(value: PathLike | Sequence[PathLike] | None) -> list[Path]:
    if value is None:
        return []
    if isinstance(value, str | Path):
        return [Path(value)]
    return [Path(v) for v in value]


def _from_table(root: Path, table: Path) -> list[LabelledFile]:
    items = []
    seen: dict[str, str] = {}
    for row in read_index(table):
        if row.label == SKELETON_LABEL:
            continue
        if row.file in seen:
            # Twice would weigh one trial double; under two labels it is both.
            raise ConfigError(
                f"{table}: {row.file} is listed twice (as {seen[row.file]!r} and "
                f"{row.label!r}); keep one row per file"
            )
        seen[row.file] = row.label
        group = row.subject or str(Path(row.file).parent)
        items.append(LabelledFile(root / row.file, row.label, group, row.fps))
    return items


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
    for i, root in enumerate(folders):
        if not root.is_dir():
            raise ConfigError(f"data folder {root} does not exist")
        items += _from_table(root, tables[i]) if tables else _from_folders(root)
    where: dict[Path, str] = {}
    for it in items:
        key = it.path.resolve()
        if key in where:
            raise ConfigError(
                f"{it.path} is listed twice, as {where[key]!r} and {it.label!r}: two tables or "
                "folders name one file; keep it in one of them"
            )
        where[key] = it.label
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
