"""Curve moment invariants: properties, closed forms, rules, sliding and streaming forms."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from numpy.typing import NDArray

from motiond.errors import NotFittedError, SpecError
from motiond.models import invariants as inv_mod
from motiond.models.invariants import (
    RULES,
    SUM_NAMES,
    SlidingMoments,
    curve_invariants,
    invariants_from_sums,
    moment_sums,
    scale_normalize,
    segment_moments,
    shift_sums,
    sliding_invariants,
)

FloatArray = NDArray[np.float64]
SYMMETRIC_RULES = ("exact", "midpoint", "trapezoid")
FAST = settings(max_examples=60, deadline=None)


# --------------------------------------------------------------------------- helpers


def assert_inv_close(
    actual: FloatArray,
    expected: FloatArray,
    rtol: float,
    c_scale: float | FloatArray | None = None,
) -> None:
    """Compare invariants on their natural scales.

    m2 and m3 are polynomials of degree 2 and 3 in C, so rounding errors of
    size rtol*|C| show up in them as rtol*|C|^2 and rtol*|C|^3, not relative
    to m2 or m3 themselves (which can be ~0 for nearly planar curves). |C| is
    m1 by default; pass ``c_scale`` (e.g. :func:`c_scale_of`) when m1 itself
    may be ~0 (a curve whose measure is nearly a point mass).
    """
    a = np.asarray(actual, dtype=np.float64)
    e = np.asarray(expected, dtype=np.float64)
    assert a.shape == e.shape
    c = np.abs(e[..., 1]) if c_scale is None else np.broadcast_to(c_scale, e.shape[:-1])
    scale = np.stack([np.abs(e[..., 0]), c, c**2, c**3], axis=-1)
    err = np.abs(a - e)
    bad = err > rtol * scale + 1e-300
    assert not bad.any(), f"max scaled error {np.max(err / (scale + 1e-300)):.3g} > {rtol}"


def c_scale_of(curves: FloatArray) -> FloatArray:
    """Size of C's entries set by the geometry: length times squared extent.

    curves : (..., T, 3) -> (...,)
    """
    length = np.linalg.norm(np.diff(curves, axis=-2), axis=-1).sum(axis=-1)
    extent = np.abs(curves - curves.mean(axis=-2, keepdims=True)).max(axis=(-2, -1))
    return np.asarray(length * extent**2, dtype=np.float64)


def orthogonal(entries: FloatArray) -> FloatArray:
    """Q of the QR factorisation: orthogonal for any input, det +1 or -1."""
    q, _ = np.linalg.qr(entries.reshape(3, 3))
    return np.asarray(q, dtype=np.float64)


def random_walk(n: int, seed: int) -> FloatArray:
    return np.random.default_rng(seed).normal(size=(n, 3)).cumsum(axis=0)


def windows_of(curve: FloatArray, w: int, hop: int) -> FloatArray:
    view = np.lib.stride_tricks.sliding_window_view(curve, w, axis=0)  # (n, 3, w)
    return np.ascontiguousarray(view.transpose(0, 2, 1)[::hop])


def naive_sums(curve: FloatArray, rule: str) -> FloatArray:
    """Moment sums written out from the rule definitions, one segment at a time."""
    s0, s1, s2 = 0.0, np.zeros(3), np.zeros((3, 3))
    for a, b in itertools.pairwise(curve):
        w = b - a
        length = float(np.linalg.norm(w))
        c = (a + b) / 2
        if rule == "exact":
            first, second = length * c, length * (np.outer(c, c) + np.outer(w, w) / 12)
        elif rule == "midpoint":
            first, second = length * c, length * np.outer(c, c)
        elif rule == "trapezoid":
            first, second = length * c, length * (np.outer(a, a) + np.outer(b, b)) / 2
        else:
            first, second = length * a, length * np.outer(a, a)
        s0, s1, s2 = s0 + length, s1 + first, s2 + second
    return np.array([s0, *s1, s2[0, 0], s2[1, 1], s2[2, 2], s2[0, 1], s2[0, 2], s2[1, 2]])


def eig_invariants(sums: FloatArray) -> FloatArray:
    """(m0, m1, m2, m3) as elementary symmetric functions of C's eigenvalues."""
    s0, s1 = sums[0], sums[1:4]
    s2 = np.array(
        [[sums[4], sums[7], sums[8]], [sums[7], sums[5], sums[9]], [sums[8], sums[9], sums[6]]]
    )
    lam = np.linalg.eigvalsh(s2 - np.outer(s1, s1) / s0)
    return np.array(
        [s0, lam.sum(), lam[0] * lam[1] + lam[0] * lam[2] + lam[1] * lam[2], lam.prod()]
    )


coords = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
curves = arrays(np.float64, st.tuples(st.integers(2, 60), st.just(3)), elements=coords)
matrices = arrays(np.float64, (3, 3), elements=st.floats(-1.0, 1.0, allow_nan=False))
rules = st.sampled_from(RULES)


def nondegenerate(curve: FloatArray) -> FloatArray:
    """Skip curves of ~zero length; return the tolerance scale of C."""
    assume(np.linalg.norm(np.diff(curve, axis=0), axis=1).sum() > 0.5)
    return c_scale_of(curve)


# --------------------------------------------------------------------------- invariances


@FAST
@given(curves, matrices, rules)
def test_rotation_and_reflection_invariance(curve: FloatArray, m: FloatArray, rule: str) -> None:
    cs = nondegenerate(curve)
    q = orthogonal(m)
    np.testing.assert_allclose(q.T @ q, np.eye(3), atol=1e-12)
    expected = curve_invariants(curve, rule=rule)
    assert_inv_close(curve_invariants(curve @ q.T, rule=rule), expected, 1e-9, cs)


def test_reflections_are_exercised() -> None:
    q = orthogonal(np.array([[1.0, 0.2, 0.0], [0.1, -1.0, 0.3], [0.0, 0.4, 1.0]]))
    mirror = np.diag([1.0, 1.0, -1.0])
    curve = random_walk(30, 1)
    for r in (q, mirror, q @ mirror):
        assert_inv_close(curve_invariants(curve @ r.T), curve_invariants(curve), 1e-10)
    assert round(float(np.linalg.det(q @ mirror))) == -round(float(np.linalg.det(q)))


@FAST
@given(curves, arrays(np.float64, 3, elements=st.floats(-100.0, 100.0)), rules)
def test_translation_invariance(curve: FloatArray, offset: FloatArray, rule: str) -> None:
    cs = nondegenerate(curve)
    expected = curve_invariants(curve, rule=rule)
    assert_inv_close(curve_invariants(curve + offset, rule=rule), expected, 1e-9, cs)


@FAST
@given(curves, st.sampled_from(SYMMETRIC_RULES))
def test_reversal_invariance(curve: FloatArray, rule: str) -> None:
    cs = nondegenerate(curve)
    expected = curve_invariants(curve, rule=rule)
    assert_inv_close(curve_invariants(curve[::-1], rule=rule), expected, 1e-10, cs)


def test_paper_rule_is_not_reversal_invariant() -> None:
    # Forward: mass 1 at (0,0,0), mass 2 at (1,0,0) -> m1 = 2/3.
    # Reversed: mass 2 at (1,2,0), mass 1 at (1,0,0) -> m1 = 8/3.
    curve = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 2.0, 0.0]])
    fwd = curve_invariants(curve, rule="paper")
    rev = curve_invariants(curve[::-1], rule="paper")
    assert fwd[1] == pytest.approx(2 / 3)
    assert rev[1] == pytest.approx(8 / 3)
    assert fwd[0] == rev[0] == pytest.approx(3.0)


@FAST
@given(curves, st.floats(0.1, 10.0), rules)
def test_scaling(curve: FloatArray, s: float, rule: str) -> None:
    cs = nondegenerate(curve)
    base = curve_invariants(curve, rule=rule)
    scaled = curve_invariants(s * curve, rule=rule)
    assert_inv_close(scaled, base * np.array([s, s**3, s**6, s**9]), 1e-9, cs * s**3)
    # Normalised: m0 still scales by s, the other three do not change.
    norm = curve_invariants(curve, rule=rule, normalize=True)
    norm_scaled = curve_invariants(s * curve, rule=rule, normalize=True)
    assert_inv_close(norm_scaled, norm * np.array([s, 1, 1, 1]), 1e-9, cs / base[0] ** 3)
    np.testing.assert_array_equal(norm, scale_normalize(base))


# --------------------------------------------------------------------------- definitions


@pytest.mark.parametrize("rule", RULES)
def test_sums_match_the_rule_definitions(rule: str) -> None:
    curve = random_walk(25, 2) + 5.0
    np.testing.assert_allclose(moment_sums(curve, rule), naive_sums(curve, rule), rtol=1e-12)
    np.testing.assert_allclose(segment_moments(curve, rule).sum(axis=0), naive_sums(curve, rule))
    assert segment_moments(curve, rule).shape == (24, len(SUM_NAMES))


@pytest.mark.parametrize("rule", RULES)
def test_invariants_are_the_characteristic_polynomial_of_c(rule: str) -> None:
    for seed in range(5):
        curve = random_walk(30, seed)
        expected = eig_invariants(naive_sums(curve, rule))
        assert_inv_close(curve_invariants(curve, rule=rule), expected, 1e-11)


def test_exact_rule_is_the_limit_of_subdivision() -> None:
    # The 1/12 term is the line integral: subdivide every segment n times and take
    # midpoint sums; they converge to the exact rule with error O(1/n^2).
    curve = random_walk(12, 3)
    n = 200
    t = (np.arange(n) / n)[None, :, None]
    fine = (curve[:-1, None, :] + t * np.diff(curve, axis=0)[:, None, :]).reshape(-1, 3)
    fine = np.vstack([fine, curve[-1]])
    exact = curve_invariants(curve)
    assert_inv_close(curve_invariants(fine, rule="midpoint"), exact, 1.0 / n**2)
    assert_inv_close(curve_invariants(fine, rule="exact"), exact, 1e-10)


def test_shift_sums_and_origins() -> None:
    curve = random_walk(20, 4)
    origin = np.array([3.0, -2.0, 7.5])
    for rule in RULES:
        about_zero = moment_sums(curve, rule)
        np.testing.assert_allclose(
            moment_sums(curve, rule, origin=origin), shift_sums(about_zero, origin), rtol=1e-10
        )
        assert_inv_close(
            invariants_from_sums(about_zero), curve_invariants(curve, rule=rule), 1e-10
        )


def test_shapes_and_batching() -> None:
    batch = np.stack([random_walk(40, s) for s in range(6)])
    out = curve_invariants(batch)
    assert out.shape == (6, 4)
    np.testing.assert_allclose(out, np.stack([curve_invariants(c) for c in batch]), rtol=1e-13)
    assert curve_invariants(batch.reshape(2, 3, 40, 3)).shape == (2, 3, 4)
    assert curve_invariants(np.zeros((0, 40, 3))).shape == (0, 4)
    assert moment_sums(batch).shape == (6, 10)
    assert curve_invariants(batch.astype(np.float32)).dtype == np.float64


def test_degenerate_curves_give_zeros() -> None:
    for curve in (np.zeros((0, 3)), np.ones((1, 3)), np.full((5, 3), 2.5)):
        np.testing.assert_array_equal(curve_invariants(curve), np.zeros(4))
        np.testing.assert_array_equal(curve_invariants(curve, normalize=True), np.zeros(4))
    batch = np.stack([np.full((4, 3), 1.0), random_walk(4, 0)])
    out = curve_invariants(batch, normalize=True)
    np.testing.assert_array_equal(out[0], np.zeros(4))
    assert out[1, 0] > 0


def test_bad_inputs_raise_spec_error() -> None:
    with pytest.raises(SpecError, match="3-D points"):
        curve_invariants(np.zeros((10, 2)))
    with pytest.raises(SpecError, match="3-D points"):
        curve_invariants(np.zeros(10))
    with pytest.raises(SpecError, match="rule must be one of"):
        curve_invariants(np.zeros((10, 3)), rule="simpson")
    bad = random_walk(10, 0)
    bad[4, 1] = np.nan
    with pytest.raises(SpecError, match="NaN or infinite"):
        curve_invariants(bad)
    with pytest.raises(SpecError, match="overflowed"):
        curve_invariants(random_walk(10, 0) * 1e110)
    with pytest.raises(SpecError, match=r"\(\.\.\., 10\)"):
        invariants_from_sums(np.zeros(9))
    with pytest.raises(SpecError):
        scale_normalize(np.zeros(3))


# --------------------------------------------------------------------------- closed forms


def test_straight_segment() -> None:
    rng = np.random.default_rng(5)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    length = 3.7
    start = np.array([1.0, -2.0, 0.5])
    two = np.stack([start, start + length * d])
    expected = np.array([length, length**3 / 12, 0.0, 0.0])
    assert_inv_close(curve_invariants(two), expected, 1e-13)
    # Uneven collinear sampling changes nothing for the exact rule.
    t = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(size=50)]))
    many = start + length * t[:, None] * d
    assert_inv_close(curve_invariants(many), expected, 1e-12)
    # n equal segments: midpoint and paper see n point masses, trapezoid n+1 with
    # half-weight ends: variances L^2/12 (1 - 1/n^2) and L^2/12 (1 + 2/n^2).
    for n in (1, 2, 7):
        pts = start + length * np.linspace(0.0, 1.0, n + 1)[:, None] * d
        for rule, factor in (("midpoint", 1 - 1 / n**2), ("paper", 1 - 1 / n**2)):
            got = curve_invariants(pts, rule=rule)
            assert got[1] == pytest.approx(length**3 / 12 * factor, abs=1e-12)
        got = curve_invariants(pts, rule="trapezoid")
        assert got[1] == pytest.approx(length**3 / 12 * (1 + 2 / n**2), rel=1e-12)


def _rigid(curve: FloatArray, seed: int) -> FloatArray:
    rng = np.random.default_rng(seed)
    return curve @ orthogonal(rng.normal(size=9)).T + rng.normal(size=3) * 10


@pytest.mark.parametrize("n_sides", [3, 4, 7, 100])
def test_regular_polygon_exact_closed_form(n_sides: int) -> None:
    # Side s = 2 r sin(pi/N) at distance h = r cos(pi/N) from the centre; by
    # symmetry C = (m1/2) I in the plane: m1 = N s (h^2 + s^2/12), m2 = m1^2/4.
    r = 1.3
    t = 2 * np.pi * np.arange(n_sides + 1) / n_sides
    poly = _rigid(np.stack([r * np.cos(t), r * np.sin(t), 0 * t], axis=1), n_sides)
    s, h = 2 * r * math.sin(math.pi / n_sides), r * math.cos(math.pi / n_sides)
    m1 = n_sides * s * (h**2 + s**2 / 12)
    assert_inv_close(curve_invariants(poly), np.array([n_sides * s, m1, m1**2 / 4, 0.0]), 1e-12)


def test_circle_limit() -> None:
    # Chords shorten the inscribed polygon by O(1/N^2): m1 is off by
    # (5/6) pi^2 / N^2 and m2 by twice that, so 20 / N^2 bounds them.
    r, n = 0.8, 2000
    t = 2 * np.pi * np.arange(n + 1) / n
    circle = _rigid(np.stack([r * np.cos(t), r * np.sin(t), 0 * t], axis=1), 11)
    expected = np.array([2 * np.pi * r, 2 * np.pi * r**3, np.pi**2 * r**6, 0.0])
    assert_inv_close(curve_invariants(circle), expected, 20.0 / n**2)


def test_helix_closed_form() -> None:
    # x = r cos t, y = r sin t, z = c t over n full turns, length L:
    # mu200 = mu020 = r^2 L / 2, mu002 = L (2 pi n c)^2 / 12, mu011 = -r c L, others 0.
    r, c, turns, n = 1.5, 0.4, 2, 20000
    t = np.linspace(0.0, 2 * np.pi * turns, n)
    helix = _rigid(np.stack([r * np.cos(t), r * np.sin(t), c * t], axis=1), 12)
    length = 2 * np.pi * turns * math.hypot(r, c)
    cmat = np.array(
        [
            [r * r * length / 2, 0.0, 0.0],
            [0.0, r * r * length / 2, -r * c * length],
            [0.0, -r * c * length, length * (2 * np.pi * turns * c) ** 2 / 12],
        ]
    )
    m2 = (np.trace(cmat) ** 2 - np.trace(cmat @ cmat)) / 2
    expected = np.array([length, np.trace(cmat), m2, np.linalg.det(cmat)])
    got = curve_invariants(helix)
    # Sampling error O(h^2), h = 2 pi turns / n; measured ~2e-7 relative at n = 20000.
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    assert expected[3] > 0.1 * expected[1] ** 3 / 27  # genuinely non-planar


# --------------------------------------------------------------------------- rules compared


def _smooth_curves() -> dict[str, tuple[bool, Callable[[int], FloatArray]]]:
    def helix(t: FloatArray) -> FloatArray:
        return np.stack([1.5 * np.cos(t), 1.5 * np.sin(t), 0.4 * t], axis=1)

    def saddle(t: FloatArray) -> FloatArray:
        return np.stack([np.cos(t), np.sin(t), 0.5 * np.cos(2 * t)], axis=1)

    def trefoil(t: FloatArray) -> FloatArray:
        x = np.sin(t) + 2 * np.sin(2 * t)
        return np.stack([x, np.cos(t) - 2 * np.cos(2 * t), -np.sin(3 * t)], axis=1)

    def open_arc(t: FloatArray) -> FloatArray:
        u = t * 1.5 / (2 * np.pi)
        return np.stack([u, u**2, np.sin(3 * u)], axis=1)

    # name -> (curvy: several radians of turning per 40 samples, parametrisation)
    return {
        "helix": (True, lambda n: helix(np.linspace(0, 4 * np.pi, n))),
        "saddle": (True, lambda n: saddle(np.linspace(0, 2 * np.pi, n))),
        "trefoil": (True, lambda n: trefoil(np.linspace(0, 2 * np.pi, n))),
        "open_arc": (False, lambda n: open_arc(np.linspace(0, 2 * np.pi, n))),
    }


def _rule_errors() -> dict[str, dict[str, FloatArray]]:
    errors: dict[str, dict[str, FloatArray]] = {}
    for name, (_, make) in _smooth_curves().items():
        dense = curve_invariants(make(200_001))
        errors[name] = {
            rule: np.abs(curve_invariants(make(40), rule=rule) / dense - 1) for rule in RULES
        }
    return errors


@pytest.fixture(scope="module")
def rule_errors() -> dict[str, dict[str, FloatArray]]:
    return _rule_errors()


def test_rules_share_m0(rule_errors: dict[str, dict[str, FloatArray]]) -> None:
    for errs in rule_errors.values():
        for rule in RULES:
            assert errs[rule][0] == pytest.approx(errs["exact"][0], rel=1e-9)


def test_exact_beats_midpoint_at_40_points(rule_errors: dict[str, dict[str, FloatArray]]) -> None:
    # Relative error against the dense curve, m1..m3; holds on every curve tried.
    for name, errs in rule_errors.items():
        assert (errs["exact"][1:] < errs["midpoint"][1:]).all(), name


def test_exact_beats_paper_on_the_open_arc(rule_errors: dict[str, dict[str, FloatArray]]) -> None:
    errs = rule_errors["open_arc"]
    assert (errs["exact"][1:] < errs["paper"][1:]).all()
    assert (errs["exact"][1:] < errs["trapezoid"][1:]).all()


def test_trapezoid_and_paper_beat_exact_on_curvy_curves(
    rule_errors: dict[str, dict[str, FloatArray]],
) -> None:
    # Records a measured fact so that no docstring claims otherwise: on curves that
    # turn a lot between samples, the chord polygon lies inside the curve and has
    # smaller second moments; the trapezoid's larger w w^T weight (1/4 instead of
    # the polyline's 1/12), and the paper rule's point masses (equal to the
    # trapezoid's on a closed, uniformly sampled curve), happen to compensate.
    # "exact" is exact for the polyline, not for the smooth curve it samples.
    for name, (curvy, _) in _smooth_curves().items():
        if curvy:
            errs = rule_errors[name]
            assert (errs["trapezoid"][1:] < errs["exact"][1:]).all(), name
            assert (errs["paper"][1:] < errs["exact"][1:]).all(), name


# --------------------------------------------------------------------------- sliding windows


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize(("w", "hop"), [(2, 1), (40, 1), (40, 10), (17, 5), (40, 300)])
def test_sliding_equals_direct(rule: str, w: int, hop: int) -> None:
    curve = random_walk(3000, 7)
    wins = windows_of(curve, w, hop)
    got = sliding_invariants(curve, w, hop, rule=rule)
    expected = curve_invariants(wins, rule=rule)
    assert got.shape == ((3000 - w) // hop + 1, 4)
    # c_scale_of: with W = 2 the midpoint and paper rules see a point mass (m1 = 0).
    cs = c_scale_of(wins)
    assert_inv_close(got, expected, 1e-9, cs)
    got_n = sliding_invariants(curve, w, hop, rule=rule, normalize=True)
    assert_inv_close(got_n, scale_normalize(expected), 1e-9, cs / expected[:, 0] ** 3)


def test_sliding_long_drifting_curve_keeps_precision() -> None:
    curve = random_walk(100_000, 8) * 5 + 1e4
    got = sliding_invariants(curve, 40, 1)
    expected = curve_invariants(windows_of(curve, 40, 1))
    assert_inv_close(got, expected, 1e-9)


def test_sliding_edge_cases() -> None:
    curve = random_walk(50, 9)
    assert sliding_invariants(curve, 60).shape == (0, 4)
    assert_inv_close(sliding_invariants(curve, 50), curve_invariants(curve)[None], 1e-12)
    assert sliding_invariants(curve, 10, hop=100).shape == (1, 4)
    for bad in (1, 0, 2.5, True):
        with pytest.raises(SpecError, match="window"):
            sliding_invariants(curve, bad)  # type: ignore[arg-type]
    with pytest.raises(SpecError, match="hop"):
        sliding_invariants(curve, 10, hop=0)
    with pytest.raises(SpecError, match=r"\(T, 3\)"):
        sliding_invariants(np.stack([curve, curve]), 10)
    bad_curve = curve.copy()
    bad_curve[30] = np.inf
    with pytest.raises(SpecError, match="NaN or infinite"):
        sliding_invariants(bad_curve, 10)


# --------------------------------------------------------------------------- streaming


def _stream(
    curve: FloatArray, w: int, sizes: list[int], rule: str = "exact"
) -> tuple[SlidingMoments, NDArray[np.intp], FloatArray]:
    """Feed ``curve`` in chunks; return (end index, invariants) after each ready update."""
    sm = SlidingMoments(w, rule=rule)
    ends, values = [], []
    i = 0
    for k in sizes:
        if i >= len(curve):
            break
        sm.update(curve[i : i + k])
        i = min(len(curve), i + k)
        assert sm.n_seen == i
        if sm.ready:
            ends.append(i)
            values.append(sm.invariants())
    return sm, np.array(ends), np.array(values)


@pytest.mark.parametrize("rule", ["exact", "paper"])
def test_streaming_random_chunks_equal_batch(rule: str) -> None:
    w = 40
    curve = random_walk(100_000, 10)
    rng = np.random.default_rng(11)
    # Chunk sizes from 1 to beyond 2 W: single points, the array path, rebases
    # and the "chunk holds a whole window" restart.
    sizes = rng.integers(1, 2 * w + 10, size=10_000).tolist()
    sm, ends, values = _stream(curve, w, sizes, rule)
    batch = sliding_invariants(curve, w, 1, rule=rule)
    assert len(ends) > 2000
    assert_inv_close(values, batch[ends - w], 1e-8)
    assert sm._prefix.shape == (2 * w, 10)  # bounded memory


def test_streaming_point_by_point_many_rebases(monkeypatch: pytest.MonkeyPatch) -> None:
    w = 25
    curve = random_walk(20_000, 12) * 3
    rebases = []
    real_rebase = SlidingMoments._rebase

    def counting_rebase(self: SlidingMoments) -> None:
        rebases.append(self.n_seen)
        real_rebase(self)

    monkeypatch.setattr(SlidingMoments, "_rebase", counting_rebase)
    sm, ends, values = _stream(curve, w, [1] * len(curve))
    # Buffer of 2 W rows, W - 1 kept: one rebase per W + 1 points.
    assert len(rebases) == (len(curve) - 2 * w - 1) // (w + 1) + 1
    assert len(ends) == len(curve) - w + 1  # every hop of 1
    assert_inv_close(values, curve_invariants(windows_of(curve, w, 1)), 1e-8)
    # Stored prefix sums are about a recent point: they do not grow with the stream.
    early, _, _ = _stream(curve[:200], w, [1] * 200)
    late = np.abs(sm._prefix[: sm._n]).max()
    assert late < 100 * np.abs(early._prefix[: early._n]).max() + 1e-9


def test_streaming_far_from_origin() -> None:
    w = 40
    curve = random_walk(20_000, 13)
    offset = np.array([1e4, -1e4, 0.5e4])
    rng = np.random.default_rng(14)
    sizes = rng.integers(1, 12, size=5000).tolist()
    _, ends, values = _stream(curve + offset, w, sizes)
    assert_inv_close(values, curve_invariants(windows_of(curve, w, 1))[ends - w], 1e-8)


def test_streaming_api() -> None:
    curve = random_walk(100, 15)
    sm = SlidingMoments(10)
    with pytest.raises(NotFittedError, match="ready"):
        sm.invariants()
    for p in curve[:9]:
        sm.update(p)  # (3,) single points
    assert not sm.ready
    sm.update(curve[9])
    assert sm.ready
    np.testing.assert_allclose(sm.invariants(), curve_invariants(curve[:10]), rtol=1e-12)
    np.testing.assert_allclose(
        sm.invariants(normalize=True), curve_invariants(curve[:10], normalize=True), rtol=1e-10
    )
    before = sm.invariants()
    for bad in (np.zeros((2, 2)), np.zeros((0, 3)), np.zeros(4)):
        with pytest.raises(SpecError, match="shape"):
            sm.update(bad)
    nan_chunk = curve[10:13].copy()
    nan_chunk[1, 2] = np.nan
    with pytest.raises(SpecError, match="NaN"):
        sm.update(nan_chunk)
    with pytest.raises(SpecError, match="overflowed"):
        sm.update(curve[10:30] * 1e160)  # whole-window chunk: state restored
    with pytest.raises(SpecError, match="overflowed"):
        sm.update(curve[10] * 1e160)
    np.testing.assert_array_equal(sm.invariants(), before)  # state unchanged
    assert sm.n_seen == 10
    fresh = SlidingMoments(3)
    with pytest.raises(SpecError, match="overflowed"):
        fresh.update(curve[:2] * 1e160)  # first point accepted, then undone
    assert fresh.n_seen == 0
    fresh.update(curve[:3] * 1e40)  # sums fit in float64, m3 ~ (1e40)^9 does not
    with pytest.raises(SpecError, match="overflowed"):
        fresh.invariants()
    sm.reset()
    assert not sm.ready
    assert sm.n_seen == 0
    assert "window=10" in repr(sm)
    with pytest.raises(SpecError, match="window"):
        SlidingMoments(1)
    with pytest.raises(SpecError, match="rule"):
        SlidingMoments(10, rule="nope")


def test_streaming_degenerate_window() -> None:
    sm = SlidingMoments(5)
    sm.update(np.ones((8, 3)))
    np.testing.assert_array_equal(sm.invariants(), np.zeros(4))
    np.testing.assert_array_equal(sm.invariants(normalize=True), np.zeros(4))


def test_block_sizes_do_not_change_results(monkeypatch: pytest.MonkeyPatch) -> None:
    curve = random_walk(700, 16)
    batch = windows_of(curve, 30, 3)
    ref_batch, ref_slide = curve_invariants(batch), sliding_invariants(curve, 30, 3)
    monkeypatch.setattr(inv_mod, "_BLOCK_POINTS", 64)
    monkeypatch.setattr(inv_mod, "_SLIDE_SPAN_FACTOR", 1)
    assert_inv_close(curve_invariants(batch), ref_batch, 1e-12)
    assert_inv_close(sliding_invariants(curve, 30, 3), ref_slide, 1e-12)
