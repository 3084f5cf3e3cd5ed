"""Anti-aliased resampling: batch, streaming, and the many-stream pieces."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motiond.errors import SpecError
from motiond.models.resample import (
    HistoryRing,
    RateGroup,
    StreamResampler,
    kernel_half_width,
    n_output_frames,
    output_weights,
    resample,
)

RATE_PAIRS = [
    (120.0, 40.0),
    (100.0, 40.0),
    (30.0, 40.0),
    (59.94, 40.0),
    (40.0, 120.0),
    (120.0, 7.0),
]


def _sine(freq: float, rate: float, seconds: float = 10.0) -> np.ndarray:
    t = np.arange(int(seconds * rate)) / rate
    return np.sin(2 * np.pi * freq * t + 0.3)[:, None]


def _amplitude(y: np.ndarray, freq: float, rate: float) -> float:
    """Amplitude of the component at ``freq`` (least squares on sin/cos)."""
    t = np.arange(y.shape[0]) / rate
    basis = np.column_stack([np.sin(2 * np.pi * freq * t), np.cos(2 * np.pi * freq * t)])
    coef, *_ = np.linalg.lstsq(basis, y[:, 0], rcond=None)
    return float(np.hypot(*coef))


@pytest.mark.parametrize(("rate_in", "rate_out"), RATE_PAIRS)
def test_constant_stays_constant(rate_in: float, rate_out: float) -> None:
    x = np.full((500, 3), 7.25)
    y = resample(x, rate_in, rate_out)
    assert y.shape == (n_output_frames(500, rate_in, rate_out), 3)
    np.testing.assert_allclose(y, 7.25, rtol=1e-12)


def test_frame_count_and_timing() -> None:
    # 120 -> 40 Hz keeps every third instant: frames 0, 3, 6, ...
    assert n_output_frames(358, 120.0, 40.0) == 120
    assert n_output_frames(1, 120.0, 40.0) == 1
    ramp = np.arange(300, dtype=float)[:, None]
    y = resample(ramp, 120.0, 40.0)
    # A straight line passes a symmetric low-pass unchanged (away from the edges).
    np.testing.assert_allclose(y[10:-10, 0], ramp[30:-30:3, 0], atol=1e-9)


def test_equal_rates_is_identity() -> None:
    x = np.random.default_rng(1).normal(size=(50, 4))
    np.testing.assert_array_equal(resample(x, 120.0, 120.0), x)


def test_passes_motion_band_and_blocks_aliases() -> None:
    # 120 -> 40 Hz: 5 Hz is body motion and must pass; 30 Hz would alias to 10 Hz.
    slow = resample(_sine(5.0, 120.0), 120.0, 40.0)[40:-40]
    fast = resample(_sine(30.0, 120.0), 120.0, 40.0)[40:-40]
    assert _amplitude(slow, 5.0, 40.0) == pytest.approx(1.0, abs=0.005)
    assert np.abs(fast).max() < 0.002


def test_upsampling_interpolates_smoothly() -> None:
    y = resample(_sine(2.0, 30.0), 30.0, 120.0)[40:-40]
    assert _amplitude(y, 2.0, 120.0) == pytest.approx(1.0, abs=0.005)


@settings(max_examples=30, deadline=None)
@given(
    st.sampled_from(RATE_PAIRS),
    st.integers(1, 400),
    st.lists(st.integers(1, 40), min_size=1, max_size=50),
)
def test_stream_equals_batch(rates: tuple[float, float], n: int, chunks: list[int]) -> None:
    rate_in, rate_out = rates
    x = np.random.default_rng(n).normal(size=(n, 3)).cumsum(axis=0)
    stream = StreamResampler(rate_in, rate_out, 3)
    out, i, k = [], 0, 0
    while i < n:
        step = chunks[k % len(chunks)]
        out.append(stream.update(x[i : i + step]))
        i, k = i + step, k + 1
    out.append(stream.flush())
    np.testing.assert_allclose(np.concatenate(out), resample(x, rate_in, rate_out), atol=1e-10)


def test_stream_lags_by_half_width_only() -> None:
    stream = StreamResampler(120.0, 40.0, 1)
    got = stream.update(np.zeros((stream.half_width_ + 1, 1)))
    assert got.shape[0] == 1  # output 0 needs inputs up to half_width


def test_stream_memory_is_bounded() -> None:
    stream = StreamResampler(120.0, 40.0, 2)
    for _ in range(2000):
        stream.update(np.ones((3, 2)))
    assert stream._buffer.shape[0] <= 2 * stream.half_width_ + 4


def test_bad_rates_are_reported() -> None:
    with pytest.raises(SpecError, match="positive frame rate"):
        resample(np.zeros((3, 1)), 0.0, 40.0)


# ---------------------------------------------------------------- many streams

#: Input rates into 40 Hz whose weights repeat with a short period (tabulated).
TABLE_RATES = [120.0, 100.0, 60.0, 40.0, 30.0]


@pytest.mark.parametrize("rate_in", [*TABLE_RATES, 59.94, 44.1, 7.0])
def test_rate_group_equals_the_resampler_functions(rate_in: float) -> None:
    group = RateGroup(rate_in, 40.0)
    if rate_in == 40.0:
        assert group.identity
        assert group.half == 0
        return
    n_in = np.arange(-3, 5000, dtype=np.int64)
    want = [n_output_frames(int(n), rate_in, 40.0) for n in n_in]
    np.testing.assert_array_equal(group.n_outputs(n_in), want)
    for n in (np.arange(50), np.arange(10**9, 10**9 + 50), np.array([7, 3, 3, 0, 123456789])):
        index, weight = group.weights(n.astype(np.int64))
        want_index, want_weight = output_weights(n, rate_in, 40.0)
        np.testing.assert_array_equal(index, want_index)
        np.testing.assert_array_equal(weight, want_weight)  # bit for bit, table or not
    assert (group.table is not None) == (rate_in in TABLE_RATES)


@pytest.mark.parametrize("rate_in", [120.0, 30.0, 7.0])
def test_history_ring_sizes_and_rows(rate_in: float) -> None:
    half = kernel_half_width(rate_in, 40.0)
    ring = HistoryRing(half, 5)
    # A power of two with room for a round of at least 16 frames past both kernel halves.
    assert ring.size & (ring.size - 1) == 0
    assert ring.size >= 2 * half + 16 > ring.size // 2
    assert ring.room == ring.size - 2 * half
    assert ring.data.shape == (0, ring.size, 5)
    rows = [ring.take() for _ in range(16)]
    assert rows == list(range(16))
    ring.data[3] = 7.0
    assert ring.take() == 16  # no free row left: the rows double, the data stay
    assert ring.data.shape == (32, ring.size, 5)
    np.testing.assert_array_equal(ring.data[3], 7.0)
    assert not ring.data[16:].any()
    ring.free.append(3)  # a slot gave its row back
    assert ring.take() == 3
