"""Window descriptors of latent curves and nearest-prototype matching.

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

Everything is computed from *window sums*: per space the 10 moment sums of
the window's segments about the origin (layout
:data:`~motiond.models.invariants.SUM_NAMES`) and the sum of its points.
:func:`window_sums` computes them for whole curves (the trainer),
:class:`WindowAccumulator` for many streams frame by frame with
O(1) work per frame (the daemon); both feed :func:`window_descriptors`, so batch
and streaming descriptors are the same numbers up to rounding. Sums are taken
about the latent origin: latent coordinates of a model are O(1) around it
(the training latents are centred). The central moments then cancel about
(|centroid| / spread)^2 of their digits, and the batch prefix sums lose more
on long curves: on the CMU trials the features differ from per-window
:func:`~motiond.models.invariants.curve_invariants` by 1e-6 at most, but a
window that barely moves (spread 1e-5, a unit from the origin) after
thousands of frames loses its shape features.

:class:`PrototypeMatcher` stores the descriptors of training windows (the
prototypes), normalises columns (z-score, or the paper's division by the
column maximum), and scores a window by its distance to the nearest
prototype of each class. Per-class rejection thresholds are calibrated on
the training windows: a class's threshold is ``mean + k std`` of its
prototypes' distances to the nearest prototype of the same class from
*another* trial (a window's neighbours in its own trial overlap it and would
make the threshold far too tight).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from motiond.errors import NotFittedError, SpecError
from motiond.models.invariants import (
    RULES,
    _segment_terms,
    invariants_from_sums,
    scale_normalize,
    segment_moments,
)
from motiond.models.slots import occurrence_rank, slot_runs

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

__all__ = [
    "BLOCKS",
    "SCALES",
    "UNKNOWN",
    "DescriptorSpec",
    "Match",
    "PrototypeMatcher",
    "WindowAccumulator",
    "WindowSums",
    "occurrence_rank",
    "window_descriptors",
    "window_sums",
]

#: Descriptor blocks, per latent space, in this order within a space.
BLOCKS: Final = ("invariants", "centroid")
#: How invariants enter the descriptor.
SCALES: Final = ("log", "raw")
#: Label of a window that no class claims.
UNKNOWN: Final = "unknown"

# Floor of the logs: a window that does not move in a space (m0 = 0) gets a
# finite, very small value.
_LOG_FLOOR: Final = 1e-12
# Running sums are recomputed from their ring this often (frames), which
# bounds the rounding drift of add-new/subtract-old updates.
_RESYNC_FRAMES: Final = 1024


def _check_positive(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise SpecError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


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
        _check_positive("window", self.window, 2)
        _check_positive("hop", self.hop, 1)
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
        per = {"invariants": 4, "centroid": n_latent}
        return n_spaces * sum(per[b] for b in self.blocks)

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
    """

    moments: FloatArray
    points: FloatArray


def _as_latents(latents: ArrayLike) -> FloatArray:
    x = np.asarray(latents, dtype=np.float64)
    if x.ndim != 3:
        raise SpecError(f"latents must be (T, L, Q), got shape {x.shape}")
    if not np.isfinite(x).all():
        raise SpecError("latents contain NaN or infinite values")
    return x


def window_sums(latents: ArrayLike, window: int, hop: int, *, rule: str = "exact") -> WindowSums:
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

    Returns
    -------
    WindowSums
        B = ``(T - W) // hop + 1`` windows (0 when T < W).
    """
    w = _check_positive("window", window, 2)
    h = _check_positive("hop", hop, 1)
    x = _as_latents(latents)
    t, n_spaces, q = x.shape
    n_win = 0 if t < w else (t - w) // h + 1
    if n_win == 0:
        return WindowSums(np.zeros((0, n_spaces, 10)), np.zeros((0, n_spaces, q)))
    # (L, T-1, 10) per-segment terms about the origin; prefix sums give each window.
    seg = segment_moments(np.moveaxis(x, 1, 0), rule)
    seg_prefix = np.zeros((n_spaces, t, 10))
    np.cumsum(seg, axis=1, out=seg_prefix[:, 1:])
    pt_prefix = np.zeros((t + 1, n_spaces, q))
    np.cumsum(x, axis=0, out=pt_prefix[1:])
    start = np.arange(n_win) * h
    end = start + w
    moments = np.moveaxis(seg_prefix[:, end - 1] - seg_prefix[:, start], 0, 1)
    return WindowSums(np.ascontiguousarray(moments), pt_prefix[end] - pt_prefix[start])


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
        capacity: int = 64,
        rule: str = "exact",
    ) -> None:
        self.window = _check_positive("window", window, 2)
        self.hop = _check_positive("hop", hop, 1)
        self.n_spaces = _check_positive("n_spaces", n_spaces, 1)
        if n_latent != 3:
            raise SpecError(
                f"n_latent must be 3 (the invariants are those of 3-D curves), got {n_latent!r}"
            )
        self.n_latent = 3
        if rule not in RULES:
            raise SpecError(f"rule must be one of {RULES}, got {rule!r}")
        self.rule = rule
        self._cap = 0
        self._alloc(_check_positive("capacity", capacity, 1))

    def _alloc(self, cap: int) -> None:
        w, n_sp, q = self.window, self.n_spaces, self.n_latent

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

    def update(self, slots: ArrayLike, latents: ArrayLike) -> tuple[IntArray, WindowSums]:
        """Append one latent frame per row; return the windows completed.

        Parameters
        ----------
        slots : (B,) int array
            The slot of each row; a slot may repeat, its rows in time order.
            Slots must have been :meth:`reset` (opened) first.
        latents : (B, L, Q) float array

        Returns
        -------
        rows : (n,) int array
            Rows of the input whose frame completed a window, in input order.
        sums : WindowSums
            The n windows' sums, row for row.
        """
        rows, _, sums = self.update_with_ends(slots, latents)
        return rows, sums

    def update_with_ends(
        self, slots: ArrayLike, latents: ArrayLike
    ) -> tuple[IntArray, IntArray, WindowSums]:
        """:meth:`update`, also returning where in its slot each completed window ends.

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
        if s.size and (s.min() < 0 or s.max() >= self._cap):
            raise SpecError(f"slots must be opened (reset) before update; got {s.max()}")
        n_sp, q, w = self.n_spaces, self.n_latent, self.window
        if s.size == 0:
            empty = WindowSums(np.zeros((0, n_sp, 10)), np.zeros((0, n_sp, q)))
            return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp), empty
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
        terms = _segment_terms(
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
        sums = WindowSums(seg_run[done][back], pt_run[done][back])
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


# --------------------------------------------------------------------------- matching


@dataclass(frozen=True)
class Match:
    """Nearest-prototype decisions for n windows.

    Attributes
    ----------
    labels : list of str
        The nearest class of each window, or :data:`UNKNOWN` when its
        distance is beyond that class's threshold (rejection on).
    nearest : (n,) int array
        Index into ``classes`` of the nearest class (before rejection).
    distances : (n, C) float array
        Distance to the nearest prototype of each class.
    margins : (n,) float array
        Second-nearest class distance minus the nearest (0 with one class).
    classes : tuple of str
    """

    labels: list[str]
    nearest: IntArray
    distances: FloatArray
    margins: FloatArray
    classes: tuple[str, ...]

    def top(self, i: int, k: int) -> list[tuple[str, float]]:
        """The k nearest classes of window i with their distances, nearest first."""
        order = np.argsort(self.distances[i], kind="stable")[:k]
        return [(self.classes[j], float(self.distances[i, j])) for j in order]

    def top_all(self, k: int) -> list[list[tuple[str, float]]]:
        """:meth:`top` of every window (one sort for all of them)."""
        order = np.argsort(self.distances, axis=1, kind="stable")[:, :k]
        dist = np.take_along_axis(self.distances, order, axis=1).tolist()
        names = self.classes
        return [
            [(names[j], d) for j, d in zip(row, drow, strict=True)]
            for row, drow in zip(order.tolist(), dist, strict=True)
        ]


@dataclass
class PrototypeMatcher:
    """Nearest prototype per class, with per-class rejection thresholds.

    Parameters
    ----------
    normalization : str
        ``"zscore"`` (columns centred and divided by their standard
        deviation over the prototypes; the default) or ``"max"`` (divided by
        the column's maximum absolute value, the paper's Table III).
    rejection_k : float
        Threshold of class c: mean + ``rejection_k`` std of the calibration
        distances of c's prototypes.

    Attributes
    ----------
    classes_ : tuple of C str
    center_, scale_ : (G,) float arrays
        The column normalisation.
    prototypes_ : (P, G) float array
        Normalised descriptors, sorted by class.
    proto_class_ : (P,) int array
        Class index of each prototype (non-decreasing).
    thresholds_ : (C,) float array
    calibration_ : (C, 2) float array
        Mean and std of each class's calibration distances.
    """

    normalization: str = "zscore"
    rejection_k: float = 5.0
    classes_: tuple[str, ...] = field(init=False, default=())
    center_: FloatArray = field(init=False, repr=False)
    scale_: FloatArray = field(init=False, repr=False)
    prototypes_: FloatArray = field(init=False, repr=False)
    proto_class_: IntArray = field(init=False, repr=False)
    thresholds_: FloatArray = field(init=False, repr=False)
    calibration_: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.normalization not in ("zscore", "max"):
            raise SpecError(f"normalization must be 'zscore' or 'max', got {self.normalization!r}")
        if not np.isfinite(self.rejection_k) or self.rejection_k < 0:
            raise SpecError(f"rejection_k must be a finite number >= 0, got {self.rejection_k}")

    def fit(
        self,
        features: ArrayLike,
        labels: Sequence[str],
        groups: Sequence[str] | None = None,
    ) -> PrototypeMatcher:
        """Store the prototypes and calibrate the thresholds.

        Parameters
        ----------
        features : (P, G) float array
            Descriptors of the training windows.
        labels : sequence of P str
            Their classes.
        groups : sequence of P str, optional
            Their trials (files). Thresholds are calibrated on distances to
            prototypes of other groups of the same class; a class with a
            single group uses its other prototypes instead.
        """
        x = np.asarray(features, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] < 1:
            raise SpecError(f"features must be a (P, G) array with P >= 1, got shape {x.shape}")
        if len(labels) != x.shape[0]:
            raise SpecError(f"{x.shape[0]} feature rows but {len(labels)} labels")
        if not np.isfinite(x).all():
            raise SpecError("features contain NaN or infinite values")
        grp = (
            [str(g) for g in groups] if groups is not None else [str(i) for i in range(len(labels))]
        )
        if len(grp) != x.shape[0]:
            raise SpecError(f"{x.shape[0]} feature rows but {len(grp)} groups")
        classes = tuple(dict.fromkeys(str(label) for label in labels))
        if UNKNOWN in classes:
            raise SpecError(f"{UNKNOWN!r} is reserved for rejected windows; rename that class")
        index = {c: i for i, c in enumerate(classes)}
        cls = np.array([index[str(label)] for label in labels], dtype=np.intp)
        order = np.argsort(cls, kind="stable")
        if self.normalization == "zscore":
            center = x.mean(axis=0)
            scale = x.std(axis=0)
        else:
            center = np.zeros(x.shape[1])
            scale = np.abs(x).max(axis=0)
        # A constant column carries no information: scale 1 keeps it at 0 distance.
        scale = np.where(scale > 1e-12, scale, 1.0)
        self.classes_ = classes
        self.center_ = center
        self.scale_ = scale
        self.prototypes_ = (x[order] - center) / scale
        self.proto_class_ = cls[order]
        self._segments()
        self.calibration_, self.thresholds_ = self._calibrate(np.array(grp)[order])
        return self

    def _segments(self) -> None:
        c = len(self.classes_)
        counts = np.bincount(self.proto_class_, minlength=c)
        if (counts == 0).any():
            raise SpecError("every class needs at least one prototype")
        self._starts = np.r_[0, np.cumsum(counts)[:-1]]
        # Matching runs in float32: twice the speed of float64 for the one
        # (n, G) x (G, P) product that dominates it; the squared distances keep
        # ~7 digits, far more than separates classes.
        self._proto32 = np.ascontiguousarray(self.prototypes_.T, dtype=np.float32)
        self._sq32 = np.einsum("pg,pg->p", self.prototypes_, self.prototypes_).astype(np.float32)

    def _calibrate(self, groups: NDArray[np.str_]) -> tuple[FloatArray, FloatArray]:
        c = len(self.classes_)
        calib = np.zeros((c, 2))
        for j in range(c):
            idx = np.flatnonzero(self.proto_class_ == j)
            p = self.prototypes_[idx]
            d = np.sqrt(np.maximum(_sq_dist(p, p), 0.0))
            g = groups[idx]
            same = g[:, None] == g[None, :]
            if len(set(g.tolist())) < 2:
                same = np.eye(len(idx), dtype=bool)
            if len(idx) < 2:
                calib[j] = (0.0, 0.0)
                continue
            d[same] = np.inf
            near = d.min(axis=1)
            near = near[np.isfinite(near)]
            calib[j] = (near.mean(), near.std())
        return calib, calib[:, 0] + self.rejection_k * calib[:, 1]

    def _check_fitted(self) -> None:
        if not self.classes_:
            raise NotFittedError("the PrototypeMatcher is not fitted; call fit() or from_arrays()")

    def class_distances(self, features: ArrayLike) -> FloatArray:
        """(n, C) distance from each window to the nearest prototype of each class.

        Computed in float32: the squared distances carry an absolute error of
        about 1e-7 times ``|z|^2 + |p|^2`` (G = 63 z-scored columns: ~1e-5),
        so a distance near 0 reads as up to ~0.005; class distances that
        decide anything are 1 or more.

        Parameters
        ----------
        features : (n, G) float array
            Unnormalised descriptors.
        """
        self._check_fitted()
        x = np.asarray(features, dtype=np.float64)
        g = self.prototypes_.shape[1]
        if x.ndim != 2 or x.shape[1] != g:
            raise SpecError(f"features must be (n, {g}), got shape {x.shape}")
        z = ((x - self.center_) / self.scale_).astype(np.float32)
        d2 = z @ self._proto32
        d2 *= -2.0
        d2 += self._sq32
        per_class = np.minimum.reduceat(d2, self._starts, axis=1).astype(np.float64)
        per_class += np.einsum("ng,ng->n", z, z, dtype=np.float64)[:, None]
        out: FloatArray = np.sqrt(np.maximum(per_class, 0.0))
        return out

    def match(self, features: ArrayLike, *, reject: bool = True) -> Match:
        """Decide n windows.

        Parameters
        ----------
        features : (n, G) float array
        reject : bool
            Apply the per-class thresholds.
        """
        d = self.class_distances(features)
        n = d.shape[0]
        nearest = np.argmin(d, axis=1) if n else np.zeros(0, dtype=np.intp)
        best = d[np.arange(n), nearest]
        second = np.partition(d, 1, axis=1)[:, 1] if d.shape[1] > 1 else best
        margins = second - best
        labels = [self.classes_[j] for j in nearest]
        if reject:
            beyond = best > self.thresholds_[nearest]
            labels = [UNKNOWN if b else lab for lab, b in zip(labels, beyond.tolist(), strict=True)]
        return Match(labels, nearest, d, margins, self.classes_)

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        """The fitted state as plain arrays (the bundle's ``prototypes.npz``)."""
        self._check_fitted()
        return {
            "classes": np.array(self.classes_, dtype=np.str_),
            "center": self.center_,
            "scale": self.scale_,
            "prototypes": self.prototypes_,
            "proto_class": self.proto_class_.astype(np.int64),
            "thresholds": self.thresholds_,
            "calibration": self.calibration_,
        }

    @classmethod
    def from_arrays(
        cls, arrays: Mapping[str, NDArray[Any]], *, normalization: str, rejection_k: float
    ) -> PrototypeMatcher:
        """Inverse of :meth:`to_arrays`."""
        need = (
            "classes",
            "center",
            "scale",
            "prototypes",
            "proto_class",
            "thresholds",
            "calibration",
        )
        missing = [k for k in need if k not in arrays]
        if missing:
            raise SpecError(f"prototype arrays lack {missing}")
        m = cls(normalization=normalization, rejection_k=rejection_k)
        m.classes_ = tuple(str(c) for c in arrays["classes"].tolist())
        m.center_ = np.asarray(arrays["center"], dtype=np.float64)
        m.scale_ = np.asarray(arrays["scale"], dtype=np.float64)
        m.prototypes_ = np.asarray(arrays["prototypes"], dtype=np.float64)
        m.proto_class_ = np.asarray(arrays["proto_class"], dtype=np.intp)
        m.thresholds_ = np.asarray(arrays["thresholds"], dtype=np.float64)
        m.calibration_ = np.asarray(arrays["calibration"], dtype=np.float64)
        g = m.prototypes_.shape[1] if m.prototypes_.ndim == 2 else -1
        c = len(m.classes_)
        if (
            g < 1
            or m.center_.shape != (g,)
            or m.scale_.shape != (g,)
            or m.proto_class_.shape != (m.prototypes_.shape[0],)
            or m.thresholds_.shape != (c,)
            or (m.proto_class_.size and (np.diff(m.proto_class_) < 0).any())
            or (m.proto_class_.size and (m.proto_class_.min() < 0 or m.proto_class_.max() >= c))
        ):
            raise SpecError("prototype arrays are inconsistent (shapes or class order)")
        m._segments()
        return m


def _sq_dist(a: FloatArray, b: FloatArray) -> FloatArray:
    out: FloatArray = (
        np.einsum("ig,ig->i", a, a)[:, None] - 2.0 * (a @ b.T) + np.einsum("jg,jg->j", b, b)
    )
    return out
