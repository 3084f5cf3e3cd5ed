"""One entry point for every motion file motiond reads: :func:`load_motion`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from motiond.errors import MocapFormatError, SpecError
from motiond.io.arrays import read_csv, read_npy, read_npz
from motiond.io.asfamc import Skeleton, load_amc
from motiond.io.bvh import read_bvh
from motiond.models.motion import Motion

__all__ = ["SUPPORTED_SUFFIXES", "load_motion"]

#: File suffixes :func:`load_motion` understands (compared case-insensitively).
SUPPORTED_SUFFIXES = (".amc", ".bvh", ".csv", ".npy", ".npz")

#: Frame rate of AMC files, which do not record one (the CMU database's rate).
AMC_DEFAULT_FRAME_RATE = 120.0


def load_motion(
    path: str | Path,
    *,
    skeleton: Skeleton | str | Path | None = None,
    frame_rate: float | None = None,
    channels: Sequence[str] | None = None,
) -> Motion:
    """Read a motion file, choosing the reader by suffix.

    Parameters
    ----------
    path : str or Path
        A ``.amc``, ``.bvh``, ``.csv``, ``.npy`` or ``.npz`` file (any case).
    skeleton : Skeleton, path or None
        AMC only: the skeleton or its ``.asf`` file; by default the ASF
        beside the AMC (see :func:`~motiond.io.asfamc.find_asf`).
    frame_rate : float, optional
        Frames per second. Overrides what the file says; needed for
        ``.npy`` and for CSV without rate information; AMC defaults to 120.
    channels : sequence of D str, optional
        ``.npy`` only: channel names of a plain (T, D) array.

    Returns
    -------
    Motion
        ``frames`` (T, D) float array with named channels.

    Raises
    ------
    MocapFormatError
        For an unsupported suffix or a malformed file.
    SpecError
        If ``skeleton`` or ``channels`` is given for a format that does not use it.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise MocapFormatError(
            path,
            None,
            f"unsupported file type {path.suffix or '(no suffix)'!r}: expected one of "
            f"{', '.join(SUPPORTED_SUFFIXES)}",
        )
    if skeleton is not None and suffix != ".amc":
        raise SpecError(f"{path}: skeleton= applies to .amc files only, not {suffix}")
    if channels is not None and suffix != ".npy":
        raise SpecError(
            f"{path}: channels= applies to plain .npy arrays only; "
            f"{suffix} files name their own channels"
        )
    if suffix == ".amc":
        rate = AMC_DEFAULT_FRAME_RATE if frame_rate is None else frame_rate
        return load_amc(path, skeleton, rate)
    if suffix == ".bvh":
        motion = read_bvh(path)
        return motion if frame_rate is None else motion.replace(frame_rate=frame_rate)
    if suffix == ".csv":
        return read_csv(path, frame_rate=frame_rate)
    if suffix == ".npz":
        return read_npz(path, frame_rate=frame_rate)
    return read_npy(path, frame_rate=frame_rate, channels=channels)
