"""Anti-aliased resampling from any frame rate to any other.

Each output frame ``n`` sits at input position ``c = n * rate_in / rate_out``
(frame 0 stays frame 0) and is a weighted sum of the input frames within
``half_width`` seconds of it. The weights are a Kaiser-windowed sinc low-pass
at ``cutoff * min(rate_in, rate_out) / 2``, normalised to sum to 1 so that a
constant signal stays exactly constant. Past either end the edge frame is
repeated. The batch form (:func:`resample`) and the streaming form
(:class:`StreamResampler`) use the same weights, so a stream resampled frame by
frame equals the batch result.

The daemon resamples many streams at once
(:class:`~motiond.models.multistream.MultiStreamPreprocessor`) with two pieces
from here: :class:`RateGroup`, the constants of one input rate (the same
weights again, from a table when they repeat), and :class:`HistoryRing`, the
recent input frames of the streams of one rate.
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Final

import numpy as np

from motiond.errors import SpecError
from motiond.types import FloatArray, IntArray

__all__ = [
    "CUTOFF",
    "KAISER_BETA",
    "ZERO_CROSSINGS",
    "HistoryRing",
    "RateGroup",
    "StreamResampler",
    "kernel_half_width",
    "n_output_frames",
    "output_weights",
    "resample",
]

#: Pass band edge as a fraction of the lower Nyquist rate.
CUTOFF = 0.8
#: Zero crossings of the sinc kept on each side (sets filter length and latency).
ZERO_CROSSINGS = 5
#: Kaiser window shape. With these settings, 120 -> 40 Hz passes 10 Hz at 0.998
#: and 25 Hz (which would alias to 15 Hz) at 6e-4.
KAISER_BETA = 6.0

#: Frames per slot that one round of a :class:`HistoryRing` always has room for.
_MIN_ROUND: Final = 16
#: Largest period (in output frames) of the resampling phases kept in a table.
_MAX_PERIOD: Final = 4096


def _check_rates(rate_in: float, rate_out: float) -> None:
    for name, rate in (("rate_in", rate_in), ("rate_out", rate_out)):
        if not (math.isfinite(rate) and rate > 0):
            raise SpecError(f"{name} must be a positive frame rate in Hz, got {rate!r}")


def kernel_half_width(rate_in: float, rate_out: float) -> int:
    """Input frames on each side of an output frame that carry weight."""
    _check_rates(rate_in, rate_out)
    fc = CUTOFF * 0.5 * min(rate_in, rate_out)
    return math.ceil(ZERO_CROSSINGS / (2.0 * fc) * rate_in)


def n_output_frames(n_in: int, rate_in: float, rate_out: float) -> int:
    """Output frames for ``n_in`` input frames: those at or before the last input."""
    if n_in <= 0:
        return 0
    # The small slack keeps e.g. 3 frames at 120 Hz -> 40 Hz from losing frame 1 to rounding.
    return math.floor((n_in - 1) * rate_out / rate_in + 1e-9) + 1


def output_weights(n: IntArray, rate_in: float, rate_out: float) -> tuple[IntArray, FloatArray]:
    """Input indices and weights of output frames ``n``.

    Parameters
    ----------
    n : (N,) int array
        Output frame numbers.

    Returns
    -------
    index : (N, K) int array
        Input frame numbers (not yet clamped to the input's range).
    weight : (N, K) float array
        Rows sum to 1.
    """
    _check_rates(rate_in, rate_out)
    fc = CUTOFF * 0.5 * min(rate_in, rate_out)
    half = kernel_half_width(rate_in, rate_out)
    centre = np.asarray(n, dtype=np.float64) * (rate_in / rate_out)
    base = np.floor(centre + 1e-9).astype(np.intp)
    index = base[:, None] + np.arange(-half, half + 1, dtype=np.intp)[None, :]
    t = (centre[:, None] - index) / rate_in  # seconds from each tap to the output instant
    x = t / (ZERO_CROSSINGS / (2.0 * fc))
    window = np.where(
        np.abs(x) < 1.0, np.i0(KAISER_BETA * np.sqrt(np.clip(1.0 - x * x, 0.0, None))), 0.0
    )
    weight = np.sinc(2.0 * fc * t) * window
    weight /= weight.sum(axis=1, keepdims=True)
    return index, weight


def resample(frames: FloatArray, rate_in: float, rate_out: float) -> FloatArray:
    """Resample frames from ``rate_in`` to ``rate_out`` Hz.

    Parameters
    ----------
    frames : (T, D) float array
    rate_in, rate_out : float
        Frame rates in Hz; any positive values.

    Returns
    -------
    (T', D) float array
        ``T' = floor((T - 1) * rate_out / rate_in) + 1`` frames; the input
        itself when the rates are equal.
    """
    from scipy import sparse  # batch only: the streaming resampler needs no scipy

    frames = np.asarray(frames, dtype=np.float64)
    _check_rates(rate_in, rate_out)
    if rate_in == rate_out or frames.shape[0] == 0:
        return frames.copy()
    n_in = frames.shape[0]
    n_out = n_output_frames(n_in, rate_in, rate_out)
    index, weight = output_weights(np.arange(n_out, dtype=np.intp), rate_in, rate_out)
    rows = np.repeat(np.arange(n_out), index.shape[1])
    # Summing duplicates of clamped indices is the edge-repeat padding.
    matrix = sparse.csr_matrix(
        (weight.ravel(), (rows, np.clip(index, 0, n_in - 1).ravel())), shape=(n_out, n_in)
    )
    out: FloatArray = np.asarray(matrix @ frames)
    return out


class StreamResampler:
    """Frame-by-frame form of :func:`resample`.

    Output frame ``n`` is emitted once the input frame ``half_width`` after
    it has arrived, so the stream lags by ``half_width`` input frames;
    :meth:`flush` emits the rest as the batch form would at the end.

    Parameters
    ----------
    rate_in, rate_out : float
        Frame rates in Hz.
    n_channels : int
        D, the width of each frame.
    """

    def __init__(self, rate_in: float, rate_out: float, n_channels: int) -> None:
        _check_rates(rate_in, rate_out)
        self.rate_in = float(rate_in)
        self.rate_out = float(rate_out)
        self.n_channels = int(n_channels)
        self.identity_ = rate_in == rate_out
        self.half_width_ = 0 if self.identity_ else kernel_half_width(rate_in, rate_out)
        self.reset()

    def reset(self) -> None:
        """Forget every frame seen."""
        self._buffer = np.empty((0, self.n_channels))
        self._first = 0  # input frame number of _buffer[0]
        self._n_in = 0
        self._next_out = 0

    def _emit(self, last_input: int) -> FloatArray:
        """Outputs whose taps are all at or before input frame ``last_input``."""
        if self._n_in == 0:
            return np.empty((0, self.n_channels))
        stop = (
            n_output_frames(last_input + 1, self.rate_in, self.rate_out) if last_input >= 0 else 0
        )
        n = np.arange(self._next_out, max(stop, self._next_out), dtype=np.intp)
        if n.size == 0:
            return np.empty((0, self.n_channels))
        index, weight = output_weights(n, self.rate_in, self.rate_out)
        local = np.clip(index, 0, self._n_in - 1) - self._first
        out: FloatArray = np.einsum("nk,nkd->nd", weight, self._buffer[local])
        self._next_out = int(n[-1]) + 1
        # Keep only the frames that later outputs can still reach.
        keep_from = (
            int(np.floor(self._next_out * self.rate_in / self.rate_out + 1e-9)) - self.half_width_
        )
        drop = max(0, min(keep_from - self._first, self._buffer.shape[0] - 1))
        if drop:
            self._buffer = self._buffer[drop:]
            self._first += drop
        return out

    def update(self, frames: FloatArray) -> FloatArray:
        """Feed (K, D) input frames; return the (K', D) output frames now complete."""
        frames = np.asarray(frames, dtype=np.float64).reshape(-1, self.n_channels)
        if self.identity_:
            return frames.copy()
        self._buffer = (
            np.concatenate([self._buffer, frames]) if self._buffer.size else frames.copy()
        )
        self._n_in += frames.shape[0]
        return self._emit(self._n_in - 1 - self.half_width_)

    def flush(self) -> FloatArray:
        """Emit the remaining output frames, repeating the last input as the batch form does."""
        if self.identity_:
            return np.empty((0, self.n_channels))
        return self._emit(self._n_in - 1)


class HistoryRing:
    """The recent input frames of the slots of one rate group, one row per slot.

    Row ``r`` holds its slot's last R feature frames, input frame ``j`` at
    ``j % R``; R is a power of two of at least ``2 * half + _MIN_ROUND``, so a
    round of up to ``room`` frames per slot never overwrites a tap it reads.

    Parameters
    ----------
    half : int
        The rate's :func:`kernel_half_width`.
    width : int
        F, values per frame.

    Attributes
    ----------
    size : int
        R, frames per row.
    room : int
        Frames per slot one round may write: ``R - 2 * half``.
    data : (rows, R, F) float array
    free : list of int
        Rows no slot holds.
    """

    def __init__(self, half: int, width: int) -> None:
        self.size = 1 << (2 * half + _MIN_ROUND - 1).bit_length()
        self.room = self.size - 2 * half
        self.data: FloatArray = np.zeros((0, self.size, width))
        self.free: list[int] = []

    def take(self) -> int:
        """A free row (doubling the rows when none is left)."""
        if not self.free:
            old = self.data.shape[0]
            data = np.zeros((max(16, 2 * old), *self.data.shape[1:]))
            data[:old] = self.data
            self.data = data
            self.free = list(range(data.shape[0] - 1, old - 1, -1))
        return self.free.pop()


class RateGroup:
    """Resampling constants of one input rate into another, for arrays of outputs.

    Parameters
    ----------
    rate_in, rate_out : float
        Frame rates in Hz.

    Attributes
    ----------
    identity : bool
        The rates are equal (as ``StreamResampler.identity_``).
    half : int
        :func:`kernel_half_width` (0 for identity).
    period : int
        Outputs after which the weights repeat bit for bit, 0 when they do not
        (or the period is too long to tabulate).
    table : (period, K) float array or None
        The weights of outputs ``0 .. period - 1``.
    """

    def __init__(self, rate_in: float, rate_out: float) -> None:
        self.rate_in = rate_in
        self.rate_out = rate_out
        self.identity = rate_in == rate_out  # as StreamResampler.identity_
        self.half = 0 if self.identity else kernel_half_width(rate_in, rate_out)
        self.taps = np.arange(-self.half, self.half + 1, dtype=np.intp)
        self.ratio = rate_in / rate_out
        self.period = 0
        self.table: FloatArray | None = None
        if not self.identity:
            # When n * ratio is exact in floating point (a dyadic ratio with a small
            # numerator: 120/40, 100/40, 30/40, ...), the weights of output n depend on
            # n % period alone, bit for bit: look them up instead of evaluating the
            # Kaiser window per output.
            frac = Fraction(self.ratio)
            if frac.denominator <= _MAX_PERIOD and frac.numerator < 2**20:
                self.period = frac.denominator
                n = np.arange(self.period, dtype=np.intp)
                self.table = output_weights(n, rate_in, rate_out)[1]

    def n_outputs(self, n_in: IntArray) -> IntArray:
        """:func:`n_output_frames` for an array of input counts (0 where <= 0)."""
        # Same float operations, in the same order, as the scalar function.
        stop = np.floor((n_in - 1) * self.rate_out / self.rate_in + 1e-9).astype(np.intp) + 1
        out: IntArray = np.where(n_in > 0, stop, 0)
        return out

    def weights(self, n: IntArray) -> tuple[IntArray, FloatArray]:
        """``output_weights(n, rate_in, rate_out)``: (N, K) indices and weights."""
        if self.table is None:
            return output_weights(n, self.rate_in, self.rate_out)
        centre = n.astype(np.float64) * self.ratio
        base = np.floor(centre + 1e-9).astype(np.intp)
        index: IntArray = base[:, None] + self.taps[None, :]
        weight: FloatArray = self.table[n % self.period]
        return index, weight
