"""Fixed-length sliding windows over a frame sequence, as a stream would cut them.

The daemon classifies a stream every ``hop`` frames once it holds ``window``
frames: its first window ends at frame ``window - 1``, the next at
``window - 1 + hop``, and so on. :func:`sliding_windows` cuts a whole
(preprocessed) trial the same way, so offline evaluation scores exactly the
windows a live stream of that trial would have produced. A trailing partial
hop is dropped, as a stream would not have classified it yet.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from motiond.errors import ConfigError, SpecError

__all__ = ["n_windows", "sliding_windows"]

IntArray = NDArray[np.intp]


def _check_positive(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ConfigError(f"{name} must be a positive number of frames, got {value!r}")


def n_windows(n_frames: int, window: int, hop: int) -> int:
    """Number of windows of ``window`` frames, every ``hop`` frames, in ``n_frames`` frames."""
    _check_positive("window", window)
    _check_positive("hop", hop)
    return 0 if n_frames < window else (n_frames - window) // hop + 1


def sliding_windows(
    frames: NDArray[np.generic], window: int, hop: int
) -> tuple[NDArray[np.generic], IntArray]:
    """Cut (T, F) frames into (n, W, F) overlapping windows without copying.

    Parameters
    ----------
    frames : (T, F) array
        T frames of F features.
    window : int
        W, frames per window (>= 1).
    hop : int
        Frames between consecutive window starts (>= 1).

    Returns
    -------
    windows : (n, W, F) array
        A read-only view into ``frames``; ``windows[i] == frames[s_i : s_i + W]``.
        ``n = (T - W) // hop + 1`` when T >= W, else 0.
    starts : (n,) int array
        ``s_i = i * hop``; window i ends at frame ``s_i + W - 1``, the frame after
        which a streaming window of the same W and hop emits it.

    Raises
    ------
    SpecError
        If ``frames`` is not 2-D.
    ConfigError
        If ``window`` or ``hop`` is not a positive integer.
    """
    arr = np.asarray(frames)
    if arr.ndim != 2:
        raise SpecError(
            f"sliding_windows expects (T, F) frames, got an array of shape {arr.shape}; "
            "reshape a single channel to (T, 1)"
        )
    count = n_windows(arr.shape[0], window, hop)
    starts = np.arange(count, dtype=np.intp) * hop
    if count == 0:
        return np.empty((0, window, arr.shape[1]), dtype=arr.dtype), starts
    # sliding_window_view gives (T - W + 1, F, W); move the window axis before F.
    view = sliding_window_view(arr, window, axis=0)[::hop]
    return np.swapaxes(view, 1, 2), starts
