"""What the streaming pipeline emits: predictions and per-stream errors.

Plain values with no socket or encoding attached; :mod:`motiond.daemon.protocol`
turns them into wire messages and ``motiond evaluate`` reads them directly.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ErrorEvent", "Prediction"]


@dataclass(frozen=True)
class Prediction:
    """The classification of one window of one stream.

    Attributes
    ----------
    stream : str
        Stream id as the producer sent it.
    seq : int
        Per-stream output sequence number, 0, 1, 2, ... (a subscriber sees a
        gap when PUB dropped messages).
    time_start, time_end : float
        Time span of the window in the producer's clock (seconds): the time
        of the window's first and last frame, from the messages' timestamps.
    label : str
        The published class (after smoothing), or ``"unknown"``.
    raw_label : str
        The window's own nearest class before smoothing and rejection.
    distance : float
        Normalised distance from the window to the nearest prototype of
        ``raw_label``.
    margin : float
        Distance to the second-nearest class minus ``distance`` (>= 0;
        larger is surer).
    top : tuple of (str, float)
        The k nearest classes and their distances, nearest first.
    invariants : tuple of 4 float
        ``(m0, m1, m2, m3)`` of the window's latent curve in the latent
        space of ``raw_label``.
    frames : int
        Preprocessed frames the stream has produced so far (the window ends
        at this one).
    since : float or None
        Onset of the current published label: the ``time_end`` of the
        window that first published it (this one when the label just
        changed), in the same producer clock as ``time_end``; it stays while
        the label does. A stream's restart (a gap, a new declaration, a
        producer's new run) starts the label's run over.
    """

    stream: str
    seq: int
    time_start: float
    time_end: float
    label: str
    raw_label: str
    distance: float
    margin: float
    top: tuple[tuple[str, float], ...]
    invariants: tuple[float, float, float, float]
    frames: int
    since: float | None = None


@dataclass(frozen=True)
class ErrorEvent:
    """A rejected input, reported on the stream's ``error/<stream>/`` topic.

    Attributes
    ----------
    stream : str or None
        The stream the input claimed to belong to (None when the message was
        too broken to tell).
    reason : str
        Machine-readable reason, the same value as the
        ``motiond_messages_rejected_total`` label.
    detail : str
        What was expected, what came.
    seq : int or None
        The input message's sequence number, when it had one.
    """

    stream: str | None
    reason: str
    detail: str
    seq: int | None = None
