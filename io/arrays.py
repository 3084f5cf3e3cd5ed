"""Motions as plain arrays: CSV text, NumPy ``.npz`` archives and ``.npy`` arrays.

CSV layout
----------
::

    # motiond motion
    # frame_rate: 120.0
    # up_axis: y
    # length_unit_m: 0.05644444444444444
    # rotation_order: root xyz
    # rotation_order: lfemur xyz
    time,root.tx,root.ty,...
    0.0,1.22935,17.2598,...

* Leading lines starting with ``#`` are comments. Those of the form
  ``# key: value`` with a key below are metadata; other comments (and
  unknown keys) are ignored:

  ``frame_rate``
      frames per second;
  ``up_axis``
      ``x``, ``y`` or ``z``;
  ``length_unit_m``
      metres per length unit of the translation channels;
  ``rotation_order``
      ``<joint> <order>``, one line per joint (e.g. ``rfemur xyz``).

* Then a header of channel names (``joint.axis``), comma-separated, then one
  comma-separated row per frame. Blank lines are skipped.
* An optional first column named ``time`` (seconds) is not a channel; when
  no frame rate is given otherwise, the rate is ``1 / step`` of that column,
  whose steps must be uniform within 1e-6 relative.
* Frame rate: the ``frame_rate=`` argument, else ``# frame_rate:``, else the
  ``time`` column, else an error.

NPZ layout
----------
Arrays ``frames`` (T, D) float, ``channels`` (D,) str, ``frame_rate``
scalar; optionally ``rotation_orders`` (a JSON object as a 0-d str array),
``up_axis`` (0-d str) and ``length_unit_m`` (scalar). Files are always read
with ``allow_pickle=False``.

NPY layout
----------
Either a structured array of shape (T,) whose field names are the channel
names and whose fields are numbers, or a plain (T, D) numeric array with
the names passed as ``channels=``. A ``.npy`` carries no frame rate: pass
``frame_rate=``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from motiond.errors import MocapFormatError, SpecError
from motiond.io._textio import (
    check_channel_names,
    is_rotation_order,
    parse_float,
    read_lines,
)
from motiond.models.motion import Motion

__all__ = ["read_csv", "read_npy", "read_npz", "write_csv", "write_npz"]

#: Relative tolerance on the steps of a CSV ``time`` column.
TIME_STEP_RTOL = 1e-6


def _check_rate(frame_rate: float | None) -> float | None:
    if frame_rate is not None and not (math.isfinite(frame_rate) and frame_rate > 0):
        raise SpecError(
            f"frame_rate must be a positive number of frames per second, got {frame_rate}"
        )
    return frame_rate


# --------------------------------------------------------------------------- CSV


def _read_metadata(path: Path, lines: list[str]) -> tuple[int, dict[str, Any]]:
    """Metadata of the leading comment lines, and the index of the first other line."""
    meta: dict[str, Any] = {"rotation_orders": {}}
    i = 0
    while i < len(lines) and (not lines[i].strip() or lines[i].lstrip().startswith("#")):
        text = lines[i].lstrip()[1:].strip() if lines[i].strip() else ""
        key, sep, value = text.partition(":")
        key, value, line = key.strip().lower(), value.strip(), i + 1
        i += 1
        if not sep:
            continue
        if key == "frame_rate":
            rate = parse_float(path, line, value, "'# frame_rate:'")
            if not (math.isfinite(rate) and rate > 0):
                raise MocapFormatError(
                    path, line, f"'# frame_rate:' must be positive frames per second, got {value!r}"
                )
            meta["frame_rate"] = rate
        elif key == "up_axis":
            if value not in ("x", "y", "z"):
                raise MocapFormatError(path, line, f"'# up_axis:' must be x, y or z, got {value!r}")
            meta["up_axis"] = value
        elif key == "length_unit_m":
            unit = parse_float(path, line, value, "'# length_unit_m:'")
            if not (math.isfinite(unit) and unit > 0):
                raise MocapFormatError(
                    path, line, f"'# length_unit_m:' must be a positive number, got {value!r}"
                )
            meta["length_unit_m"] = unit
        elif key == "rotation_order":
            joint, _, order = value.rpartition(" ")
            joint = joint.strip()
            if not joint or not is_rotation_order(order):
                raise MocapFormatError(
                    path,
                    line,
                    "expected '# rotation_order: <joint> <order>' with order made of distinct "
                    f"x, y, z (e.g. 'rfemur xyz'), got {value!r}",
                )
            meta["rotation_orders"][joint] = order
    return i, meta


def _uniform_rate(path: Path, times: NDArray[np.float64], row_lines: list[int]) -> float:
    """Frame rate from a ``time`` column; every step must match within TIME_STEP_RTOL."""
    how = "give the rate with frame_rate= or a '# frame_rate: N' line"
    if times.size < 2:
        raise MocapFormatError(
            path, None, f"a time column needs two or more rows to give a frame rate; {how}"
        )
    step = (times[-1] - times[0]) / (times.size - 1)
    if not (math.isfinite(step) and step > 0):
        raise MocapFormatError(
            path,
            row_lines[0],
            f"the time column must increase, got {times[0]} ... {times[-1]}; {how}",
        )
    off = np.abs(np.diff(times) - step) > TIME_STEP_RTOL * step
    if off.any():
        k = int(np.argmax(off))
        raise MocapFormatError(
            path,
            row_lines[k + 1],
            f"time column is not uniform: step {times[k + 1] - times[k]!r} s here but "
            f"{step!r} s on average (tolerance {TIME_STEP_RTOL:g} relative); {how}",
        )
    return 1.0 / float(step)


def read_csv(path: str | Path, *, frame_rate: float | None = None) -> Motion:
    """Read a motion from CSV (layout in the module docstring).

    Parameters
    ----------
    path : str or Path
        The ``.csv`` file.
    frame_rate : float, optional
        Frames per second; overrides the file's ``# frame_rate:`` and ``time`` column.

    Returns
    -------
    Motion
        ``frames`` (T, D) float array, one column per header name (without ``time``).

    Raises
    ------
    MocapFormatError
        With the line: an empty file, a bad header (duplicate or malformed
        names), a row with the wrong number of values or a non-numeric
        value, bad metadata, a non-uniform ``time`` column, or no way to
        tell the frame rate.
    """
    path = Path(path)
    _check_rate(frame_rate)
    lines = read_lines(path)
    start, meta = _read_metadata(path, lines)
    if start >= len(lines):
        raise MocapFormatError(
            path, None, "empty file: expected a header line of channel names (e.g. root.tx,root.ty)"
        )
    header_line = start + 1
    header = [h.strip() for h in next(csv.reader([lines[start]]))]
    has_time = bool(header) and header[0].lower() == "time"
    channels = check_channel_names(path, header_line, header[1:] if has_time else header)
    width = len(header)
    rows: list[list[float]] = []
    row_lines: list[int] = []
    reader = csv.reader(lines[start + 1 :])
    for fields in reader:
        line = header_line + reader.line_num
        if not fields or (len(fields) == 1 and not fields[0].strip()):
            continue
        if len(fields) != width:
            raise MocapFormatError(
                path,
                line,
                f"expected {width} comma-separated values (one per header column), "
                f"got {len(fields)}",
            )
        try:
            rows.append(list(map(float, fields)))
        except ValueError:
            for name, field in zip(header, fields, strict=True):
                parse_float(path, line, field, f"column {name!r}")
            raise
        row_lines.append(line)
    data = np.array(rows, dtype=np.float64).reshape(len(rows), width)
    rate = frame_rate if frame_rate is not None else meta.get("frame_rate")
    if rate is None and has_time:
        rate = _uniform_rate(path, data[:, 0], row_lines)
    if rate is None:
        raise MocapFormatError(
            path,
            None,
            "no frame rate: pass frame_rate=, or add a '# frame_rate: 120' line before the "
            "header, or a first column 'time' in seconds",
        )
    return Motion(
        frames=data[:, 1:] if has_time else data,
        channels=channels,
        frame_rate=rate,
        source=str(path),
        rotation_orders=meta["rotation_orders"],
        length_unit_m=meta.get("length_unit_m"),
        up_axis=meta.get("up_axis", "y"),
    )


def _check_joint_names(motion: Motion) -> None:
    for joint in motion.rotation_orders:
        if not joint or any(c.isspace() for c in joint):
            raise SpecError(
                f"{motion.source}: joint {joint!r} cannot be written to '# rotation_order:' "
                "(names must not contain whitespace)"
            )


def write_csv(path: str | Path, motion: Motion, *, time_column: bool = False) -> None:
    """Write a motion as CSV that :func:`read_csv` reads back bit for bit.

    Parameters
    ----------
    path : str or Path
        Where to write.
    motion : Motion
        ``frames`` (T, D) float array and its metadata.
    time_column : bool
        Also write a first ``time`` column (``frame / frame_rate`` seconds),
        for tools that want one; the reader still takes the rate from the
        ``# frame_rate:`` line.

    Notes
    -----
    Values are written with ``repr``, the shortest text that parses back to
    the same float.
    """
    _check_joint_names(motion)
    buf = io.StringIO()
    buf.write("# motiond motion\n")
    buf.write(f"# frame_rate: {motion.frame_rate!r}\n")
    buf.write(f"# up_axis: {motion.up_axis}\n")
    if motion.length_unit_m is not None:
        buf.write(f"# length_unit_m: {float(motion.length_unit_m)!r}\n")
    for joint, order in motion.rotation_orders.items():
        buf.write(f"# rotation_order: {joint} {order}\n")
    header = ["time", *motion.channels] if time_column else list(motion.channels)
    csv.writer(buf, lineterminator="\n").writerow(header)
    frames = motion.frames
    if time_column:
        times = np.arange(motion.n_frames, dtype=np.float64) / motion.frame_rate
        frames = np.column_stack([times, frames])
    for row in frames.tolist():
        buf.write(",".join(map(repr, row)))
        buf.write("\n")
    Path(path).write_text(buf.getvalue(), encoding="utf-8")


# --------------------------------------------------------------------------- NPY / NPZ


def _numeric_frames(path: Path, array: NDArray[Any], what: str) -> NDArray[np.float64]:
    if array.dtype.kind not in "fiu":
        raise MocapFormatError(
            path, None, f"{what} must hold real numbers (float or int), got dtype {array.dtype}"
        )
    return np.asarray(array, dtype=np.float64)


def _load(path: Path) -> Any:
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise MocapFormatError(
            path, None, f"not a NumPy file numpy can read without pickle: {err}"
        ) from None


def read_npz(path: str | Path, *, frame_rate: float | None = None) -> Motion:
    """Read a motion from a ``.npz`` archive (layout in the module docstring).

    Parameters
    ----------
    path : str or Path
        The ``.npz`` file.
    frame_rate : float, optional
        Frames per second; overrides the stored ``frame_rate``.

    Returns
    -------
    Motion
        ``frames`` (T, D) float array.

    Raises
    ------
    MocapFormatError
        If an array is missing or of the wrong shape or type.
    """
    path = Path(path)
    _check_rate(frame_rate)
    archive = _load(path)
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise MocapFormatError(path, None, "expected a .npz archive (np.savez), got a single array")
    with archive:
        try:
            arrays = {key: archive[key] for key in archive.files}
        except ValueError as err:
            raise MocapFormatError(
                path, None, f"an array in the archive needs pickle, which is refused: {err}"
            ) from None
    missing = [k for k in ("frames", "channels") if k not in arrays]
    if missing:
        raise MocapFormatError(
            path,
            None,
            f"missing arrays {missing}: expected 'frames' (T, D) and 'channels' (D,) "
            f"(found {sorted(arrays)}); write it with write_npz",
        )
    frames = _numeric_frames(path, arrays["frames"], "'frames'")
    if frames.ndim != 2:
        raise MocapFormatError(
            path, None, f"'frames' must be a 2-D (T, D) array, got shape {frames.shape}"
        )
    names = arrays["channels"]
    if names.dtype.kind != "U" or names.ndim != 1:
        raise MocapFormatError(
            path,
            None,
            f"'channels' must be a 1-D str array, got dtype {names.dtype} shape {names.shape}",
        )
    channels = check_channel_names(path, None, names.tolist())
    if len(channels) != frames.shape[1]:
        raise MocapFormatError(
            path,
            None,
            f"'frames' has {frames.shape[1]} columns but 'channels' has {len(channels)} names",
        )
    rate = frame_rate
    if rate is None:
        if "frame_rate" not in arrays:
            raise MocapFormatError(
                path, None, "no 'frame_rate' array; pass frame_rate= (frames per second)"
            )
        rate = _scalar(path, arrays["frame_rate"], "frame_rate")
        if not (math.isfinite(rate) and rate > 0):
            raise MocapFormatError(path, None, f"'frame_rate' must be positive, got {rate}")
    orders: dict[str, str] = {}
    if "rotation_orders" in arrays:
        orders = _rotation_orders(path, arrays["rotation_orders"])
    up_axis = "y"
    if "up_axis" in arrays:
        up = arrays["up_axis"]
        if up.dtype.kind != "U" or up.ndim != 0 or str(up) not in ("x", "y", "z"):
            raise MocapFormatError(path, None, f"'up_axis' must be 'x', 'y' or 'z', got {up!r}")
        up_axis = str(up)
    unit = (
        _scalar(path, arrays["length_unit_m"], "length_unit_m")
        if "length_unit_m" in arrays
        else None
    )
    return Motion(
        frames=frames,
        channels=channels,
        frame_rate=rate,
        source=str(path),
        rotation_orders=orders,
        length_unit_m=unit,
        up_axis=up_axis,
    )


def _scalar(path: Path, value: NDArray[Any], name: str) -> float:
    if value.ndim != 0 or value.dtype.kind not in "fiu":
        raise MocapFormatError(
            path, None, f"{name!r} must be a number (0-d array), got {value.dtype} {value.shape}"
        )
    return float(value)


def _rotation_orders(path: Path, value: NDArray[Any]) -> dict[str, str]:
    bad = MocapFormatError(
        path,
        None,
        "'rotation_orders' must be a 0-d str array holding a JSON object "
        'joint -> order, e.g. \'{"rfemur": "xyz"}\'',
    )
    if value.dtype.kind != "U" or value.ndim != 0:
        raise bad
    try:
        orders = json.loads(str(value))
    except json.JSONDecodeError:
        raise bad from None
    if not isinstance(orders, dict) or not all(
        isinstance(k, str) and isinstance(v, str) and is_rotation_order(v)
        for k, v in orders.items()
    ):
        raise bad
    return orders


def write_npz(path: str | Path, motion: Motion) -> None:
    """Write a motion as a ``.npz`` archive that :func:`read_npz` reads back exactly.

    Parameters
    ----------
    path : str or Path
        Where to write (used as given; no suffix is appended).
    motion : Motion
        ``frames`` (T, D) float array and its metadata.
    """
    arrays: dict[str, NDArray[Any]] = {
        "frames": np.asarray(motion.frames, dtype=np.float64),
        "channels": np.array(motion.channels, dtype=np.str_).reshape(len(motion.channels)),
        "frame_rate": np.array(motion.frame_rate, dtype=np.float64),
        "rotation_orders": np.array(json.dumps(dict(motion.rotation_orders)), dtype=np.str_),
        "up_axis": np.array(motion.up_axis, dtype=np.str_),
    }
    if motion.length_unit_m is not None:
        arrays["length_unit_m"] = np.array(motion.length_unit_m, dtype=np.float64)
    with Path(path).open("wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]


def read_npy(
    path: str | Path,
    *,
    frame_rate: float | None = None,
    channels: Sequence[str] | None = None,
    rotation_orders: Mapping[str, str] | None = None,
) -> Motion:
    """Read a motion from a ``.npy`` array (layout in the module docstring).

    Parameters
    ----------
    path : str or Path
        The ``.npy`` file.
    frame_rate : float
        Frames per second; required (a ``.npy`` does not store it).
    channels : sequence of D str, optional
        Channel names of a plain (T, D) array; required for one. For a
        structured array, if given, it must equal the field names.
    rotation_orders : mapping joint -> str, optional
        Passed to the Motion.

    Returns
    -------
    Motion
        ``frames`` (T, D) float array.

    Raises
    ------
    MocapFormatError
        If the array is not (T,) structured or (T, D) numeric (a 1-D plain
        array, say), or ``frame_rate=`` / ``channels=`` is needed and missing.
    SpecError
        If ``channels`` does not fit the array.
    """
    path = Path(path)
    _check_rate(frame_rate)
    array = _load(path)
    if not isinstance(array, np.ndarray):
        raise MocapFormatError(path, None, "expected a single .npy array, got a .npz archive")
    fields = array.dtype.names
    if fields is not None:
        if array.ndim != 1:
            raise MocapFormatError(
                path,
                None,
                f"a structured array must be 1-D (one record per frame), got shape {array.shape}",
            )
        for name in fields:
            sub = array.dtype[name]
            if sub.shape != () or sub.kind not in "fiu":
                raise MocapFormatError(
                    path, None, f"field {name!r} must be a single number per frame, got {sub}"
                )
        names = check_channel_names(path, None, fields)
        if channels is not None and tuple(channels) != names:
            raise SpecError(
                f"{path}: channels= {list(channels)} differs from the array's field names "
                f"{list(names)}; leave channels= out for a structured array"
            )
        frames = np.zeros((array.shape[0], len(names)), dtype=np.float64)
        for k, name in enumerate(names):
            frames[:, k] = array[name]
    else:
        if array.ndim != 2:
            raise MocapFormatError(
                path,
                None,
                f"expected a 2-D (T, D) array or a structured array, got shape {array.shape}; "
                "reshape a single channel to (T, 1)",
            )
        frames = _numeric_frames(path, array, "the array")
        if channels is None:
            raise MocapFormatError(
                path,
                None,
                f"a plain (T, D) array has no channel names: pass channels= with {array.shape[1]} "
                "names such as 'root.tx'",
            )
        names = tuple(channels)  # Motion raises SpecError for bad or too few/many names
    if frame_rate is None:
        raise MocapFormatError(
            path, None, "a .npy array carries no frame rate: pass frame_rate= (frames per second)"
        )
    return Motion(
        frames=frames,
        channels=names,
        frame_rate=frame_rate,
        source=str(path),
        rotation_orders=dict(rotation_orders or {}),
    )
