"""Nearest-prototype matching: distances, rejection thresholds, the bundle's arrays."""

from __future__ import annotations

import numpy as np
import pytest

from motiond.errors import NotFittedError, SpecError
from motiond.models.matching import UNKNOWN, PrototypeMatcher


def _clusters(rng: np.random.Generator) -> tuple[np.ndarray, list[str], list[str]]:
    centres = {"a": np.zeros(4), "b": np.full(4, 5.0), "c": np.array([5.0, -5, 0, 0])}
    x, y, g = [], [], []
    for label, c in centres.items():
        for trial in range(3):
            pts = c + rng.normal(scale=0.5, size=(20, 4))
            x.append(pts)
            y += [label] * 20
            g += [f"{label}{trial}"] * 20
    return np.vstack(x), y, g


def test_matcher_distances_equal_brute_force() -> None:
    rng = np.random.default_rng(6)
    x, y, g = _clusters(rng)
    m = PrototypeMatcher().fit(x, y, g)
    q = rng.normal(scale=3.0, size=(15, 4))
    d = m.class_distances(q)
    z = (x - x.mean(0)) / x.std(0)
    zq = (q - x.mean(0)) / x.std(0)
    for j, c in enumerate(m.classes_):
        pts = z[np.array(y) == c]
        want = np.sqrt(((zq[:, None, :] - pts[None]) ** 2).sum(-1)).min(1)
        np.testing.assert_allclose(d[:, j], want, rtol=1e-5, atol=1e-5)  # float32 matching
    match = m.match(q, reject=False)
    np.testing.assert_array_equal(match.nearest, d.argmin(1))
    sorted_d = np.sort(d, axis=1)
    np.testing.assert_allclose(match.margins, sorted_d[:, 1] - sorted_d[:, 0])
    assert match.top(0, 2)[0][0] == m.classes_[int(d[0].argmin())]
    for k in (1, 2, len(m.classes_) + 1):
        assert match.top_all(k) == [match.top(i, k) for i in range(len(q))]


def test_matcher_rejects_far_windows_and_keeps_near_ones() -> None:
    rng = np.random.default_rng(7)
    x, y, g = _clusters(rng)
    m = PrototypeMatcher(rejection_k=3.0).fit(x, y, g)
    near = m.match(np.array([[0.1, 0.0, -0.1, 0.0], [5.0, 5.1, 4.9, 5.0]]))
    assert near.labels == ["a", "b"]
    far = m.match(np.array([[40.0, -40.0, 40.0, -40.0]]))
    assert far.labels == [UNKNOWN]
    assert m.match(np.array([[40.0, -40.0, 40.0, -40.0]]), reject=False).labels[0] != UNKNOWN
    # Thresholds come from other trials of the class: positive, and about the cluster's size.
    assert np.all(m.thresholds_ > 0)
    assert np.all(m.thresholds_ < 3.0)


def test_thresholds_come_from_the_nearest_prototype_of_another_trial() -> None:
    # Class a: trials a0 and a1 of two prototypes each; class b: two trials of one
    # prototype. "max" scaling divides the columns by 10 and 1.
    x = np.array([[0.0, 0.0], [0.0, 0.1], [3.0, 0.0], [2.0, 0.1], [10.0, 0.0], [10.0, 1.0]])
    labels = ["a", "a", "a", "a", "b", "b"]
    groups = ["a0", "a0", "a1", "a1", "b0", "b1"]
    m = PrototypeMatcher(normalization="max", rejection_k=2.0).fit(x, labels, groups)
    np.testing.assert_array_equal(m.mean_, [0.0, 0.0])
    np.testing.assert_array_equal(m.scale_, [10.0, 1.0])
    # Scaled: a0 = (0, 0), (0, 0.1); a1 = (0.3, 0), (0.2, 0.1). Each prototype's
    # nearest one of the OTHER trial (its own trial's would be 0.1 away):
    near_a = np.array([np.hypot(0.2, 0.1), 0.2, 0.3, 0.2])
    np.testing.assert_allclose(m.calibration_[0], [near_a.mean(), near_a.std()])
    np.testing.assert_allclose(m.calibration_[1], [1.0, 0.0])
    np.testing.assert_allclose(m.thresholds_, [near_a.mean() + 2.0 * near_a.std(), 1.0])
    z = PrototypeMatcher(normalization="zscore").fit(x, labels, groups)
    np.testing.assert_allclose(z.mean_, x.mean(axis=0))
    np.testing.assert_allclose(z.scale_, x.std(axis=0))


def test_matcher_round_trips_through_arrays() -> None:
    rng = np.random.default_rng(8)
    x, y, g = _clusters(rng)
    m = PrototypeMatcher("max", 2.0).fit(x, y, g)
    m2 = PrototypeMatcher.from_arrays(m.to_arrays(), normalization="max", rejection_k=2.0)
    # The bundle's key is "center" (prototypes.npz); it holds mean_.
    np.testing.assert_array_equal(m.to_arrays()["center"], m.mean_)
    np.testing.assert_array_equal(m2.mean_, m.mean_)
    q = rng.normal(size=(9, 4))
    np.testing.assert_array_equal(m.class_distances(q), m2.class_distances(q))
    assert m2.classes_ == m.classes_
    arrays = m.to_arrays()
    arrays["thresholds"] = arrays["thresholds"][:1]
    with pytest.raises(SpecError, match="inconsistent"):
        PrototypeMatcher.from_arrays(arrays, normalization="max", rejection_k=2.0)


def test_matcher_errors() -> None:
    with pytest.raises(NotFittedError):
        PrototypeMatcher().class_distances(np.zeros((1, 2)))
    # Hyperparameters are checked by fit and from_arrays, not by the constructor.
    x = np.eye(3)
    for bad, match in (
        ({"normalization": "l1"}, "normalization"),
        ({"rejection_k": -1.0}, "rejection_k"),
        ({"rejection_k": np.nan}, "rejection_k"),
    ):
        unfitted = PrototypeMatcher(**bad)  # type: ignore[arg-type]
        with pytest.raises(SpecError, match=match):
            unfitted.fit(x, ["a", "b", "a"])
        arrays = PrototypeMatcher().fit(x, ["a", "b", "a"]).to_arrays()
        params = {"normalization": "zscore", "rejection_k": 5.0, **bad}
        with pytest.raises(SpecError, match=match):
            PrototypeMatcher.from_arrays(arrays, **params)  # type: ignore[arg-type]
    with pytest.raises(SpecError, match="reserved"):
        PrototypeMatcher().fit(np.zeros((2, 2)), ["a", UNKNOWN])
    m = PrototypeMatcher().fit(np.eye(3), ["a", "b", "a"])
    with pytest.raises(SpecError, match=r"\(n, 3\)"):
        m.class_distances(np.zeros((1, 2)))


@pytest.mark.parametrize("n_groups", [1, 7])
def test_calibration_in_blocks_equals_the_whole_distance_matrix(n_groups: int) -> None:
    # More prototypes in a class than one calibration block holds.
    rng = np.random.default_rng(3)
    n = 2500
    x = rng.normal(size=(n, 4))
    labels = ["a"] * (n - 5) + ["b"] * 5
    groups = [str(i % n_groups) for i in range(n)]
    m = PrototypeMatcher("zscore", 2.0).fit(x, labels, groups)
    z = (x - x.mean(axis=0)) / x.std(axis=0)
    for c, rows in (("a", slice(0, n - 5)), ("b", slice(n - 5, n))):
        p = z[rows]
        g = np.array(groups[rows])
        d = np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1))
        d[g[:, None] == g[None, :] if n_groups > 1 else np.eye(len(p), dtype=bool)] = np.inf
        near = d.min(axis=1)
        j = m.classes_.index(c)
        np.testing.assert_allclose(m.calibration_[j], (near.mean(), near.std()), rtol=1e-9)
