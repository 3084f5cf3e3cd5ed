"""Runs of equal slots and each row's rank in its slot."""

from __future__ import annotations

import numpy as np

from motiond.models.slots import occurrence_rank, slot_runs


def test_occurrence_rank() -> None:
    np.testing.assert_array_equal(occurrence_rank(np.array([3, 1, 3, 3, 1, 7])), [0, 0, 1, 2, 1, 0])
    assert occurrence_rank(np.zeros(0, dtype=int)).size == 0
    starts, counts, slots = slot_runs(np.array([1, 1, 3, 3, 3, 7]))
    assert (starts.tolist(), counts.tolist(), slots.tolist()) == ([0, 2, 5], [2, 3, 1], [1, 3, 7])
