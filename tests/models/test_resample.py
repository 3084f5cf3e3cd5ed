"""Anti-aliased resampling, batch and streaming."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motiond.errors import SpecError
from motiond.models.resample import StreamResampler, n_output_frames, resample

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
