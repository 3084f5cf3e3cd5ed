"""Zero-order moment and second-order rotation invariants of 3-D curves.

The paper (Li et al., section III.C) describes a motion's 3-D latent curve
p_1..p_T by four numbers: its length ``m0 = M000`` and three invariants of
the 3x3 central second-moment matrix

    C = [[mu200, mu110, mu101],
         [mu110, mu020, mu011],
         [mu101, mu011, mu002]],

``m1 = trace C``, ``m2`` = sum of the principal 2x2 minors of C and
``m3 = det C``. They are the coefficients of the characteristic polynomial of
C, so rotations and reflections (C -> R C R^T) leave them unchanged; central
moments make them translation invariant. Scaling the curve by s multiplies
(m0, m1, m2, m3) by (s, s^3, s^6, s^9), so (m0, m1/m0^3, m2/m0^6, m3/m0^9)
are scale invariant except for m0 itself (:func:`scale_normalize`).

Discrete rules
--------------
Segment i joins a = p_i to b = p_{i+1}: vector w = b - a, length l = |w|,
midpoint c = (a + b)/2. Every rule is a per-segment contribution
(l, first-order sum, second-order sum), so one implementation serves whole
curves, prefix sums over sliding windows and streams:

``"exact"`` (default)
    The exact line integral along each straight segment (density 1):
    first = l c, second = l (c c^T + w w^T/12).
``"midpoint"``
    first = l c, second = l c c^T (drops l w w^T/12).
``"trapezoid"``
    Sample points weighted by half their adjacent segments' lengths:
    first = l c, second = l (a a^T + b b^T)/2 = l (c c^T + w w^T/4).
``"paper"``
    The paper's formulas taken literally, ``M100 = sum x_i D(i)`` with
    D(i) = |p_{i+1} - p_i| paired with its start point p_i:
    first = l a, second = l a a^T. Not invariant under reversal of the curve
    (the last point never carries weight, the first always does).

"exact" is the default because it is the moment of the polyline itself: the
invariances (rotation, reflection, translation, scale, reversal) hold exactly
for any sampling, densifying a straight stretch changes nothing, and the
closed forms of a segment already hold with 2 points. The other rules are
quadrature approximations of that polyline whose error depends on the sampling.
As an estimate of a smooth curve that the points sample, no rule is exact and
all share m0 (the chord length). With 40 samples of four smooth test curves
(tests/models/test_invariants.py), "exact" is closer to the dense curve than
"midpoint" on all four, and closest of all rules on a gently bending arc; on
the three that turn a lot between samples "trapezoid" and "paper" are closer
than "exact": the chord polygon lies inside the curve, and their heavier
weighting of the sample points happens to compensate.

Raw moment sums
---------------
Functions that return moment sums use a trailing axis of 10 numbers, in the
order of :data:`SUM_NAMES`::

    [M000, M100, M010, M001, M200, M020, M002, M110, M101, M011]

(zero order, first order x y z, second order xx yy zz xy xz yz) taken about
some origin. Invariants do not depend on that origin, but precision does:
``C = S2 - S1 S1^T / S0`` cancels when the origin is far from the curve, so
internally sums are taken about a point of (or near) the curve, and
:func:`shift_sums` moves sums between origins. The window sums of recognition
(:mod:`motiond.models.recognition`) are taken about the latent origin instead:
this module's curves may lie anywhere (mocap coordinates, a stream drifting
without end), whereas latent curves stay O(1) about the origin (the training
latents are centred), and one fixed origin lets the daemon add and subtract
the segments of many streams' windows without moving sums between origins.

Degenerate curves (fewer than 2 points, or of length 0) have all four
invariants 0, and their normalised invariants are 0 too.

What production runs
--------------------
Recognition (:mod:`motiond.models.recognition`) builds on :func:`segment_terms`,
:func:`segment_moments`, :func:`invariants_from_sums` and :func:`scale_normalize`:
training through ``window_sums``, the daemon (``motiond serve``, and ``motiond
evaluate``, which runs the daemon's socket-free ``Pipeline``) through
``WindowAccumulator``, which the tests check against ``window_sums``.
:func:`curve_invariants` describes whole curves (``motiond describe``) and is
the reference every other form is tested against. :func:`sliding_invariants`
(every window of one curve) and :class:`SlidingMoments` (the last window of one
3-D stream) are library forms that no motiond command runs.
"""

from __future__ import annotations

import math
from typing import Final, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from motiond.errors import NotFittedError, SpecError
from motiond.types import FloatArray
from motiond.validation import check_int

__all__ = [
    "RULES",
    "SUM_NAMES",
    "SlidingMoments",
    "curve_invariants",
    "invariants_from_sums",
    "moment_sums",
    "scale_normalize",
    "segment_moments",
    "segment_terms",
    "shift_sums",
    "sliding_invariants",
]

#: Discrete rules, see the module docstring; ``"exact"`` is the default.
RULES: Final = ("exact", "midpoint", "trapezoid", "paper")

#: Layout of the trailing axis of moment sums.
SUM_NAMES: Final = ("M000", "M100", "M010", "M001", "M200", "M020", "M002", "M110", "M101", "M011")

# Weight of l w w^T in a segment's second-order sum, for the rules whose first
# order sum is l c ("paper" is handled apart: it weights the start point).
_WW_WEIGHT: Final = {"exact": 1.0 / 12.0, "midpoint": 0.0, "trapezoid": 0.25}

# Batch work is cut into blocks of about this many points so that the dozens
# of temporaries per block stay in cache (faster than one pass: docs/decisions.md).
_BLOCK_POINTS: Final = 1 << 13
# Sliding windows: windows are grouped in blocks of about this many window
# lengths, each block with its own prefix sums about its own mean point. The
# absolute error of a window's sums is ~1e-16 times its block's moments, so
# blocks must stay close to the window's size (a global prefix sum over a long
# or drifting curve would lose digits with its length). A span of a few window
# lengths keeps the error relative to direct sums small at the speed of longer
# blocks, where a fixed span loses digits for short windows (figures:
# docs/decisions.md). Each block recomputes W - 1 overlapping segments.
_SLIDE_SPAN_FACTOR: Final = 4

# Why a window needs two points (the message of a bad window argument).
_WINDOW_WHY: Final = "a window of W points holds W-1 segments"

_F = TypeVar("_F", float, FloatArray)


# --------------------------------------------------------------------------- core formulas


def segment_terms(
    ax: _F, ay: _F, az: _F, bx: _F, by: _F, bz: _F, rule: str
) -> tuple[_F, _F, _F, _F, _F, _F, _F, _F, _F, _F]:
    """The 10 moment contributions of segments a -> b under a discrete rule.

    The single definition of every rule; used for whole curves, prefix sums,
    single stream updates and the daemon's window accumulator
    (:class:`~motiond.models.recognition.WindowAccumulator`) alike. No checks:
    callers validate ``rule`` and the coordinates.

    Parameters
    ----------
    ax, ay, az, bx, by, bz : float or (...) float arrays
        Coordinates of the start points a and end points b, about the origin
        the sums are to be taken about; arrays all of one shape.
    rule : str
        One of :data:`RULES`.

    Returns
    -------
    tuple of 10 floats or (...) float arrays
        The segments' contributions in the order of :data:`SUM_NAMES`.
    """
    wx = bx - ax
    wy = by - ay
    wz = bz - az
    length = (wx * wx + wy * wy + wz * wz) ** 0.5
    if rule == "paper":
        px, py, pz = ax, ay, az
        k = 0.0
    else:
        px = (ax + bx) * 0.5
        py = (ay + by) * 0.5
        pz = (az + bz) * 0.5
        k = _WW_WEIGHT[rule]
    lx = length * px
    ly = length * py
    lz = length * pz
    sxx = lx * px
    syy = ly * py
    szz = lz * pz
    sxy = lx * py
    sxz = lx * pz
    syz = ly * pz
    if k != 0.0:
        kx = (k * length) * wx
        ky = (k * length) * wy
        kz = (k * length) * wz
        sxx = sxx + kx * wx
        syy = syy + ky * wy
        szz = szz + kz * wz
        sxy = sxy + kx * wy
        sxz = sxz + kx * wz
        syz = syz + ky * wz
    return length, lx, ly, lz, sxx, syy, szz, sxy, sxz, syz


def _central_invariants(
    s0: _F, s1x: _F, s1y: _F, s1z: _F, sxx: _F, syy: _F, szz: _F, sxy: _F, sxz: _F, syz: _F
) -> tuple[_F, _F, _F]:
    """(m1, m2, m3) from raw sums; ``s0`` must be nonzero (callers guard it)."""
    gx = s1x / s0
    gy = s1y / s0
    gz = s1z / s0
    cxx = sxx - s1x * gx
    cyy = syy - s1y * gy
    czz = szz - s1z * gz
    cxy = sxy - s1x * gy
    cxz = sxz - s1x * gz
    cyz = syz - s1y * gz
    m1 = cxx + cyy + czz
    m2 = cxx * cyy + cxx * czz + cyy * czz - cxz * cxz - cxy * cxy - cyz * cyz
    m3 = (
        cxx * cyy * czz
        + 2.0 * cxy * cyz * cxz
        - cxx * cyz * cyz
        - cyy * cxz * cxz
        - czz * cxy * cxy
    )
    return m1, m2, m3


# --------------------------------------------------------------------------- validation


def _check_rule(rule: object) -> str:
    if not isinstance(rule, str) or rule not in RULES:
        raise SpecError(f"rule must be one of {RULES}, got {rule!r}; the default is 'exact'")
    return rule


def _as_points(curves: ArrayLike, name: str, *, single: bool) -> FloatArray:
    """``curves`` as a float64 array of shape (..., T, 3) (or (T, 3) when ``single``)."""
    try:
        arr = np.asarray(curves, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SpecError(f"{name} must be a numeric array of 3-D points: {exc}") from None
    want = "(T, 3)" if single else "(T, 3) or (B, T, 3)"
    if (arr.ndim != 2 if single else arr.ndim < 2) or arr.shape[-1] != 3:
        raise SpecError(
            f"{name} must be a {want} array of 3-D points, got shape {arr.shape}; the paper's "
            "invariants are defined for curves in R^3, so map the latent curve to 3 dimensions "
            "(or pad a 2-D curve with a zero column)"
        )
    return arr


def _raise_non_finite(points: FloatArray, what: str) -> None:
    bad = np.flatnonzero(~np.isfinite(points.reshape(-1, 3)).all(axis=1))
    if bad.size:
        raise SpecError(
            f"{what}: {bad.size} point(s) have NaN or infinite coordinates (first at flat point "
            f"index {int(bad[0])}); drop or interpolate them before computing moments"
        )
    raise SpecError(
        f"{what}: the moments overflowed (coordinates too large, max |x| = "
        f"{float(np.abs(points).max()):.3g}); rescale the curve first (the normalised "
        "invariants are scale invariant)"
    )


# --------------------------------------------------------------------------- moment sums


def _terms_of_points(q: FloatArray, rule: str) -> tuple[FloatArray, ...]:
    """Per-segment terms of curves ``q`` given coordinate-major, (3, ..., T) -> 10 x (..., T-1)."""
    a = q[..., :-1]
    b = q[..., 1:]
    return segment_terms(a[0], a[1], a[2], b[0], b[1], b[2], rule)


def _batch_sums(flat: FloatArray, rule: str, origin: FloatArray | None) -> FloatArray:
    """Sums (B, 10) of curves ``flat`` (B, T, 3), about ``origin`` (B, 3), or about each
    curve's mean point when ``origin`` is None (the precise choice for invariants)."""
    n, t = flat.shape[0], flat.shape[1]
    out = np.zeros((n, 10))
    if t < 2 or n == 0:
        return out
    step = max(1, _BLOCK_POINTS // t)
    # Weights over a curve's T point slots: slot T-1 holds the segment that runs
    # from one curve's last point to the next curve's first; weight 0 drops it.
    weights = np.ones(t)
    weights[-1] = 0.0
    # Non-finite or overflowing input is reported as a SpecError by the caller
    # (_finish); the arithmetic on the way stays quiet.
    with np.errstate(over="ignore", invalid="ignore"):
        for i in range(0, n, step):
            block = flat[i : i + step]
            b = block.shape[0]
            m = b * t
            # Coordinate-major, all curves of the block end to end: every operation
            # is then one long contiguous loop (faster than (b, T-1) slices:
            # docs/decisions.md).
            q = np.empty((3, b, t))
            q[...] = block.transpose(2, 0, 1)
            ref = q.mean(axis=2) if origin is None else origin[i : i + b].T
            q -= ref[:, :, None]
            terms = _terms_of_points(q.reshape(3, m), rule)  # 10 arrays, m - 1 segments
            stacked = np.empty((10, m))
            stacked[:, -1] = 0.0
            np.stack(terms, out=stacked[:, :-1])
            # One matrix-vector product sums all 10 terms of all curves of the block.
            out[i : i + b] = (stacked.reshape(10 * b, t) @ weights).reshape(10, b).T
    return out


def segment_moments(
    curves: ArrayLike, rule: str = "exact", *, origin: ArrayLike | None = None
) -> FloatArray:
    """Per-segment moment contributions of the discrete rule.

    Parameters
    ----------
    curves : (T, 3) or (..., T, 3) float array
        Points of one curve or of a batch of curves.
    rule : str
        One of :data:`RULES`.
    origin : (3,) or (..., 3) float array, optional
        Point about which the moments are taken; default the coordinate origin.

    Returns
    -------
    (..., T-1, 10) float array
        Contribution of each segment, layout :data:`SUM_NAMES`; summing over
        the segment axis gives :func:`moment_sums`.
    """
    rule = _check_rule(rule)
    pts = _as_points(curves, "curves", single=False)
    if origin is not None:
        pts = pts - np.asarray(origin, dtype=np.float64)[..., None, :]
    q = np.moveaxis(pts, -1, 0)
    if pts.shape[-2] < 2:
        return np.zeros((*pts.shape[:-2], 0, 10))
    return np.stack(_terms_of_points(q, rule), axis=-1)


def moment_sums(
    curves: ArrayLike, rule: str = "exact", *, origin: ArrayLike | None = None
) -> FloatArray:
    """Raw moment sums [M000, M100, ..., M011] of curves under a discrete rule.

    Parameters
    ----------
    curves : (T, 3) or (..., T, 3) float array
        Points of one curve or of a batch of curves.
    rule : str
        One of :data:`RULES`.
    origin : (3,) or (..., 3) float array, optional
        Point about which the moments are taken; default the coordinate
        origin, which gives the paper's M_ijk. For invariants prefer a point
        near the curve (its first point, say): it avoids cancellation.

    Returns
    -------
    (..., 10) float array
        Layout :data:`SUM_NAMES`; all zeros for a curve of fewer than 2 points.
    """
    rule = _check_rule(rule)
    pts = _as_points(curves, "curves", single=False)
    lead, t = pts.shape[:-2], pts.shape[-2]
    flat = pts.reshape(math.prod(lead), t, 3)
    if origin is None:
        org = np.zeros((flat.shape[0], 3))
    else:
        org = np.broadcast_to(np.asarray(origin, dtype=np.float64), (*lead, 3)).reshape(-1, 3)
    return _batch_sums(flat, rule, org).reshape(*lead, 10)


def shift_sums(sums: ArrayLike, offset: ArrayLike) -> FloatArray:
    """Re-express moment sums about a new origin.

    Parameters
    ----------
    sums : (..., 10) float array
        Sums about an origin o, layout :data:`SUM_NAMES` (any rule: every rule
        is the moment of a positive measure, so the usual formulas apply).
    offset : (3,) or (..., 3) float array
        The new origin minus the old, ``o' - o``.

    Returns
    -------
    (..., 10) float array
        Sums about o': ``S1' = S1 - S0 d``,
        ``S2' = S2 - S1 d^T - d S1^T + S0 d d^T``.
    """
    s = np.asarray(sums, dtype=np.float64)
    d = np.asarray(offset, dtype=np.float64)
    if s.shape[-1:] != (10,) or d.shape[-1:] != (3,):
        raise SpecError(
            f"shift_sums needs sums of shape (..., 10) and offset of shape (..., 3), "
            f"got {s.shape} and {d.shape}"
        )
    s0 = s[..., 0]
    s1 = s[..., 1:4]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    sx, sy, sz = s1[..., 0], s1[..., 1], s1[..., 2]
    out = np.empty(np.broadcast_shapes(s.shape, (*d.shape[:-1], 10)))
    out[..., 0] = s0
    out[..., 1:4] = s1 - s0[..., None] * d
    out[..., 4] = s[..., 4] - 2.0 * sx * dx + s0 * dx * dx
    out[..., 5] = s[..., 5] - 2.0 * sy * dy + s0 * dy * dy
    out[..., 6] = s[..., 6] - 2.0 * sz * dz + s0 * dz * dz
    out[..., 7] = s[..., 7] - sx * dy - dx * sy + s0 * dx * dy
    out[..., 8] = s[..., 8] - sx * dz - dx * sz + s0 * dx * dz
    out[..., 9] = s[..., 9] - sy * dz - dy * sz + s0 * dy * dz
    return out


# --------------------------------------------------------------------------- invariants


def invariants_from_sums(sums: ArrayLike) -> FloatArray:
    """(m0, m1, m2, m3) from raw moment sums.

    Parameters
    ----------
    sums : (..., 10) float array
        Layout :data:`SUM_NAMES`, about any origin (the result does not depend
        on it, only its rounding does: use an origin near the curve).

    Returns
    -------
    (..., 4) float array
        m0 = M000, m1 = tr C, m2 = sum of the principal 2x2 minors of C,
        m3 = det C, where C = S2 - S1 S1^T / S0 is the central second-moment
        matrix. Zeros where M000 == 0 (degenerate curves).
    """
    s = np.asarray(sums, dtype=np.float64)
    if s.shape[-1:] != (10,):
        raise SpecError(
            f"sums must have shape (..., 10) (layout {SUM_NAMES}), got {s.shape}; "
            "compute them with moment_sums"
        )
    s0 = s[..., 0]
    zero = s0 <= 0.0  # degenerate; NaN is not, so it propagates
    safe = np.where(zero, 1.0, s0)
    cols = [s[..., k] for k in range(1, 10)]
    m1, m2, m3 = _central_invariants(safe, *cols)
    out = np.empty((*s.shape[:-1], 4))
    out[..., 0] = s0
    out[..., 1] = m1
    out[..., 2] = m2
    out[..., 3] = m3
    out[zero] = 0.0
    return out


def scale_normalize(inv: ArrayLike) -> FloatArray:
    """Scale-invariant form (m0, m1/m0^3, m2/m0^6, m3/m0^9).

    Parameters
    ----------
    inv : (..., 4) float array
        Invariants (m0, m1, m2, m3).

    Returns
    -------
    (..., 4) float array
        m0 is kept as is (it carries the scale); rows with m0 == 0 give 0.
    """
    a = np.asarray(inv, dtype=np.float64)
    if a.shape[-1:] != (4,):
        raise SpecError(f"inv must have shape (..., 4) = (m0, m1, m2, m3), got {a.shape}")
    m0 = a[..., 0]
    zero = m0 <= 0.0  # degenerate; NaN is not, so it propagates
    c = 1.0 / np.where(zero, 1.0, m0) ** 3  # one power, reused: m0^6 and m0^9 by products
    out = np.empty_like(a)
    out[..., 0] = m0
    out[..., 1] = a[..., 1] * c
    out[..., 2] = a[..., 2] * c * c
    out[..., 3] = a[..., 3] * c * c * c
    out[zero] = 0.0
    return out


def _finish(sums: FloatArray, normalize: bool, points: FloatArray, what: str) -> FloatArray:
    with np.errstate(over="ignore", invalid="ignore"):
        inv = invariants_from_sums(sums)
    if not (np.isfinite(inv).all() and np.isfinite(sums).all()):
        _raise_non_finite(points, what)
    return scale_normalize(inv) if normalize else inv


def curve_invariants(
    curves: ArrayLike, *, rule: str = "exact", normalize: bool = False
) -> FloatArray:
    """The paper's four descriptors (m0, m1, m2, m3) of each curve.

    Parameters
    ----------
    curves : (T, 3) or (B, T, 3) float array
        One curve or a batch of curves of T points each (any leading batch
        shape (..., T, 3) works). Vectorised over the batch.
    rule : str
        Discrete rule, one of :data:`RULES`; default ``"exact"`` (the moments
        of the polyline itself, see the module docstring).
    normalize : bool
        Return (m0, m1/m0^3, m2/m0^6, m3/m0^9) instead (scale invariant but
        for m0).

    Returns
    -------
    (4,) or (B, 4) float array
        Zeros for degenerate curves (T < 2 or length 0).

    Raises
    ------
    SpecError
        If the points are not 3-D, the rule is unknown, or a coordinate is
        non-finite (or so large that the moments overflow).
    """
    rule = _check_rule(rule)
    pts = _as_points(curves, "curves", single=False)
    lead, t = pts.shape[:-2], pts.shape[-2]
    flat = pts.reshape(math.prod(lead), t, 3)
    sums = _batch_sums(flat, rule, None)
    return _finish(sums, normalize, pts, "curve_invariants").reshape(*lead, 4)


def sliding_invariants(
    curve: ArrayLike,
    window: int,
    hop: int = 1,
    *,
    rule: str = "exact",
    normalize: bool = False,
) -> FloatArray:
    """Invariants of every window of ``window`` points, hop ``hop``, from prefix sums.

    Window j holds points ``j*hop .. j*hop + window - 1`` (``window - 1``
    segments). Each window costs O(1) after one O(T) pass of per-segment
    contributions; the result equals :func:`curve_invariants` on each window
    up to rounding.

    Parameters
    ----------
    curve : (T, 3) float array
        One curve.
    window : int
        Points per window W, >= 2.
    hop : int
        Points between window starts, >= 1.
    rule : str
        One of :data:`RULES`.
    normalize : bool
        Scale-normalise as :func:`scale_normalize`.

    Returns
    -------
    (n_windows, 4) float array
        ``n_windows = (T - W) // hop + 1``; empty (0, 4) when T < W.
    """
    rule = _check_rule(rule)
    pts = _as_points(curve, "curve", single=True)
    w = check_int("window", window, 2, why=_WINDOW_WHY)
    h = check_int("hop", hop, 1, why="points between window starts")
    t = pts.shape[0]
    if t < w:
        return np.zeros((0, 4))
    n_win = (t - w) // h + 1
    # Blocks of ~4 W points, each with prefix sums about its own mean point
    # (see _SLIDE_SPAN_FACTOR); groups of blocks bound the temporaries.
    per_block = max(1, min(n_win, (_SLIDE_SPAN_FACTOR - 1) * w // h + 1))
    n_blocks = -(-n_win // per_block)
    group = max(1, _BLOCK_POINTS // ((per_block - 1) * h + w))
    sums = np.empty((10, n_blocks, per_block))
    with np.errstate(over="ignore", invalid="ignore"):
        _slide_blocks(pts, rule, w, h, per_block, group, sums)
    flat = sums.reshape(10, -1)[:, :n_win].T
    return _finish(flat, normalize, pts, "sliding_invariants")


def _slide_blocks(
    pts: FloatArray, rule: str, w: int, h: int, per_block: int, group: int, sums: FloatArray
) -> None:
    """Fill ``sums`` (10, n_blocks, per_block) with window sums, block by block."""
    t, n_blocks = pts.shape[0], sums.shape[1]
    span = (per_block - 1) * h + w
    local = np.arange(per_block) * h
    offsets = np.arange(span)
    for g0 in range(0, n_blocks, group):
        g1 = min(n_blocks, g0 + group)
        starts = np.arange(g0, g1) * (per_block * h)
        # Points past the end repeat the last one: zero-length segments, and only
        # windows beyond n_win ever reach them.
        idx = np.minimum(starts[:, None] + offsets, t - 1)
        q = np.ascontiguousarray(pts[idx].transpose(2, 0, 1))  # (3, blocks, span)
        q -= q.mean(axis=2, keepdims=True)
        prefix = np.zeros((g1 - g0, span))
        for k, term in enumerate(_terms_of_points(q, rule)):
            np.cumsum(term, axis=1, out=prefix[:, 1:])
            sums[k, g0:g1] = prefix[:, local + (w - 1)] - prefix[:, local]


# --------------------------------------------------------------------------- streaming


class SlidingMoments:
    """Invariants of the last ``window`` points of a stream, O(1) per query.

    One 3-D stream, for library use: the daemon's form (many streams, every
    latent space, windows on a hop) is
    :class:`~motiond.models.recognition.WindowAccumulator`.

    Keeps prefix sums of the per-segment contributions in a buffer of
    ``2 * window`` rows. When the buffer fills, the rows still needed are
    rebased: the oldest kept row is subtracted and the sums are moved
    (:func:`shift_sums`) to an origin at the latest point. Rebasing costs
    O(window) once per ``window + 1`` points (amortised O(1)), and keeps the
    stored values bounded by what ~2 windows of the curve hold, so precision
    does not degrade with stream length or with drift far from the origin.

    Parameters
    ----------
    window : int
        Points per window W, >= 2 (W - 1 segments).
    rule : str
        One of :data:`RULES`.

    Examples
    --------
    >>> sm = SlidingMoments(40)
    >>> for chunk in chunks:  # doctest: +SKIP
    ...     sm.update(chunk)
    ...     if sm.ready:
    ...         m = sm.invariants()
    """

    def __init__(self, window: int, *, rule: str = "exact") -> None:
        self._window = check_int("window", window, 2, why=_WINDOW_WHY)
        self._rule = _check_rule(rule)
        self._cap = 2 * self._window
        self._prefix = np.zeros((self._cap, 10))
        self.reset()

    @property
    def window(self) -> int:
        """Points per window."""
        return self._window

    @property
    def rule(self) -> str:
        """The discrete rule."""
        return self._rule

    @property
    def n_seen(self) -> int:
        """Points received since construction or the last :meth:`reset`."""
        return self._seen

    @property
    def ready(self) -> bool:
        """Whether a full window (at least ``window`` points) has been seen."""
        return self._seen >= self._window

    def reset(self) -> None:
        """Forget every point seen."""
        self._n = 0  # valid prefix rows; row j: sums over buffered points 0..j
        self._seen = 0
        self._ref = (0.0, 0.0, 0.0)  # origin of the stored sums (absolute coordinates)
        self._last = (0.0, 0.0, 0.0)  # latest point

    def __repr__(self) -> str:
        return f"SlidingMoments(window={self._window}, rule={self._rule!r}, n_seen={self._seen})"

    def update(self, points: ArrayLike) -> None:
        """Append points to the stream.

        Parameters
        ----------
        points : (K, 3) or (3,) float array
            K >= 1 new points in order (a (3,) array is one point).

        Raises
        ------
        SpecError
            On a wrong shape or non-finite values; the state is then unchanged.
        """
        pts = np.asarray(points, dtype=np.float64)
        if pts.shape == (3,):
            pts = pts[None, :]
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 1:
            raise SpecError(
                f"points must be one 3-D point of shape (3,) or K >= 1 points of shape (K, 3), "
                f"got shape {pts.shape}"
            )
        if not np.isfinite(pts).all():
            raise SpecError(
                "points contain NaN or infinite coordinates; drop or interpolate them before "
                "update() (a non-finite value would poison every later window)"
            )
        if self._seen == 0:
            self._start(pts[0])
            try:
                self._extend(pts[1:])
            except SpecError:
                self.reset()
                raise
            self._seen += 1
        else:
            self._extend(pts)

    def _extend(self, pts: FloatArray) -> None:
        """Append points after the first; on SpecError the state is as before."""
        k = pts.shape[0]
        if k == 0:
            return
        if k >= self._window:
            # The last window lies entirely inside this chunk: start afresh from it.
            saved = (self._prefix.copy(), self._n, self._ref, self._last)
            try:
                self._start(pts[-self._window])
                self._append(pts[1 - self._window :])
            except SpecError:
                self._prefix, self._n, self._ref, self._last = saved
                raise
        else:
            if self._n + k > self._cap:
                self._rebase()  # changes the representation only, never the window
            self._append(pts)
        self._seen += k

    def _start(self, point: FloatArray) -> None:
        x, y, z = point.tolist()
        self._ref = (x, y, z)
        self._last = (x, y, z)
        self._prefix[0] = 0.0
        self._n = 1

    def _append(self, pts: FloatArray) -> None:
        """Append prefix rows for ``pts`` (K, 3), K < capacity - n; checks overflow first."""
        n, k = self._n, pts.shape[0]
        rx, ry, rz = self._ref
        if k == 1:
            # One point, the common streaming case: plain floats are ~10x cheaper
            # than numpy calls on 1-element arrays; same formulas (segment_terms).
            lx, ly, lz = self._last
            x, y, z = pts[0].tolist()
            terms = segment_terms(lx - rx, ly - ry, lz - rz, x - rx, y - ry, z - rz, self._rule)
            if not all(map(math.isfinite, terms)):
                self._overflow(pts)
            self._prefix[n] = terms
            self._prefix[n] += self._prefix[n - 1]
        else:
            q = np.empty((3, k + 1))
            q[:, 0] = self._last
            q[:, 1:] = pts.T
            q -= np.array(self._ref)[:, None]
            with np.errstate(over="ignore", invalid="ignore"):
                rows = np.cumsum(np.stack(_terms_of_points(q, self._rule), axis=-1), axis=0)
                rows += self._prefix[n - 1]
            if not np.isfinite(rows).all():
                self._overflow(pts)
            self._prefix[n : n + k] = rows
        x, y, z = pts[-1].tolist()
        self._last = (x, y, z)
        self._n = n + k

    def _overflow(self, pts: FloatArray) -> None:
        raise SpecError(
            f"the moments overflowed (coordinates too large, max |x| = "
            f"{float(np.abs(pts).max()):.3g}); rescale the stream first"
        )

    def _rebase(self) -> None:
        """Keep the last window-1 rows, rebased to zero and to an origin at the last point."""
        keep = self._window - 1
        n = self._n
        rows = self._prefix[n - keep : n] - self._prefix[n - keep]
        offset = np.subtract(self._last, self._ref)
        self._prefix[:keep] = shift_sums(rows, offset)
        self._ref = self._last
        self._n = keep

    def invariants(self, normalize: bool = False) -> FloatArray:
        """(m0, m1, m2, m3) of the last ``window`` points, in O(1).

        Parameters
        ----------
        normalize : bool
            Scale-normalise as :func:`scale_normalize`.

        Returns
        -------
        (4,) float array

        Raises
        ------
        NotFittedError
            Before a full window has been seen (check :attr:`ready`).
        """
        if not self.ready:
            raise NotFittedError(
                f"SlidingMoments has seen {self._seen} of the {self._window} points a window "
                "needs; check .ready before calling invariants()"
            )
        n = self._n
        s = (self._prefix[n - 1] - self._prefix[n - self._window]).tolist()
        s0 = s[0]
        if s0 <= 0.0:
            return np.zeros(4)
        m1, m2, m3 = _central_invariants(*s)
        if not math.isfinite(m3):
            raise SpecError(
                "the invariants overflowed (m3 is of degree 9 in the coordinates); rescale the "
                "stream first"
            )
        if normalize:
            c = 1.0 / (s0 * s0 * s0)
            return np.array([s0, m1 * c, m2 * c * c, m3 * c * c * c])
        return np.array([s0, m1, m2, m3])
