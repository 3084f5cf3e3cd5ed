"""Window descriptors and the streaming window accumulator."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motiond.errors import SpecError
from motiond.models.invariants import curve_invariants
from motiond.models.recognition import (
    FIT_FLOOR,
    DescriptorSpec,
    WindowAccumulator,
    window_descriptors,
    window_invariants,
    window_sums,
)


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


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    window=st.integers(2, 12),
    hop=st.integers(1, 5),
    n_streams=st.integers(1, 4),
    n_extras=st.integers(1, 2),
)
def test_extras_stream_exactly_as_batch_for_any_interleaving(
    seed: int, window: int, hop: int, n_streams: int, n_extras: int
) -> None:
    rng = np.random.default_rng(seed)
    lengths = rng.integers(0, 40, size=n_streams)
    curves = [_walk(rng, int(n), 2) for n in lengths]
    costs = [rng.exponential(size=(int(n), 2, n_extras)) for n in lengths]
    slots = rng.choice(50, size=n_streams, replace=False)
    acc = WindowAccumulator(window, hop, 2, n_extras=n_extras, capacity=1)
    for s in slots:
        acc.reset(int(s))
    pos = [0] * n_streams
    got: list[list[tuple[np.ndarray, ...]]] = [[] for _ in range(n_streams)]
    while any(p < len(c) for p, c in zip(pos, curves, strict=True)):
        rows_s, rows_x, rows_e, owner = [], [], [], []
        for _ in range(int(rng.integers(1, 4))):
            live = [i for i in range(n_streams) if pos[i] < len(curves[i])]
            if not live:
                break
            i = int(rng.choice(live))
            k = int(rng.integers(1, 6))
            rows_x.append(curves[i][pos[i] : pos[i] + k])
            rows_e.append(costs[i][pos[i] : pos[i] + k])
            n = len(rows_x[-1])
            pos[i] += n
            rows_s += [int(slots[i])] * n
            owner += [i] * n
        rows, _, sums = acc.update_with_ends(
            np.array(rows_s), np.concatenate(rows_x), np.concatenate(rows_e)
        )
        assert sums.extras.shape == (rows.size, 2, n_extras)
        for j, r in enumerate(rows.tolist()):
            got[owner[r]].append((sums.moments[j], sums.points[j], sums.extras[j]))
    for i, c in enumerate(curves):
        want = window_sums(c, window, hop, extras=costs[i])
        assert want.extras.shape == (want.moments.shape[0], 2, n_extras)
        for field, want_field in enumerate((want.moments, want.points, want.extras)):
            have = np.array([g[field] for g in got[i]]).reshape(want_field.shape)
            np.testing.assert_allclose(have, want_field, rtol=1e-9, atol=1e-9)
        # Batch extras are plain window sums.
        for j in range(want.extras.shape[0]):
            np.testing.assert_allclose(
                want.extras[j], costs[i][j * hop : j * hop + window].sum(axis=0), rtol=1e-12
            )


def test_extras_cross_resyncs_exactly_in_chunks() -> None:
    rng = np.random.default_rng(6)
    chunks = (1, 333, 2, 700, 40, 1024)
    n = sum(chunks)
    curves = {0: _walk(rng, n, 1) * 0.1, 7: _walk(rng, n, 1) * 10.0}
    costs = {s: rng.exponential(scale=100.0, size=(n, 1)) for s in curves}
    acc = WindowAccumulator(40, 10, 1, n_extras=1)
    for slot in curves:
        acc.reset(slot)
    got: dict[int, list[np.ndarray]] = {0: [], 7: []}
    a = 0
    for chunk in chunks:
        owner = rng.permutation(np.r_[np.zeros(chunk, dtype=int), np.full(chunk, 7)])
        xs, es = np.empty((2 * chunk, 1, 3)), np.empty((2 * chunk, 1))
        for slot in curves:
            xs[owner == slot] = curves[slot][a : a + chunk]
            es[owner == slot] = costs[slot][a : a + chunk]
        rows, sums = acc.update(owner, xs, es)
        for r, e in zip(rows.tolist(), sums.extras, strict=True):
            got[int(owner[r])].append(e)
        a += chunk
    for slot, curve in curves.items():
        want = window_sums(curve, 40, 10, extras=costs[slot]).extras
        np.testing.assert_allclose(np.array(got[slot]), want, rtol=1e-8, atol=1e-10)


def test_fit_block_is_the_log_of_the_windows_mean_cost() -> None:
    rng = np.random.default_rng(8)
    x, e = _walk(rng, 50, 2), rng.exponential(size=(50, 2))
    spec = DescriptorSpec(20, 10, ("fit", "invariants", "centroid"))
    assert spec.blocks == ("invariants", "centroid", "fit")
    assert spec.width(2, 3) == 16
    assert spec.n_extras == 1
    assert DescriptorSpec.from_dict(spec.to_dict()) == spec
    f = window_descriptors(spec, window_sums(x, 20, 10, extras=e))
    base = window_descriptors(DescriptorSpec(20, 10), window_sums(x, 20, 10))
    assert f.shape == (4, 16)
    for s in range(2):
        np.testing.assert_allclose(f[:, 8 * s : 8 * s + 7], base[:, 7 * s : 7 * s + 7])
        want = [np.log(e[10 * j : 10 * j + 20, s].mean() + FIT_FLOOR) for j in range(4)]
        np.testing.assert_allclose(f[:, 8 * s + 7], want, rtol=1e-12)
    # A zero cost (rounded below 0 in float32) sits at the floor.
    zero = window_descriptors(spec, window_sums(x, 20, 10, extras=np.full((50, 2), -1e-9)))
    np.testing.assert_allclose(zero[:, 7], np.log(FIT_FLOOR))


def test_fit_block_and_extras_are_checked() -> None:
    x = np.zeros((20, 2, 3))
    with pytest.raises(SpecError, match="one extra per frame"):
        window_descriptors(DescriptorSpec(10, 5, ("fit",)), window_sums(x, 10, 5))
    with pytest.raises(SpecError, match="extras must be"):
        window_sums(x, 10, 5, extras=np.zeros((19, 2)))
    acc = WindowAccumulator(4, 1, 2, n_extras=1)
    acc.reset(0)
    with pytest.raises(SpecError, match="pass extras"):
        acc.update(np.array([0]), np.zeros((1, 2, 3)))
    with pytest.raises(SpecError, match="NaN"):
        acc.update(np.array([0]), np.zeros((1, 2, 3)), np.full((1, 2), np.nan))
    plain = WindowAccumulator(4, 1, 2)
    plain.reset(0)
    with pytest.raises(SpecError, match="pass none"):
        plain.update(np.array([0]), np.zeros((1, 2, 3)), np.zeros((1, 2)))
    # Without extras, sums carry an empty (B, L, 0) block.
    assert window_sums(x, 10, 5).extras.shape == (3, 2, 0)
