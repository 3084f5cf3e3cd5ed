"""Rows of many streams in one array: runs of equal slots, and each row's rank in its slot.

The streaming stages (:class:`~motiond.models.multistream.MultiStreamPreprocessor`,
:class:`~motiond.models.recognition.WindowAccumulator`) take the rows of many
streams, each stream in an integer slot, in one array and work on them
slot-major; these are the index computations they share. Shape letters: B
rows, U distinct slots.
"""

from __future__ import annotations

import numpy as np

from motiond.types import IntArray

__all__ = ["occurrence_rank", "slot_runs"]


def slot_runs(sorted_slots: IntArray) -> tuple[IntArray, IntArray, IntArray]:
    """Runs of equal values in a sorted array.

    Parameters
    ----------
    sorted_slots : (B,) int array, B >= 1
        Non-decreasing.

    Returns
    -------
    starts, counts : (U,) int arrays
        First row and length of each run.
    slots : (U,) int array
        The value of each run.
    """
    b = sorted_slots.shape[0]
    new = np.empty(b, dtype=bool)
    new[0] = True
    np.not_equal(sorted_slots[1:], sorted_slots[:-1], out=new[1:])
    starts = np.flatnonzero(new)
    counts = np.diff(starts, append=b)
    slots: IntArray = sorted_slots[starts]
    return starts, counts, slots


def occurrence_rank(s: IntArray) -> IntArray:
    """For each row of ``s`` (B,) int, how many earlier rows have the same value."""
    if s.size == 0:
        return np.zeros(0, dtype=np.intp)
    order = np.argsort(s, kind="stable")
    starts, counts, _ = slot_runs(s[order])
    rank = np.empty(s.size, dtype=np.intp)
    rank[order] = np.arange(s.size) - np.repeat(starts, counts)
    return rank
