"""Window descriptors of latent curves: batch, and streaming for many streams.

A model has L latent spaces (one per class in motiond's default mode, one
shared space in the paper's mode). Every preprocessed frame is projected into
all of them, giving ``(L, Q)`` latent points. A window of W frames is
described by, per latent space:

``invariants``
    the four curve moment invariants of the window's latent curve
    (:mod:`motiond.models.invariants`). In ``scale="log"`` they are
    ``log m0, log(m1/m0^3), log(m2/m0^6)/2, log(m3/m0^9)/3``: the scale-free
    shape on a log scale, where ``m3`` of a nearly planar curve (close to 0)
    stays comparable, the exponents putting the three on one footing; in
    ``scale="raw"`` the paper's ``(m0, m1, m2, m3)``.
``centroid``
    the mean latent point of the window (where in the space the curve lies,
    which the invariants discard by design).
``fit``
    how well the space's GPDM explains the window's poses:
    ``log(mean_t e(t) + 1e-6)`` over the window's W frames, ``e(t)`` the
    per-frame fit cost (the projection graph's ``fit`` output,
    :func:`~motiond.trainer.gpdm.fit_costs`). The floor is added, not a
    clip, so the value stays smooth; 1e-6 lies below the costs a GPDM gives
    even its own training poses (6e-5 and up, medians 5e-4 to 1e-2, on
    CMU walk, golf and run; held-out frames 0.3 and up), where the float32
    graph still resolves them.

Everything is computed from *window sums*: per space the 10 moment sums of
the window's segments about the origin (layout
:data:`~motiond.models.invariants.SUM_NAMES`), the sum of its points and the
sum of its frames' *extras* (per-frame values beside the latent point: the
fit cost, E = 1; none, E = 0, without the ``fit`` block).
:func:`window_sums` computes them for whole curves (the trainer's
prototypes), :class:`WindowAccumulator` for many streams frame by frame with
O(1) work per frame; both feed :func:`window_descriptors`, so batch and
streaming descriptors are the same numbers up to rounding. The descriptors
are matched by :mod:`motiond.models.matching`.

:class:`WindowAccumulator` is what the daemon runs: its ``Pipeline``
(:mod:`motiond.daemon.pipeline`) feeds it every stream's latent frames, and
``motiond evaluate`` streams its files through that same ``Pipeline``.
Training runs :func:`window_sums`. The tests check the accumulator against
:func:`window_sums` for any interleaving and chunking of streams, and
:func:`window_sums` against per-window
:func:`~motiond.models.invariants.curve_invariants`. The single-curve sliding
and streaming forms of :mod:`motiond.models.invariants` (``sliding_invariants``,
``SlidingMoments``) take no part in recognition.

Sums are taken about the latent origin, not near the curve as
:mod:`motiond.models.invariants` takes them, because latent coordinates of a
model are O(1) around the origin (the training latents are centred) and one
fixed origin for every window of every stream lets the accumulator add each
new segment and subtract the leaving one without moving sums between origins.
The central moments then cancel about (|centroid| / spread)^2 of their digits,
and the batch prefix sums lose more on long curves: on the CMU trials the
features differ from per-window
:func:`~motiond.models.invariants.curve_invariants` by 1e-6 at most, but a
window that barely moves (spread 1e-5, a unit from the origin) after
thousands of frames loses its shape features. The accumulator's running sums
do not drift further: it recomputes them from its rings every
:data:`_RESYNC_FRAMES` (1024) frames.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from motiond.errors import SpecError
from motiond.models.invariants import (
    RULES,
    invariants_from_sums,
    scale_normalize,
    segment_moments,
    segment_terms,
)
from motiond.models.slots import slot_runs
from motiond.types import FloatArray, IntArray
from motiond.validation import check_int

__all__ = [
    "BLOCKS",
    "FIT_FLOOR",
    "SCALES",
    "DescriptorSpec",
    "WindowAccumulator",
    "WindowSums",
    "window_descriptors",
    "window_invariants",
    "window_sums",
]

#: Descriptor blocks, per latent space, in this order within a space.
BLOCKS: Final = ("invariants", "centroid", "fit")
#: How invariants enter the descriptor.
SCALES: Final = ("log", "raw")

# Floor of the logs: a window that does not move in a space (m0 = 0) gets a
# finite, very small value.
_LOG_FLOOR: Final = 1e-12
# Running sums are recomputed from their ring this often (frames), which
# bounds the rounding drift of add-new/subtract-old updates.
_RESYNC_FRAMES: Final = 1024
#: Added to a window's mean fit cost before its log (see the module docstring).
FIT_FLOOR: Final = 1e-6


@dataclass(frozen=True)
class DescriptorSpec:
    """How a window is described.

    Parameters
    ----------
    window : int
        W, frames per window (>= 2).
    hop : int
        Frames between consecutive windows of a stream (>= 1).
    blocks : tuple of str
        Blocks of :data:`BLOCKS` per latent space, in :data:`BLOCKS` order.
    scale : str
        ``"log"`` or ``"raw"`` invariants (see the module docstring).
    rule : str
        Discrete moment rule (:data:`~motiond.models.invariants.RULES`).
    """

    window: int
    hop: int
    blocks: tuple[str, ...] = ("invariants", "centroid")
    scale: str = "log"
    rule: str = "exact"

    def __post_init__(self) -> None:
        check_int("window", self.window, 2)
        check_int("hop", self.hop, 1)
        blocks = tuple(self.blocks)
        if not blocks or any(b not in BLOCKS for b in blocks) or len(set(blocks)) != len(blocks):
            raise SpecError(
                f"blocks must be distinct names among {BLOCKS}, got {list(self.blocks)}"
            )
        object.__setattr__(self, "blocks", tuple(b for b in BLOCKS if b in blocks))
        if self.scale not in SCALES:
            raise SpecError(f"scale must be one of {SCALES}, got {self.scale!r}")
        if self.rule not in RULES:
            raise SpecError(f"rule must be one of {RULES}, got {self.rule!r}")

    def width(self, n_spaces: int, n_latent: int) -> int:
        """G, descriptor length for L = ``n_spaces`` spaces of Q = ``n_latent`` dims."""
        per = {"invariants": 4, "centroid": n_latent, "fit": 1}
        return n_spaces * sum(per[b] for b in self.blocks)

    @property
    def n_extras(self) -> int:
        """E, the per-frame extras per space the blocks need (1 with ``fit``, else 0)."""
        return int("fit" in self.blocks)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (the bundle's manifest)."""
        return {
            "window": self.window,
            "hop": self.hop,
            "blocks": list(self.blocks),
            "scale": self.scale,
            "rule": self.rule,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DescriptorSpec:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(
                window=int(data["window"]),
                hop=int(data["hop"]),
                blocks=tuple(str(b) for b in data["blocks"]),
                scale=str(data["scale"]),
                rule=str(data["rule"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise SpecError(f"not a feature spec: {exc!r} in {dict(data)!r}") from exc


@dataclass(frozen=True)
class WindowSums:
    """Window sums of B windows in L latent spaces of Q dims.

    Attributes
    ----------
    moments : (B, L, 10) float array
        Moment sums of the window's W-1 segments about the origin.
    points : (B, L, Q) float array
        Sum of the window's W latent points.
    extras : (B, L, E) float array
        Sum of the window's W frames' extras (E = 0, the default, when
        there are none).
    """

    moments: FloatArray
    points: FloatArray
    extras: FloatArray = field(default_factory=lambda: np.zeros((0, 0, 0)))

    def __post_init__(self) -> None:
        b, n_sp = self.moments.shape[:2]
        if self.extras.size == 0 and self.extras.shape[:2] != (b, n_sp):
            object.__setattr__(self, "extras", np.zeros((b, n_sp, 0)))
        elif self.extras.shape[:2] != (b, n_sp):
            raise SpecError(
                f"extras must be ({b}, {n_sp}, E) like the moments, got {self.extras.shape}"
            )


def _as_latents(latents: ArrayLike) -> FloatArray:
    x = np.asarray(latents, dtype=np.float64)
    if x.ndim != 3:
        raise SpecError(f"latents must be (T, L, Q), got shape {x.shape}")
    if not np.isfinite(x).all():
        raise SpecError("latents contain NaN or infinite values")
    return x


def _as_extras(extras: ArrayLike | None, x: FloatArray) -> FloatArray:
    """Extras ``(T, L, E)`` beside latents ``(T, L, Q)``; None: E = 0."""
    if extras is None:
        return np.zeros((*x.shape[:2], 0))
    e = np.asarray(extras, dtype=np.float64)
    if e.ndim == 2:
        e = e[:, :, None]
    if e.ndim != 3 or e.shape[:2] != x.shape[:2]:
        raise SpecError(
            f"extras must be (T, L) or (T, L, E) beside latents of shape {x.shape}, "
            f"got shape {e.shape}"
        )
    if not np.isfinite(e).all():
        raise SpecError("extras contain NaN or infinite values")
    return e


def window_sums(
    latents: ArrayLike,
    window: int,
    hop: int,
    *,
    rule: str = "exact",
    extras: ArrayLike | None = None,
) -> WindowSums:
    """Window sums of every window of one stream's latent curves.

    Window j holds frames ``j*hop .. j*hop + window - 1``: the windows a
    stream completes at its frames ``window - 1 + j*hop``, as
    :class:`WindowAccumulator` emits them.

    Parameters
    ----------
    latents : (T, L, Q) float array
        The stream's latent points in every space.
    window, hop : int
        W and the hop in frames.
    rule : str
        Discrete moment rule.
    extras : (T, L, E) or (T, L) float array, optional
        Per-frame values beside the latent points (the fit cost); their
        window sums are ``extras`` of the result (E = 0 without).

    Returns
    -------
    WindowSums
        B = ``(T - W) // hop + 1`` windows (0 when T < W).
    """
    w = check_int("window", window, 2)
    h = check_int("hop", hop, 1)
    x = _as_latents(latents)
    ex = _as_extras(extras, x)
    t, n_spaces, q = x.shape
    n_win = 0 if t < w else (t - w) // h + 1
    if n_win == 0:
        return WindowSums(
            np.zeros((0, n_spaces, 10)),
            np.zeros((0, n_spaces, q)),
            np.zeros((0, n_spaces, ex.shape[2])),
        )
    # (L, T-1, 10) per-segment terms about the origin; prefix sums give each window.
    seg = segment_moments(np.moveaxis(x, 1, 0), rule)
    seg_prefix = np.zeros((n_spaces, t, 10))
    np.cumsum(seg, axis=1, out=seg_prefix[:, 1:])
    pt_prefix = np.zeros((t + 1, n_spaces, q))
    np.cumsum(x, axis=0, out=pt_prefix[1:])
    start = np.arange(n_win) * h
    end = start + w
    moments = np.moveaxis(seg_prefix[:, end - 1] - seg_prefix[:, start], 0, 1)
    ex_prefix = np.zeros((t + 1, n_spaces, ex.shape[2]))
    np.cumsum(ex, axis=0, out=ex_prefix[1:])
    return WindowSums(
        np.ascontiguousarray(moments),
        pt_prefix[end] - pt_prefix[start],
        ex_prefix[end] - ex_prefix[start],
    )


def _log(values: FloatArray) -> FloatArray:
    out: FloatArray = np.log(np.maximum(values, _LOG_FLOOR))
    return out


def window_descriptors(spec: DescriptorSpec, sums: WindowSums) -> FloatArray:
    """Descriptors of windows from their sums.

    Parameters
    ----------
    spec : DescriptorSpec
    sums : WindowSums
        B windows in L spaces.

    Returns
    -------
    (B, G) float array
        Per space, the blocks of ``spec.blocks`` in order; spaces one after
        another. G = ``spec.width(L, Q)``.
    """
    b = sums.moments.shape[0]
    parts: list[FloatArray] = []
    if "invariants" in spec.blocks:
        with np.errstate(over="ignore", invalid="ignore"):
            inv = invariants_from_sums(sums.moments)
        if spec.scale == "log":
            norm = scale_normalize(inv)
            inv = np.stack(
                [
                    _log(norm[..., 0]),
                    _log(norm[..., 1]),
                    0.5 * _log(norm[..., 2]),
                    _log(norm[..., 3]) / 3.0,
                ],
                axis=-1,
            )
        parts.append(inv)
    if "centroid" in spec.blocks:
        parts.append(sums.points / spec.window)
    if "fit" in spec.blocks:
        if sums.extras.shape[2] != 1:
            raise SpecError(
                f"the fit block needs one extra per frame (the fit cost), got "
                f"{sums.extras.shape[2]}; pass the projection's fit output as extras"
            )
        # max(., 0): a float32 cost of a perfectly explained frame can round below 0.
        parts.append(np.log(np.maximum(sums.extras / spec.window, 0.0) + FIT_FLOOR))
    out = np.concatenate(parts, axis=2).reshape(b, -1)
    if not np.isfinite(out).all():
        raise SpecError(
            "window descriptors are not finite (the latent curve overflowed); "
            "check the projection's output"
        )
    return out


def window_invariants(sums: WindowSums) -> FloatArray:
    """(B, L, 4) raw invariants (m0, m1, m2, m3) of each window in each space."""
    with np.errstate(over="ignore", invalid="ignore"):
        out: FloatArray = invariants_from_sums(sums.moments)
    return out


# --------------------------------------------------------------------------- streaming


class WindowAccumulator:
    """Window sums of many streams, updated with any number of latent frames per stream.

    Each stream lives in an integer slot. Per slot the accumulator keeps
    rings of the last W-1 segment terms and W points and their
    running sums, so a frame costs O(1) whatever W is, and a window's sums
    are ready the moment its last frame arrives. One :meth:`update` call
    takes all its frames in one vectorised pass (segmented running sums), so
    a stream sending many frames per call costs no more per frame than many
    streams sending one. When a call takes a slot past a multiple of
    :data:`_RESYNC_FRAMES` frames, the slot's running sums are recomputed
    from its rings, which bounds their rounding drift on endless streams.

    Parameters
    ----------
    window, hop : int
        W and the hop in frames: a slot completes a window at its frames
        ``W - 1, W - 1 + hop, ...`` (0-based, since open or reset).
    n_spaces, n_latent : int
        L and Q (Q = 3: the invariants are those of 3-D curves).
    n_extras : int
        E, per-frame extras per space (1 for the ``fit`` block's cost; 0,
        the default: none). They ride with the points: the same ring,
        running sums and resync.
    capacity : int
        Initial number of slots (grows by doubling).
    rule : str
        Discrete moment rule.
    """

    def __init__(
        self,
        window: int,
        hop: int,
        n_spaces: int,
        n_latent: int = 3,
        *,
        n_extras: int = 0,
        capacity: int = 64,
        rule: str = "exact",
    ) -> None:
        self.window = check_int("window", window, 2)
        self.hop = check_int("hop", hop, 1)
        self.n_spaces = check_int("n_spaces", n_spaces, 1)
        if n_latent != 3:
            raise SpecError(
                f"n_latent must be 3 (the invariants are those of 3-D curves), got {n_latent!r}"
            )
        self.n_latent = 3
        self.n_extras = check_int("n_extras", n_extras, 0)
        if rule not in RULES:
            raise SpecError(f"rule must be one of {RULES}, got {rule!r}")
        self.rule = rule
        self._cap = 0
        self._alloc(check_int("capacity", capacity, 1))

    def _alloc(self, cap: int) -> None:
        # The point ring and sums hold each frame's Q coordinates and then its E extras.
        w, n_sp, q = self.window, self.n_spaces, self.n_latent + self.n_extras

        def grow(old: NDArray[Any] | None, shape: tuple[int, ...], dtype: Any) -> NDArray[Any]:
            new = np.zeros((cap, *shape), dtype=dtype)
            if old is not None:
                new[: old.shape[0]] = old
            return new

        first = self._cap == 0
        self._count: IntArray = grow(None if first else self._count, (), np.intp)
        self._last: FloatArray = grow(None if first else self._last, (n_sp, q), np.float64)
        self._seg_ring: FloatArray = grow(
            None if first else self._seg_ring, (w - 1, n_sp, 10), np.float64
        )
        self._pt_ring: FloatArray = grow(None if first else self._pt_ring, (w, n_sp, q), np.float64)
        self._seg_sum: FloatArray = grow(None if first else self._seg_sum, (n_sp, 10), np.float64)
        self._pt_sum: FloatArray = grow(None if first else self._pt_sum, (n_sp, q), np.float64)
        self._cap = cap

    @property
    def capacity(self) -> int:
        """Slots currently allocated."""
        return self._cap

    def count(self, slot: int) -> int:
        """Frames the slot has received since it was opened or reset."""
        return int(self._count[slot])

    def reset(self, slot: int) -> None:
        """Forget a slot's frames (a new stream in the slot, or a gap)."""
        if slot < 0:
            raise SpecError(f"slot must be >= 0, got {slot}")
        if slot >= self._cap:
            self._alloc(max(2 * self._cap, slot + 1))
        self._count[slot] = 0
        self._seg_sum[slot] = 0.0
        self._pt_sum[slot] = 0.0

    def update(
        self, slots: ArrayLike, latents: ArrayLike, extras: ArrayLike | None = None
    ) -> tuple[IntArray, WindowSums]:
        """Append one latent frame per row; return the windows completed.

        Parameters
        ----------
        slots : (B,) int array
            The slot of each row; a slot may repeat, its rows in time order.
            Slots must have been :meth:`reset` (opened) first.
        latents : (B, L, Q) float array
        extras : (B, L, E) or (B, L) float array, optional
            Per-row extras (E = ``n_extras``; omit when 0).

        Returns
        -------
        rows : (n,) int array
            Rows of the input whose frame completed a window, in input order.
        sums : WindowSums
            The n windows' sums, row for row.
        """
        rows, _, sums = self.update_with_ends(slots, latents, extras)
        return rows, sums

    def update_with_ends(
        self, slots: ArrayLike, latents: ArrayLike, extras: ArrayLike | None = None
    ) -> tuple[IntArray, IntArray, WindowSums]:
        """:meth:`update`, also returning where in its slot each completed window ends.

        Parameters
        ----------
        slots : (B,) int array
        latents : (B, L, Q) float array
        extras : (B, L, E) or (B, L) float array, optional
            Each row's extras; required when ``n_extras`` > 0, refused
            otherwise.

        Returns
        -------
        rows : (n,) int array
        ends : (n,) int array
            The frame index, within its slot since it was opened or reset, of
            each completed window's last frame.
        sums : WindowSums
        """
        s = np.asarray(slots, dtype=np.intp).reshape(-1)
        x = _as_latents(latents)
        if x.shape[0] != s.shape[0] or x.shape[1:] != (self.n_spaces, self.n_latent):
            raise SpecError(
                f"expected {s.shape[0]} rows of ({self.n_spaces}, {self.n_latent}) latents, "
                f"got shape {x.shape}"
            )
        if (extras is None) != (self.n_extras == 0):
            raise SpecError(
                f"this accumulator takes {self.n_extras} extras per space; "
                + ("pass extras (the projection's fit output)" if extras is None else "pass none")
            )
        ex = _as_extras(extras, x)
        if ex.shape[2] != self.n_extras:
            raise SpecError(f"expected {self.n_extras} extras per space, got {ex.shape[2]}")
        n_lat = self.n_latent
        if s.size and (s.min() < 0 or s.max() >= self._cap):
            raise SpecError(f"slots must be opened (reset) before update; got {s.max()}")
        n_sp, q, w = self.n_spaces, n_lat + self.n_extras, self.window
        if s.size == 0:
            empty = WindowSums(
                np.zeros((0, n_sp, 10)), np.zeros((0, n_sp, n_lat)), np.zeros((0, n_sp, q - n_lat))
            )
            return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp), empty
        if self.n_extras:
            x = np.concatenate([x, ex], axis=2)
        # Slot-major order, each slot's rows in time order: then a slot's frames of this
        # call are consecutive rows and every running sum is one segmented cumsum.
        order = np.argsort(s, kind="stable")
        ss, xs = s[order], x[order]
        starts, counts, su = slot_runs(ss)
        run_start = np.repeat(starts, counts)
        rank = np.arange(ss.size) - run_start
        before = self._count[su]
        k = np.repeat(before, counts) + rank  # each row's frame index in its slot

        # Points: frame k enters, frame k - W leaves (from this call, or from the ring).
        flat_pts = self._pt_ring.reshape(-1, n_sp, q)
        leave = k - w
        old_pt = np.zeros_like(xs)
        from_ring = (leave >= 0) & (rank < w)
        old_pt[from_ring] = flat_pts[ss[from_ring] * w + leave[from_ring] % w]
        in_call = rank >= w
        old_pt[in_call] = xs[np.flatnonzero(in_call) - w]
        pt_run = self._running(xs - old_pt, starts, counts, self._pt_sum[su])

        # Segments: segment k (points k-1 -> k) enters, segment k - (W-1) leaves.
        prev = np.empty_like(xs)
        prev[1:] = xs[:-1]
        prev[starts] = self._last[su]
        terms = segment_terms(
            prev[..., 0], prev[..., 1], prev[..., 2], xs[..., 0], xs[..., 1], xs[..., 2], self.rule
        )
        new_seg = np.stack(terms, axis=-1)  # (B, L, 10)
        new_seg[k == 0] = 0.0  # a slot's first frame has no segment
        flat_seg = self._seg_ring.reshape(-1, n_sp, 10)
        old_seg = np.zeros_like(new_seg)
        seg_leave = k - (w - 1)  # >= 1 once the window is full
        from_ring = (seg_leave >= 1) & (rank < w - 1)
        old_seg[from_ring] = flat_seg[
            ss[from_ring] * (w - 1) + (seg_leave[from_ring] - 1) % (w - 1)
        ]
        in_call = rank >= w - 1
        old_seg[in_call] = new_seg[np.flatnonzero(in_call) - (w - 1)]
        seg_run = self._running(new_seg - old_seg, starts, counts, self._seg_sum[su])

        # State: the last W points and W-1 segments of each slot go into its rings.
        after = before + counts
        last_row = starts + counts - 1
        keep = k >= np.repeat(after, counts) - w
        flat_pts[ss[keep] * w + k[keep] % w] = xs[keep]
        keep = (k >= 1) & (k >= np.repeat(after, counts) - (w - 1))
        flat_seg[ss[keep] * (w - 1) + (k[keep] - 1) % (w - 1)] = new_seg[keep]
        self._pt_sum[su] = pt_run[last_row]
        self._seg_sum[su] = seg_run[last_row]
        self._last[su] = xs[last_row]
        self._count[su] = after
        # Recompute from the rings when a slot passes a multiple of _RESYNC_FRAMES.
        resync = su[(after // _RESYNC_FRAMES > before // _RESYNC_FRAMES) & (after >= w)]
        if resync.size:
            self._seg_sum[resync] = self._seg_ring[resync].sum(axis=1)
            self._pt_sum[resync] = self._pt_ring[resync].sum(axis=1)

        k1 = k + 1
        done = np.flatnonzero((k1 >= w) & ((k1 - w) % self.hop == 0))
        rows_in = order[done]
        back = np.argsort(rows_in, kind="stable")  # input order
        pts = pt_run[done][back]
        sums = WindowSums(seg_run[done][back], pts[..., :n_lat], pts[..., n_lat:])
        return rows_in[back], k[done][back], sums

    @staticmethod
    def _running(
        deltas: FloatArray, starts: IntArray, counts: IntArray, base: FloatArray
    ) -> FloatArray:
        """Each row's running sum: its slot's ``base`` plus the slot's deltas up to the row."""
        if deltas.shape[0] == base.shape[0]:
            # One row per slot (single-frame streams): exactly the one-step update.
            only: FloatArray = base + deltas
            return only
        # One cumsum over all slots, minus what earlier slots carried into each. The
        # carried totals are sums of window changes (plus the first windows of new
        # slots), so the rounding this adds is ~1e-16 x rows x slots of a window's
        # magnitude; the resync against the rings bounds it over time anyway.
        total = np.cumsum(deltas, axis=0)
        # Per slot, subtract what the cumsum carried over from the slots before it.
        carried = np.zeros_like(base)
        carried[1:] = total[starts[1:] - 1]
        out: FloatArray = total + np.repeat(base - carried, counts, axis=0)
        return out
