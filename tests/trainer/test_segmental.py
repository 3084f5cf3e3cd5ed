"""Continuous-stream scores on hand-made label sequences, and their properties."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from motiond.trainer.segmental import (
    NOTHING,
    Segment,
    change_latencies,
    edit_score,
    f1_score,
    frame_accuracy,
    pool,
    published_changes,
    score_stream,
    segment_counts,
    segments,
)


def seq(text: str) -> list[str]:
    """``"aab."`` -> ["a", "a", "b", NOTHING]: one character per step, ``.`` nothing."""
    return [NOTHING if c == "." else c for c in text]


def truth(text: str) -> list[str | None]:
    """One character per step, ``-`` unannotated."""
    return [None if c == "-" else c for c in text]


def test_segments_are_maximal_runs() -> None:
    assert segments([]) == []
    assert segments(seq("a")) == [Segment("a", 0, 1)]
    assert segments(seq("aabbba")) == [Segment("a", 0, 2), Segment("b", 2, 5), Segment("a", 5, 6)]


def test_empty_streams() -> None:
    assert frame_accuracy([], []) == (0, 0)
    assert segment_counts([], [], 0.5) == (0, 0, 0)
    assert math.isnan(f1_score(0, 0, 0))
    assert edit_score([], []) == 100.0
    assert change_latencies([], []) == ([], 0, set())
    s = score_stream([], [])
    assert math.isnan(s.frame_accuracy)
    assert math.isnan(s.macro_f1)
    assert math.isnan(s.spurious_per_minute(40.0))


def test_one_segment_published_after_a_delay() -> None:
    t, p = truth("aaaaaaaaaa"), seq("..aaaaaaaa")
    assert frame_accuracy(t, p) == (8, 10)
    # The steps before the first prediction are no predicted segment: IoU 0.8.
    assert segment_counts(t, p, 0.5) == (1, 0, 0)
    assert segment_counts(t, p, 0.9) == (0, 1, 1)
    assert edit_score(t, p) == 100.0
    s = score_stream(t, p)
    assert (s.changes, s.published_changes, s.spurious) == (0, 0, 0)
    assert s.segmental_f1(0.5) == 100.0
    assert s.macro_f1 == pytest.approx(2 * 0.8 / 1.8)


def test_all_wrong() -> None:
    t, p = truth("aaaabbbb"), seq("bbbbaaaa")
    assert frame_accuracy(t, p) == (0, 8)
    assert segment_counts(t, p, 0.1) == (0, 2, 2)
    assert edit_score(t, p) == 0.0  # two substitutions of two
    lat, misses, matched = change_latencies(t, p)
    assert (lat, misses, matched) == ([], 1, set())
    s = score_stream(t, p)
    assert (s.spurious, s.macro_f1) == (1, 0.0)


def test_a_change_caught_late_and_flicker() -> None:
    t = truth("aaaaabbbbbbbbbb")
    p = seq("aaaaaaabababbbb")
    # b is first published 2 steps after the change; its later flips are spurious.
    lat, misses, matched = change_latencies(t, p)
    assert (lat, misses) == ([2], 0)
    assert published_changes(p) == [7, 8, 9, 10, 11]
    assert matched == {7}
    s = score_stream(t, p)
    assert (s.changes, s.published_changes, s.spurious) == (1, 5, 4)
    assert s.spurious_per_minute(rate=1.0) == pytest.approx(60.0 * 4 / 15)
    assert segment_counts(t, p, 0.1) == (2, 4, 0)
    assert edit_score(t, p) == pytest.approx(100.0 * (1 - 4 / 6))


def test_latency_is_zero_when_the_new_label_is_already_out_and_a_miss_when_never() -> None:
    t = truth("aaaabbbbcccc")
    p = seq("aaabbbbbaaaa")
    lat, misses, matched = change_latencies(t, p)
    assert (lat, misses) == ([0], 1)  # b one step early; c never
    assert matched == {3}
    # The early change matches its true change; the return to a matches nothing.
    assert score_stream(t, p).spurious == 1


def test_one_published_change_matches_one_true_change() -> None:
    # a -> b (step 3), b -> c (6), c -> b (9): published b from step 4 to the end.
    t, p = truth("aaabbbcccbbb"), seq("aaaabbbbbbbb")
    lat, misses, matched = change_latencies(t, p)
    assert (lat, misses, matched) == ([1, 0], 1, {4})


def test_unannotated_steps_are_not_scored_and_do_not_split_a_segment() -> None:
    t = truth("aaa--aaabbb")
    p = seq("aaaxxaaabbb")
    assert frame_accuracy(t, p) == (9, 9)
    assert segment_counts(t, p, 0.5) == (2, 0, 0)
    assert edit_score(t, p) == 100.0
    s = score_stream(t, p)
    # a -> x and x -> a change the published label but no annotated segment begins there.
    assert (s.changes, s.spurious, s.latencies) == (1, 2, [0])


def test_each_true_segment_is_matched_once() -> None:
    t, p = truth("aaaaaaaaaa"), seq("aaaabaaaaa")
    # Two predicted a segments overlap the one true a; only the better one matches.
    assert segment_counts(t, p, 0.1) == (1, 2, 0)


def test_pooling_sums_counts_and_averages_edit() -> None:
    a = score_stream(truth("aabb"), seq("aabb"))
    b = score_stream(truth("aabb"), seq("bbbb"))
    both = pool([a, b])
    assert (both.correct, both.annotated, both.steps) == (6, 8, 8)
    assert both.segments[0.5] == [3, 0, 1]  # bbbb over bb: IoU 0.5
    assert both.segments[0.25] == [3, 0, 1]
    assert both.edit_score == pytest.approx((100.0 + 50.0) / 2)
    assert both.latencies == [0, 0]
    assert both.misses == 0


labels = st.text(alphabet="abc", min_size=0, max_size=40)


@given(labels)
def test_publishing_the_truth_scores_perfectly(text: str) -> None:
    s = score_stream(truth(text), seq(text))
    if text:
        assert s.frame_accuracy == 1.0
        assert s.macro_f1 == 1.0
        assert all(s.segmental_f1(tau) == 100.0 for tau in (0.1, 0.25, 0.5))
    assert s.edit_score == 100.0
    assert s.spurious == 0
    assert s.misses == 0
    assert s.latencies == [0] * s.changes


@given(st.data())
def test_scores_stay_in_range_and_counts_add_up(data: st.DataObject) -> None:
    text = data.draw(labels)
    pub = data.draw(st.text(alphabet="abcx.", min_size=len(text), max_size=len(text)))
    t, p = truth(text), seq(pub)
    s = score_stream(t, p)
    assert 0 <= s.correct <= s.annotated == len(text)
    assert 0.0 <= s.edit_score <= 100.0
    n_true = len(segments(text))
    for tau in (0.1, 0.25, 0.5):
        tp, fp, fn = s.segments[tau]
        assert tp + fn == n_true
        assert tp + fp == len([g for g in segments(p) if g.label != NOTHING])
    # A stricter threshold never finds more.
    assert s.segments[0.5][0] <= s.segments[0.25][0] <= s.segments[0.1][0]
    assert 0 <= s.spurious <= s.published_changes
    assert (
        s.changes
        == len(s.latencies) + s.misses
        == max(n_true - 1, 0)
        - sum(
            1
            for x, y in zip(segments(text), segments(text)[1:], strict=False)
            if x.label == y.label
        )
    )
    assert all(lat >= 0 for lat in s.latencies)


@given(st.data())
def test_a_late_label_costs_latency_step_for_step(data: st.DataObject) -> None:
    first, second = data.draw(st.integers(1, 20)), data.draw(st.integers(1, 20))
    delay = data.draw(st.integers(0, second - 1))
    t = truth("a" * first + "b" * second)
    p = seq("a" * (first + delay) + "b" * (second - delay))
    lat, misses, _ = change_latencies(t, p)
    assert (lat, misses) == ([delay], 0)
    assert score_stream(t, p).spurious == 0
    assert frame_accuracy(t, p) == (first + second - delay, first + second)
