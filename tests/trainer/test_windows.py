"""Sliding windows: the windows a streaming buffer emits, as a copy-free view."""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
import pytest

from motiond.errors import ConfigError, SpecError
from motiond.trainer.windows import n_windows, sliding_windows


def _streamed(frames: np.ndarray, window: int, hop: int) -> tuple[list[np.ndarray], list[int]]:
    """What a stream emits: after each frame, once full, every hop-th frame."""
    buf: deque[np.ndarray] = deque(maxlen=window)
    out, ends = [], []
    since = None
    for t, frame in enumerate(frames):
        buf.append(frame)
        if len(buf) < window:
            continue
        since = 0 if since is None else since + 1
        if since % hop == 0:
            out.append(np.stack(buf))
            ends.append(t)
    return out, ends


@pytest.mark.parametrize(
    ("n_frames", "window", "hop"),
    [(100, 40, 10), (40, 40, 10), (39, 40, 10), (57, 40, 10), (12, 3, 1), (13, 1, 5), (30, 7, 9)],
)
def test_equals_streaming_loop(n_frames: int, window: int, hop: int) -> None:
    frames = np.random.default_rng(n_frames).normal(size=(n_frames, 3))
    windows, starts = sliding_windows(frames, window, hop)
    expected, ends = _streamed(frames, window, hop)
    assert windows.shape == (len(expected), window, 3)
    assert len(windows) == n_windows(n_frames, window, hop)
    np.testing.assert_array_equal(starts + window - 1, ends)
    for got, want in zip(windows, expected, strict=True):
        np.testing.assert_array_equal(got, want)


def test_is_a_view_with_the_right_layout() -> None:
    frames = np.arange(60.0).reshape(20, 3)
    windows, starts = sliding_windows(frames, 5, 4)
    assert np.shares_memory(windows, frames)
    assert not windows.flags.writeable
    np.testing.assert_array_equal(starts, [0, 4, 8, 12])
    # window 1 is frames 4..8 with the feature axis last
    np.testing.assert_array_equal(windows[1], frames[4:9])
    assert windows[1, 0, 2] == 14.0


def test_too_short_gives_no_window() -> None:
    windows, starts = sliding_windows(np.zeros((3, 4)), 5, 1)
    assert windows.shape == (0, 5, 4)
    assert starts.shape == (0,)


def test_bad_input() -> None:
    with pytest.raises(SpecError, match=r"expects \(T, F\) frames"):
        sliding_windows(np.zeros(10), 3, 1)
    with pytest.raises(ConfigError, match="window must be a positive"):
        sliding_windows(np.zeros((10, 2)), 0, 1)
    not_an_int: Any = 2.5
    with pytest.raises(ConfigError, match="hop must be a positive"):
        sliding_windows(np.zeros((10, 2)), 3, not_an_int)
