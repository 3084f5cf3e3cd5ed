"""Helpers shared by the motion-capture readers and writers (private).

Every reader splits a file into lines the same way, so that line numbers in
:class:`~motiond.errors.MocapFormatError` mean the same thing everywhere:
lines are separated by ``\\n``, a ``\\r`` before it (CRLF) is dropped, and
line 1 is the first line of the file.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

from motiond.errors import MocapFormatError
from motiond.models.motion import CHANNEL_AXES

#: The rotation axes, in the order the "r" channels are named.
ROTATION_AXES = ("rx", "ry", "rz")


def read_lines(path: Path) -> list[str]:
    """The lines of a text file, CRLF and LF alike, without line terminators.

    A UTF-8 byte-order mark is dropped. Bytes that are not UTF-8 are kept
    (as surrogate escapes) rather than rejected: they can only sit in
    comments or in names, and names are compared with names read the same
    way.
    """
    data = path.read_bytes()
    # A byte-order mark (some Windows editors write one) is not part of the first line.
    data = data.removeprefix(b"\xef\xbb\xbf")
    text = data.decode("utf-8", errors="surrogateescape")
    return text.replace("\r\n", "\n").split("\n")


def strip_comment(line: str) -> str:
    """``line`` without a ``#`` comment (which runs to the end of the line)."""
    cut = line.find("#")
    return line if cut < 0 else line[:cut]


def parse_float(path: Path, line: int | None, token: str, what: str) -> float:
    """``float(token)``, or a MocapFormatError that says ``what`` was expected."""
    try:
        return float(token)
    except ValueError:
        raise MocapFormatError(path, line, f"{what} must be a number, got {token!r}") from None


def parse_floats(path: Path, line: int | None, tokens: Sequence[str], what: str) -> list[float]:
    """``[float(t) for t in tokens]``; on failure, name the first bad token."""
    try:
        return list(map(float, tokens))
    except ValueError:
        for k, tok in enumerate(tokens):
            parse_float(path, line, tok, f"{what} (value {k + 1} of {len(tokens)})")
        raise  # unreachable: parse_float raised for the bad token


def check_channel_names(path: Path, line: int | None, names: Iterable[str]) -> tuple[str, ...]:
    """Validate channel names read from a file; return them as a tuple.

    Raises
    ------
    MocapFormatError
        If a name is not ``joint.axis`` with an axis of
        :data:`~motiond.models.motion.CHANNEL_AXES`, or a name repeats.
    """
    names = tuple(names)
    seen: set[str] = set()
    for name in names:
        joint, sep, axis = name.rpartition(".")
        if not sep or not joint or axis not in CHANNEL_AXES:
            raise MocapFormatError(
                path,
                line,
                f"channel name {name!r} is not 'joint.axis' with axis one of "
                f"{', '.join(CHANNEL_AXES)} (e.g. 'rfemur.rx')",
            )
        if name in seen:
            raise MocapFormatError(
                path, line, f"channel {name!r} appears more than once; channel names must be unique"
            )
        seen.add(name)
    return names


def is_rotation_order(order: str) -> bool:
    """True if ``order`` is a non-empty string of distinct axes among x, y, z."""
    return 0 < len(order) <= 3 and len(set(order)) == len(order) and set(order) <= set("xyz")
