"""Segment selection for per-class GPDM training: budget, trial boundaries, coverage, rule."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motiond.errors import ConfigError, SpecError
from motiond.trainer.segments import (
    Segment,
    held_out_masks,
    segment_frames_total,
    select_segments,
    take_segments,
)

lengths_st = st.lists(st.integers(0, 900), min_size=1, max_size=16).filter(lambda ls: max(ls) >= 3)


def _check_valid(lengths: list[int], segs: tuple[Segment, ...]) -> None:
    """Segments are sorted, non-empty, inside their trial and disjoint."""
    assert list(segs) == sorted(segs)
    for s in segs:
        assert 0 <= s.trial < len(lengths)
        assert 0 <= s.start < s.stop <= lengths[s.trial]
    for a, b in itertools.pairwise(segs):
        if a.trial == b.trial:
            assert a.stop < b.start  # disjoint, and touching windows were merged


@settings(max_examples=300, deadline=None)
@given(lengths=lengths_st, budget=st.integers(60, 3000), seed=st.integers(0, 2**16))
def test_budget_boundaries_and_coverage(lengths: list[int], budget: int, seed: int) -> None:
    segs = select_segments(lengths, budget, seed=seed)
    _check_valid(lengths, segs)
    assert segment_frames_total(segs) <= budget
    usable = {i for i, t in enumerate(lengths) if t >= 3}
    assert {s.trial for s in segs} <= usable
    if budget >= 40 * len(usable):
        # Room for one minimum-length window per trial: every trial is represented.
        assert {s.trial for s in segs} == usable
    assert select_segments(lengths, budget, seed=seed) == segs


@settings(max_examples=100, deadline=None)
@given(lengths=lengths_st, extra=st.integers(0, 500))
def test_short_classes_keep_every_frame(lengths: list[int], extra: int) -> None:
    usable = [(i, t) for i, t in enumerate(lengths) if t >= 3]
    budget = max(1, sum(t for _, t in usable) + extra)
    segs = select_segments(lengths, budget, seed=7)
    assert segs == tuple(Segment(i, 0, t) for i, t in usable)


def test_segments_are_contiguous_runs_of_the_original_frames() -> None:
    lengths = [700, 130, 1500, 55, 2]
    # Each frame holds its (trial, frame index), so any reordering or gap shows.
    trials = [
        np.stack([np.full(t, i), np.arange(t)], axis=1).astype(float) for i, t in enumerate(lengths)
    ]
    segs = select_segments(lengths, 500, seed=3)
    parts = take_segments(trials, segs)
    assert len(parts) == len(segs)
    for s, part in zip(segs, parts, strict=True):
        assert part.shape == (s.n_frames, 2)
        assert np.all(part[:, 0] == s.trial)
        np.testing.assert_array_equal(part[:, 1], np.arange(s.start, s.stop))
        assert part.flags.c_contiguous
    assert 4 not in {s.trial for s in segs}  # 2 frames cannot be a sequence


def test_windows_are_spread_evenly_in_time() -> None:
    # One 1200-frame trial, room for 5 windows of 60: one in each fifth of the trial.
    starts = set()
    for seed in range(20):
        segs = select_segments([1200], 300, seed=seed)
        assert [s.n_frames for s in segs] == [60] * 5
        assert [s.start * 5 // 1200 for s in segs] == [0, 1, 2, 3, 4]
        starts.add(tuple(s.start for s in segs))
    # 1200 = 20 x 60 leaves no grid offset: only the seeded phase within the fifths varies.
    assert len(starts) > 1


def test_windows_follow_trial_duration() -> None:
    # 10 and 30 windows of 60 frames, room for 8: D'Hondt gives 2 and 6.
    segs = select_segments([600, 1800], 480, seed=0)
    counts = [sum(s.n_frames for s in segs if s.trial == i) // 60 for i in (0, 1)]
    assert counts == [2, 6]


def test_windows_shrink_so_that_every_trial_is_covered() -> None:
    # 14 trials at 60 frames would need 840; 600 // 14 = 42-frame windows fit all.
    segs = select_segments([200] * 14, 600, seed=1)
    assert {s.trial for s in segs} == set(range(14))
    assert {s.n_frames for s in segs} == {42}
    # ...but never below min_segment_frames: then only some trials fit.
    segs = select_segments([200] * 14, 300, seed=1)
    assert {s.n_frames for s in segs} == {40}
    assert len({s.trial for s in segs}) == 7


def test_adjacent_windows_merge_into_one_segment() -> None:
    # 235 frames, room for 230: all three windows of the 185-frame trial (and the
    # 50-frame trial whole) are chosen, and the three form one 180-frame segment.
    segs = select_segments([185, 50], 230, seed=0)
    assert [(s.trial, s.n_frames) for s in segs] == [(0, 180), (1, 50)]


def test_seed_changes_the_choice_and_is_reproducible() -> None:
    lengths = [1734, 439, 820, 1087, 491, 717]
    choices = {select_segments(lengths, 400, seed=s) for s in range(5)}
    assert len(choices) > 1
    assert select_segments(lengths, 400, seed=2) == select_segments(list(lengths), 400, seed=2)


def test_subject_coverage_spreads_the_budget_over_people() -> None:
    # Subject a has 20 trials, b one, c two; room for five 40-frame windows.
    lengths = [200] * 23
    groups = ["a"] * 20 + ["b"] + ["c"] * 2
    missed_b = 0
    for seed in range(40):
        segs = select_segments(lengths, 200, seed=seed, groups=groups)
        _check_valid(lengths, segs)
        trials = {s.trial for s in segs}
        per = {g: sum(groups[i] == g for i in trials) for g in "abc"}
        # Round the people: a, b, c, then a and c again.
        assert per == {"a": 2, "b": 1, "c": 2}
        assert segment_frames_total(segs) == 200
        missed_b += 20 not in {s.trial for s in select_segments(lengths, 200, seed=seed)}
    # Trials in a seeded order leave the one-trial subject out for most seeds.
    assert missed_b > 20


@settings(max_examples=200, deadline=None)
@given(
    lengths=lengths_st,
    budget=st.integers(60, 3000),
    seed=st.integers(0, 2**16),
    names=st.lists(st.sampled_from("abcd"), min_size=16, max_size=16),
)
def test_subject_coverage_covers_every_subject_the_budget_allows(
    lengths: list[int], budget: int, seed: int, names: list[str]
) -> None:
    groups = names[: len(lengths)]
    segs = select_segments(lengths, budget, seed=seed, groups=groups)
    _check_valid(lengths, segs)
    assert segment_frames_total(segs) <= budget
    usable = {i for i, t in enumerate(lengths) if t >= 3}
    people = {groups[i] for i in usable}
    if budget >= 60 * len(people):
        # A window is at most 60 frames: one per person fits first.
        assert {groups[s.trial] for s in segs} == people
    if budget >= 40 * len(usable):
        assert {s.trial for s in segs} == usable
    assert select_segments(lengths, budget, seed=seed, groups=groups) == segs


def test_held_out_masks_are_the_complement() -> None:
    lengths = [300, 90, 1000]
    segs = select_segments(lengths, 250, seed=5)
    masks = held_out_masks(lengths, segs)
    assert [m.shape for m in masks] == [(t,) for t in lengths]
    assert sum(int((~m).sum()) for m in masks) == segment_frames_total(segs)
    for s in segs:
        assert not masks[s.trial][s.start : s.stop].any()


def test_errors_say_what_is_wrong() -> None:
    with pytest.raises(ConfigError, match="max_frames must be an integer >= 1"):
        select_segments([100], 0)
    with pytest.raises(ConfigError, match="leaves no room for one segment"):
        select_segments([500], 30)
    with pytest.raises(ConfigError, match="must not exceed segment_frames"):
        select_segments([500], 300, segment_frames=30, min_segment_frames=40)
    with pytest.raises(SpecError, match="no trial has the 3 frames"):
        select_segments([2, 1], 100)
    with pytest.raises(SpecError, match="integers >= 0"):
        select_segments([10, -1], 100)
    with pytest.raises(SpecError, match="one group per trial: 2 trials, 1 groups"):
        select_segments([100, 100], 100, groups=["a"])
    with pytest.raises(SpecError, match="is not a non-empty run within trial 0"):
        take_segments([np.zeros((10, 2))], [Segment(0, 5, 11)])
    with pytest.raises(SpecError, match="names trial 3"):
        held_out_masks([10], [Segment(3, 0, 5)])
