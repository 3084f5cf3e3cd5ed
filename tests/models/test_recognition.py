"""Window descriptors, the streaming accumulator and the prototype matcher."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motiond.errors import NotFittedError, SpecError
from motiond.models.invariants import curve_invariants
from motiond.models.recognition import (
    UNKNOWN,
    DescriptorSpec,
    PrototypeMatcher,
    WindowAccumulator,
    occurrence_rank,
    window_descriptors,
    window_invariants,
    window_sums,
)
from motiond.models.slots import slot_runs


def _walk(rng: np.random.Generator, t: int, spaces: int, q: int = 3) -> np.ndarray:
    return np.cumsum(rng.normal(scale=0.2, size=(t, spaces, q)), axis=0)


def test_window_sums_match_direct_invariants_of_each_window() -> None:
    rng = np.random.default_rng(1)
    x = _walk(rng, 97, 2)
    sums = window_sums(x, 20, 7)
    assert sums.moments.shape == (12, 2, 10)  # (97 - 20) // 7 + 1
    inv = window_invariants(sums)
    for j in range(12):
        seg = x[7 * j : 7 * j + 20]
        direct = curve_invariants(np.moveaxis(seg, 1, 0))
        np.testing.assert_allclose(inv[j], direct, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(sums.points[j], seg.sum(axis=0), rtol=1e-12, atol=1e-12)


def test_window_sums_of_a_short_curve_are_empty() -> None:
    sums = window_sums(np.zeros((5, 2, 3)), 10, 2)
    assert sums.moments.shape == (0, 2, 10)
    assert sums.points.shape == (0, 2, 3)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    window=st.integers(2, 12),
    hop=st.integers(1, 5),
    n_streams=st.integers(1, 4),
)
def test_accumulator_equals_batch_windows_for_any_interleaving(
    seed: int, window: int, hop: int, n_streams: int
) -> None:
    rng = np.random.default_rng(seed)
    lengths = rng.integers(0, 40, size=n_streams)
    curves = [_walk(rng, int(n), 2) for n in lengths]
    slots = rng.choice(50, size=n_streams, replace=False)  # sparse slots force growth
    acc = WindowAccumulator(window, hop, 2, capacity=1)
    for s in slots:
        acc.reset(int(s))
    # Random interleaving: each step takes a random chunk of a random unfinished stream,
    # and several chunks go into one update call (so slots repeat within a call).
    pos = [0] * n_streams
    got: list[list[np.ndarray]] = [[] for _ in range(n_streams)]
    while any(p < len(c) for p, c in zip(pos, curves, strict=True)):
        rows_s, rows_x, owner, at = [], [], [], []
        for _ in range(int(rng.integers(1, 4))):
            live = [i for i in range(n_streams) if pos[i] < len(curves[i])]
            if not live:
                break
            i = int(rng.choice(live))
            k = int(rng.integers(1, 6))
            chunk = curves[i][pos[i] : pos[i] + k]
            pos[i] += len(chunk)
            rows_s += [int(slots[i])] * len(chunk)
            rows_x.append(chunk)
            owner += [i] * len(chunk)
            at += list(range(pos[i] - len(chunk), pos[i]))
        rows, ends, sums = acc.update_with_ends(np.array(rows_s), np.concatenate(rows_x))
        assert np.all(np.diff(rows) > 0)
        # Each completed window ends at its row's frame index in its stream.
        assert ends.tolist() == [at[r] for r in rows.tolist()]
        for r, m in zip(rows.tolist(), sums.moments, strict=True):
            got[owner[r]].append(m)
    for i, c in enumerate(curves):
        want = window_sums(c, window, hop).moments
        have = np.array(got[i]).reshape(-1, 2, 10)
        assert have.shape == want.shape
        np.testing.assert_allclose(have, want, rtol=1e-9, atol=1e-9)


def test_accumulator_stays_exact_over_long_streams() -> None:
    rng = np.random.default_rng(3)
    x = _walk(rng, 5000, 1) * 0.1
    acc = WindowAccumulator(40, 10, 1)
    acc.reset(0)
    rows, sums = acc.update(np.zeros(len(x), dtype=int), x)
    want = window_sums(x, 40, 10)
    assert rows.size == want.moments.shape[0]
    np.testing.assert_allclose(sums.moments, want.moments, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(sums.points, want.points, rtol=1e-8, atol=1e-10)


def test_long_streams_in_chunks_cross_resyncs_exactly() -> None:
    rng = np.random.default_rng(5)
    chunks = (1, 333, 2, 700, 40, 1024)
    n = sum(chunks)
    curves = {0: _walk(rng, n, 1) * 0.1, 7: _walk(rng, n, 1) * 10.0}
    acc = WindowAccumulator(40, 10, 1)
    for slot in curves:
        acc.reset(slot)
    got: dict[int, list[np.ndarray]] = {0: [], 7: []}
    a = 0
    for chunk in chunks:
        # Both slots in one call, their rows randomly merged (each in time order),
        # crossing frames 1024 and 2048 (resyncs) inside a call.
        owner = rng.permutation(np.r_[np.zeros(chunk, dtype=int), np.full(chunk, 7)])
        xs = np.empty((2 * chunk, 1, 3))
        for slot, curve in curves.items():
            xs[owner == slot] = curve[a : a + chunk]
        rows, sums = acc.update(owner, xs)
        for r, m in zip(rows.tolist(), sums.moments, strict=True):
            got[int(owner[r])].append(m)
        a += chunk
    for slot, curve in curves.items():
        want = window_sums(curve, 40, 10).moments
        np.testing.assert_allclose(np.array(got[slot]), want, rtol=1e-8, atol=1e-10)


def test_reset_starts_a_slot_over() -> None:
    rng = np.random.default_rng(4)
    a, b = _walk(rng, 30, 1), _walk(rng, 30, 1)
    acc = WindowAccumulator(10, 5, 1)
    acc.reset(0)
    acc.update(np.zeros(30, dtype=int), a)
    acc.reset(0)
    _, sums = acc.update(np.zeros(30, dtype=int), b)
    np.testing.assert_allclose(sums.moments, window_sums(b, 10, 5).moments, atol=1e-10)


def test_accumulator_rejects_unopened_slots_and_bad_shapes() -> None:
    acc = WindowAccumulator(4, 1, 2, capacity=2)
    with pytest.raises(SpecError, match="opened"):
        acc.update(np.array([5]), np.zeros((1, 2, 3)))
    acc.reset(0)
    with pytest.raises(SpecError, match="latents"):
        acc.update(np.array([0]), np.zeros((1, 3, 3)))
    with pytest.raises(SpecError, match="NaN"):
        acc.update(np.array([0]), np.full((1, 2, 3), np.nan))


def test_occurrence_rank() -> None:
    np.testing.assert_array_equal(occurrence_rank(np.array([3, 1, 3, 3, 1, 7])), [0, 0, 1, 2, 1, 0])
    assert occurrence_rank(np.zeros(0, dtype=int)).size == 0
    starts, counts, slots = slot_runs(np.array([1, 1, 3, 3, 3, 7]))
    assert (starts.tolist(), counts.tolist(), slots.tolist()) == ([0, 2, 5], [2, 3, 1], [1, 3, 7])


def test_log_features_are_scale_free_except_m0_and_centroid() -> None:
    rng = np.random.default_rng(5)
    x = _walk(rng, 60, 2)
    spec = DescriptorSpec(20, 5, ("invariants", "centroid"))
    f1 = window_descriptors(spec, window_sums(x, 20, 5))
    f2 = window_descriptors(spec, window_sums(2.0 * x, 20, 5))
    assert f1.shape == (9, spec.width(2, 3)) == (9, 14)
    # Per space: log m0 shifts by log 2, the three shape numbers stay, the centroid doubles.
    for s in range(2):
        block = slice(7 * s, 7 * s + 7)
        a, b = f1[:, block], f2[:, block]
        np.testing.assert_allclose(b[:, 0] - a[:, 0], np.log(2.0), atol=1e-9)
        np.testing.assert_allclose(b[:, 1:4], a[:, 1:4], atol=1e-7)
        np.testing.assert_allclose(b[:, 4:], 2.0 * a[:, 4:], atol=1e-9)


def test_a_still_window_has_finite_features() -> None:
    spec = DescriptorSpec(10, 5)
    f = window_descriptors(spec, window_sums(np.ones((10, 1, 3)), 10, 5))
    # Length and moments 0: each log block sits at the floor, 1e-12, with its own factor.
    floor = np.log(1e-12)
    np.testing.assert_allclose(f, [[floor, floor, floor / 2, floor / 3, 1.0, 1.0, 1.0]])


def test_raw_features_are_the_papers_invariants_and_the_centroid() -> None:
    rng = np.random.default_rng(1)
    x = _walk(rng, 60, 1)
    f = window_descriptors(DescriptorSpec(20, 10, scale="raw"), window_sums(x, 20, 10))
    assert f.shape == (5, 7)
    for j in range(5):
        win = x[10 * j : 10 * j + 20, 0]
        np.testing.assert_allclose(f[j, :4], curve_invariants(win), rtol=1e-9)
        np.testing.assert_allclose(f[j, 4:], win.mean(axis=0), rtol=1e-9, atol=1e-12)


def test_feature_spec_checks_and_round_trip() -> None:
    spec = DescriptorSpec(40, 10, ("centroid", "invariants"), "raw")
    assert spec.blocks == ("invariants", "centroid")
    assert DescriptorSpec.from_dict(spec.to_dict()) == spec
    for bad in (
        {"window": 1, "hop": 1},
        {"window": 4, "hop": 0},
        {"window": 4, "hop": 1, "blocks": ("cost",)},
        {"window": 4, "hop": 1, "scale": "sqrt"},
        {"window": 4, "hop": 1, "rule": "simpson"},
    ):
        with pytest.raises(SpecError):
            DescriptorSpec(**bad)  # type: ignore[arg-type]


def _clusters(rng: np.random.Generator) -> tuple[np.ndarray, list[str], list[str]]:
    centres = {"a": np.zeros(4), "b": np.full(4, 5.0), "c": np.array([5.0, -5, 0, 0])}
    x, y, g = [], [], []
    for label, c in centres.items():
        for trial in range(3):
            pts = c + rng.normal(scale=0.5, size=(20, 4))
            x.append(pts)
            y += [label] * 20
            g += [f"{label}{trial}"] * 20
    return np.vstack(x), y, g


def test_matcher_distances_equal_brute_force() -> None:
    rng = np.random.default_rng(6)
    x, y, g = _clusters(rng)
    m = PrototypeMatcher().fit(x, y, g)
    q = rng.normal(scale=3.0, size=(15, 4))
    d = m.class_distances(q)
    z = (x - x.mean(0)) / x.std(0)
    zq = (q - x.mean(0)) / x.std(0)
    for j, c in enumerate(m.classes_):
        pts = z[np.array(y) == c]
        want = np.sqrt(((zq[:, None, :] - pts[None]) ** 2).sum(-1)).min(1)
        np.testing.assert_allclose(d[:, j], want, rtol=1e-5, atol=1e-5)  # float32 matching
    match = m.match(q, reject=False)
    np.testing.assert_array_equal(match.nearest, d.argmin(1))
    sorted_d = np.sort(d, axis=1)
    np.testing.assert_allclose(match.margins, sorted_d[:, 1] - sorted_d[:, 0])
    assert match.top(0, 2)[0][0] == m.classes_[int(d[0].argmin())]
    for k in (1, 2, len(m.classes_) + 1):
        assert match.top_all(k) == [match.top(i, k) for i in range(len(q))]


def test_matcher_rejects_far_windows_and_keeps_near_ones() -> None:
    rng = np.random.default_rng(7)
    x, y, g = _clusters(rng)
    m = PrototypeMatcher(rejection_k=3.0).fit(x, y, g)
    near = m.match(np.array([[0.1, 0.0, -0.1, 0.0], [5.0, 5.1, 4.9, 5.0]]))
    assert near.labels == ["a", "b"]
    far = m.match(np.array([[40.0, -40.0, 40.0, -40.0]]))
    assert far.labels == [UNKNOWN]
    assert m.match(np.array([[40.0, -40.0, 40.0, -40.0]]), reject=False).labels[0] != UNKNOWN
    # Thresholds come from other trials of the class: positive, and about the cluster's size.
    assert np.all(m.thresholds_ > 0)
    assert np.all(m.thresholds_ < 3.0)


def test_thresholds_come_from_the_nearest_prototype_of_another_trial() -> None:
    # Class a: trials a0 and a1 of two prototypes each; class b: two trials of one
    # prototype. "max" scaling divides the columns by 10 and 1.
    x = np.array([[0.0, 0.0], [0.0, 0.1], [3.0, 0.0], [2.0, 0.1], [10.0, 0.0], [10.0, 1.0]])
    labels = ["a", "a", "a", "a", "b", "b"]
    groups = ["a0", "a0", "a1", "a1", "b0", "b1"]
    m = PrototypeMatcher(normalization="max", rejection_k=2.0).fit(x, labels, groups)
    np.testing.assert_array_equal(m.center_, [0.0, 0.0])
    np.testing.assert_array_equal(m.scale_, [10.0, 1.0])
    # Scaled: a0 = (0, 0), (0, 0.1); a1 = (0.3, 0), (0.2, 0.1). Each prototype's
    # nearest one of the OTHER trial (its own trial's would be 0.1 away):
    near_a = np.array([np.hypot(0.2, 0.1), 0.2, 0.3, 0.2])
    np.testing.assert_allclose(m.calibration_[0], [near_a.mean(), near_a.std()])
    np.testing.assert_allclose(m.calibration_[1], [1.0, 0.0])
    np.testing.assert_allclose(m.thresholds_, [near_a.mean() + 2.0 * near_a.std(), 1.0])
    z = PrototypeMatcher(normalization="zscore").fit(x, labels, groups)
    np.testing.assert_allclose(z.center_, x.mean(axis=0))
    np.testing.assert_allclose(z.scale_, x.std(axis=0))


def test_matcher_round_trips_through_arrays() -> None:
    rng = np.random.default_rng(8)
    x, y, g = _clusters(rng)
    m = PrototypeMatcher("max", 2.0).fit(x, y, g)
    m2 = PrototypeMatcher.from_arrays(m.to_arrays(), normalization="max", rejection_k=2.0)
    q = rng.normal(size=(9, 4))
    np.testing.assert_array_equal(m.class_distances(q), m2.class_distances(q))
    assert m2.classes_ == m.classes_
    arrays = m.to_arrays()
    arrays["thresholds"] = arrays["thresholds"][:1]
    with pytest.raises(SpecError, match="inconsistent"):
        PrototypeMatcher.from_arrays(arrays, normalization="max", rejection_k=2.0)


def test_matcher_errors() -> None:
    with pytest.raises(NotFittedError):
        PrototypeMatcher().class_distances(np.zeros((1, 2)))
    with pytest.raises(SpecError, match="normalization"):
        PrototypeMatcher("l1")
    with pytest.raises(SpecError, match="reserved"):
        PrototypeMatcher().fit(np.zeros((2, 2)), ["a", UNKNOWN])
    m = PrototypeMatcher().fit(np.eye(3), ["a", "b", "a"])
    with pytest.raises(SpecError, match=r"\(n, 3\)"):
        m.class_distances(np.zeros((1, 2)))
