"""The published-label rules: streaming equals batch, references, and the unknown state."""

from __future__ import annotations

import itertools
import math
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from motiond.errors import SpecError
from motiond.models.decoding import (
    REJECTION_EPSILON,
    ForwardRule,
    HysteresisRule,
    MajorityRule,
    OnsetRule,
    decode,
    distance_log_scores,
    forward_batch,
    hysteresis_batch,
    majority_batch,
    onset_index,
    rule_from_dict,
    window_log_scores,
    with_unknown,
)

# Scores on a coarse grid: ties happen, as they do between equal counts.
scores_st = st.integers(1, 4).flatmap(
    lambda s: st.integers(0, 25).flatmap(
        lambda t: arrays(np.float64, (t, s), elements=st.integers(-6, 0).map(float))
    )
)


def test_distances_become_log_probabilities_with_the_nearest_class_first() -> None:
    d = np.array([[1.0, 3.0, 2.0], [0.5, 0.5, 4.0]])
    s = distance_log_scores(d)
    np.testing.assert_allclose(np.exp(s).sum(axis=1), 1.0)
    assert list(np.argmax(s, axis=1)) == [0, 0]
    # One unit of distance is one unit of log-score (temperature 1).
    np.testing.assert_allclose(s[0, 0] - s[0, 2], 1.0)
    # Temperature 2: half the log-score per unit of distance.
    np.testing.assert_allclose(np.diff(distance_log_scores(d, 2.0)[0]), np.diff(s[0]) / 2)
    with pytest.raises(SpecError, match="temperature"):
        distance_log_scores(d, 0.0)
    with pytest.raises(SpecError, match=r"\(n, C\)"):
        distance_log_scores(np.zeros(3))


def test_a_rejected_window_is_unknown_and_an_accepted_one_its_nearest_class() -> None:
    d = np.array([[1.0, 3.0], [1.0, 3.0], [9.0, 2.0]])
    s = window_log_scores(d, [False, True, False])
    assert s.shape == (3, 3)
    np.testing.assert_allclose(np.exp(s).sum(axis=1), 1.0)
    assert list(np.argmax(s, axis=1)) == [0, 2, 1]
    assert s[0, 2] == pytest.approx(math.log(REJECTION_EPSILON))
    assert s[1, 2] == pytest.approx(math.log1p(-REJECTION_EPSILON))
    # The argmax is the window's own label for any number of classes below 99.
    many = np.full((1, 98), 5.0)
    many[0, 7] = 4.0
    assert int(np.argmax(window_log_scores(many, [False]))) == 7
    with pytest.raises(SpecError, match="rejected"):
        with_unknown(np.zeros((2, 3)), [True])


def _reference_majority(labels: list[int], k: int) -> list[int]:
    out: list[int] = []
    for i in range(len(labels)):
        recent = labels[max(0, i - k + 1) : i + 1]
        counts = Counter(recent)
        best = max(counts.values())
        if out and counts[out[-1]] == best:
            out.append(out[-1])
        else:
            out.append(next(lab for lab in reversed(recent) if counts[lab] == best))
    return out


@settings(max_examples=150, deadline=None)
@given(scores_st, st.integers(1, 6))
def test_majority_streaming_equals_batch_and_the_reference(scores: np.ndarray, k: int) -> None:
    streamed = decode(MajorityRule(k), scores)
    batch = majority_batch(scores[None], k)[0]
    np.testing.assert_array_equal(streamed, batch)
    assert list(streamed) == _reference_majority(list(np.argmax(scores, axis=1)), k)


@settings(max_examples=150, deadline=None)
@given(scores_st, st.sampled_from([0.0, 0.5, 1.0, 2.0]), st.integers(1, 4))
def test_hysteresis_streaming_equals_batch(scores: np.ndarray, margin: float, k: int) -> None:
    streamed = decode(HysteresisRule(margin, k), scores)
    np.testing.assert_array_equal(streamed, hysteresis_batch(scores[None], margin, k)[0])
    if len(scores):
        assert streamed[0] == int(np.argmax(scores[0]))
    # The published label never changes without k windows of a lead.
    for i in range(1, len(streamed)):
        if streamed[i] != streamed[i - 1]:
            window = scores[i - k + 1 : i + 1]
            assert len(window) == k
            assert all(r[streamed[i]] - r[streamed[i - 1]] >= margin for r in window)


def _best_path_end(scores: np.ndarray, cost: float) -> tuple[float, set[int]]:
    """Brute force: the best label path's score over a prefix, and the states it may end in."""
    t, s = scores.shape
    best, ends = -math.inf, set()
    for path in itertools.product(range(s), repeat=t):
        v = sum(scores[i, p] for i, p in enumerate(path))
        v -= cost * sum(a != b for a, b in itertools.pairwise(path))
        if v > best + 1e-9:
            best, ends = v, {path[-1]}
        elif abs(v - best) <= 1e-9:
            ends.add(path[-1])
    return best, ends


small_st = st.integers(1, 3).flatmap(
    lambda s: st.integers(1, 5).flatmap(
        lambda t: arrays(np.float64, (t, s), elements=st.integers(-5, 0).map(float))
    )
)


@settings(max_examples=60, deadline=None)
@given(small_st, st.sampled_from([0.0, 1.0, 2.5]))
def test_forward_publishes_the_end_of_the_best_path_so_far(scores: np.ndarray, cost: float) -> None:
    streamed = decode(ForwardRule(cost), scores)
    for i in range(len(scores)):
        _, ends = _best_path_end(scores[: i + 1], cost)
        assert int(streamed[i]) in ends


@settings(max_examples=150, deadline=None)
@given(scores_st, st.sampled_from([0.0, 0.5, 2.0, 6.0]))
def test_forward_streaming_equals_batch_and_cost_steadies(scores: np.ndarray, cost: float) -> None:
    streamed = decode(ForwardRule(cost), scores)
    np.testing.assert_array_equal(streamed, forward_batch(scores[None], cost)[0])
    # No cost: each window's own argmax (the published one kept on a tie).
    free = decode(ForwardRule(0.0), scores)
    if len(scores):
        assert all(scores[i, free[i]] == scores[i].max() for i in range(len(scores)))


def test_batches_of_many_streams_are_each_streams_own() -> None:
    rng = np.random.default_rng(3)
    scores = np.round(rng.normal(size=(4, 30, 3)))
    for i in range(4):
        np.testing.assert_array_equal(
            forward_batch(scores, 2.0)[i], decode(ForwardRule(2.0), scores[i])
        )
        np.testing.assert_array_equal(
            majority_batch(scores, 3)[i], decode(MajorityRule(3), scores[i])
        )
        np.testing.assert_array_equal(
            hysteresis_batch(scores, 1.0, 2)[i], decode(HysteresisRule(1.0, 2), scores[i])
        )


def test_a_switching_cost_trades_latency_for_steadiness() -> None:
    # Class 0 for 10 windows, then class 1; one flicker window of class 1 at 4.
    s = np.full((20, 2), -2.0)
    s[:10, 0] = 0.0
    s[10:, 1] = 0.0
    s[4] = [-2.0, 0.0]
    assert list(decode(ForwardRule(0.0), s)).count(1) == 11  # flickers
    steady = decode(ForwardRule(3.0), s)
    assert list(steady[:10]) == [0] * 10  # one window cannot pay the cost
    first = int(np.argmax(steady[10:] == 1))
    assert first == 1  # two windows of a lead of 2 pay 3
    slow = decode(ForwardRule(7.0), s)
    assert int(np.argmax(slow[10:] == 1)) > first


inner_rules = st.sampled_from([MajorityRule(3), HysteresisRule(1.0, 2), ForwardRule(2.0)])


@settings(max_examples=150, deadline=None)
@given(
    st.integers(2, 4).flatmap(
        lambda s: st.integers(0, 25).flatmap(
            lambda t: arrays(np.float64, (t, s), elements=st.integers(-6, 0).map(float))
        )
    ),
    inner_rules,
    st.sampled_from([0.5, 1.0, 3.0]),
)
def test_an_onset_publishes_unknown_then_runs_the_rule_from_the_opening_window(
    scores: np.ndarray, inner: MajorityRule | HysteresisRule | ForwardRule, margin: float
) -> None:
    unknown = scores.shape[1] - 1
    streamed = decode(OnsetRule(inner, margin), scores)
    i = onset_index(scores, margin)
    # Streaming equals the batch description: unknown, then the rule as from a first window.
    assert list(streamed[:i]) == [unknown] * i
    np.testing.assert_array_equal(streamed[i:], decode(inner, scores[i:]))
    # The opening window is the first whose argmax, a class, leads every other class by margin.
    for j, row in enumerate(scores[: i + 1]):
        top = int(np.argmax(row))
        others = np.delete(row[:unknown], top) if top != unknown else row
        opens = top != unknown and (others.size == 0 or row[top] - others.max() >= margin)
        assert opens == (j == i)
    if i < len(scores):
        assert streamed[i] == int(np.argmax(scores[i])) != unknown


def test_an_onset_waits_for_a_clear_window_and_then_follows_the_rule() -> None:
    # Two classes and unknown: an unclear first window (a lead of 0.2), then class 1 clearly.
    s = np.array([[-1.0, -1.2, -5.0], [-2.0, -0.5, -5.0], [-0.4, -2.0, -5.0], [-0.2, -3.0, -5.0]])
    assert list(decode(HysteresisRule(1.0, 2), s)) == [0, 0, 0, 0]  # opens on the unclear 0
    assert list(decode(OnsetRule(HysteresisRule(1.0, 2), 0.5), s)) == [2, 1, 1, 0]
    # A rejected window never opens a stream, however clear.
    rejected = np.array([[-4.6, -4.6, -0.01], [-0.1, -3.0, -5.0]])
    assert list(decode(OnsetRule(MajorityRule(1), 0.5), rejected)) == [2, 0]


def test_rules_round_trip_and_refuse_bad_parameters() -> None:
    for rule in (
        MajorityRule(3),
        HysteresisRule(1.5, 2),
        ForwardRule(4.0),
        OnsetRule(HysteresisRule(1.0, 2), 0.5),
    ):
        assert rule_from_dict(rule.to_dict()) == rule
    # No onset, or an onset of 0, is the rule itself.
    assert rule_from_dict({"rule": "majority", "windows": 2, "onset_margin": 0}) == MajorityRule(2)
    assert OnsetRule(ForwardRule(1.0), 0.7).to_dict() == {
        "rule": "forward",
        "switch_cost": 1.0,
        "onset_margin": 0.7,
    }
    with pytest.raises(SpecError, match="onset_margin"):
        rule_from_dict({"rule": "majority", "windows": 2, "onset_margin": -1})
    with pytest.raises(SpecError, match="onset_margin must be > 0"):
        OnsetRule(MajorityRule(2), 0.0)
    with pytest.raises(SpecError, match="label rule must be one of"):
        rule_from_dict({"rule": "vote"})
    with pytest.raises(SpecError, match="label rule 'forward'"):
        rule_from_dict({"rule": "forward", "cost": 1.0})
    with pytest.raises(SpecError, match="windows"):
        MajorityRule(0)
    with pytest.raises(SpecError, match="switch_cost"):
        ForwardRule(-1.0)
    with pytest.raises(SpecError, match="margin"):
        HysteresisRule(float("nan"))
    with pytest.raises(SpecError, match=r"\(3,\)"):
        MajorityRule(2).start(3).update(np.zeros(2))
