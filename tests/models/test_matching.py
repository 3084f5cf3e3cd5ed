"""Nearest-prototype matching: distances, rejection thresholds, the bundle's arrays."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motiond.errors import NotFittedError, SpecError
from motiond.models.matching import UNKNOWN, PrototypeMatcher, within_class_transform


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
        ({"metric": "cosine"}, "metric"),
        ({"shrinkage": 1.5}, "shrinkage"),
        ({"shrinkage": -0.1}, "shrinkage"),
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


def _mahalanobis(x: np.ndarray, y: list[str], q: np.ndarray) -> np.ndarray:
    """(n, C) within-class Mahalanobis distances, written out independently."""
    z = (x - x.mean(0)) / x.std(0)
    zq = (q - x.mean(0)) / x.std(0)
    labels = np.array(y)
    classes = list(dict.fromkeys(y))
    resid = np.vstack([z[labels == c] - z[labels == c].mean(0) for c in classes])
    within = resid.T @ resid / len(z)
    # The scale: mapped prototypes spread like z-scored columns (mean squared norm G).
    total = z.T @ z / len(z)
    scale = z.shape[1] / np.trace(np.linalg.solve(within, total))
    out = np.empty((len(q), len(classes)))
    for j, c in enumerate(classes):
        diff = zq[:, None, :] - z[labels == c][None]
        d2 = np.einsum("npg,gh,nph->np", diff, np.linalg.inv(within), diff)
        out[:, j] = np.sqrt(scale * d2.min(1))
    return out


def test_within_metric_is_the_scaled_within_class_mahalanobis_distance() -> None:
    rng = np.random.default_rng(11)
    x, y, g = _clusters(rng)
    x = x @ np.array([[3.0, 0, 0, 0], [2.0, 0.2, 0, 0], [0, 0, 1.0, 0.5], [0, 0, 0, 4.0]])
    m = PrototypeMatcher(metric="within").fit(x, y, g)
    q = x[::7] + rng.normal(scale=0.3, size=x[::7].shape)
    np.testing.assert_allclose(m.class_distances(q), _mahalanobis(x, y, q), rtol=2e-4, atol=2e-3)
    # Calibration and thresholds live in the mapped space.
    assert np.all(m.thresholds_ > 0)
    assert m.match(x[:5]).labels == [y[0]] * 5


def test_within_metric_tells_apart_what_euclidean_cannot() -> None:
    # Two correlated columns: within a class they move together, and the classes
    # differ by a small offset across that direction, smaller than the gaps
    # between prototypes along it.
    rng = np.random.default_rng(2)

    def sample(n: int) -> tuple[np.ndarray, list[str]]:
        s = rng.normal(scale=10.0, size=2 * n)
        offset = np.r_[np.zeros(n), np.full(n, 0.5)] + rng.normal(scale=0.05, size=2 * n)
        return np.c_[s, s + offset], ["a"] * n + ["b"] * n

    x, y = sample(30)
    g = [f"{c}{i % 3}" for i, c in enumerate(y)]
    q, want = sample(200)
    within = PrototypeMatcher(metric="within").fit(x, y, g).match(q, reject=False).labels
    euclid = PrototypeMatcher().fit(x, y, g).match(q, reject=False).labels
    acc = {k: np.mean(np.array(v) == np.array(want)) for k, v in (("w", within), ("e", euclid))}
    assert acc["w"] > 0.95
    assert acc["e"] < 0.8


def test_within_metric_fully_shrunk_ranks_as_euclidean() -> None:
    rng = np.random.default_rng(5)
    x, y, g = _clusters(rng)
    q = rng.normal(scale=3.0, size=(12, 4))
    d_e = PrototypeMatcher().fit(x, y, g).class_distances(q)
    d_w = PrototypeMatcher(metric="within", shrinkage=1.0).fit(x, y, g).class_distances(q)
    ratio = d_w / d_e
    np.testing.assert_allclose(ratio, ratio[0, 0], rtol=1e-3)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_within_metric_is_invariant_to_a_linear_map_of_the_descriptors(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x, y, g = _clusters(rng)
    a = rng.normal(size=(4, 4)) + 3.0 * np.eye(4)  # invertible, moderately conditioned
    shift = rng.normal(scale=5.0, size=4)
    q = rng.normal(scale=3.0, size=(10, 4))
    d = PrototypeMatcher(metric="within").fit(x, y, g).class_distances(q)
    d_mapped = PrototypeMatcher(metric="within").fit(x @ a + shift, y, g)
    np.testing.assert_allclose(d_mapped.class_distances(q @ a + shift), d, rtol=1e-3, atol=2e-3)


def test_within_transform_keeps_a_constant_column_at_unit_weight() -> None:
    rng = np.random.default_rng(4)
    z = np.hstack([rng.normal(size=(60, 3)), np.zeros((60, 1))])
    cls = np.repeat(np.arange(3), 20)
    t = within_class_transform(z, cls, 3)
    assert np.all(np.isfinite(t))
    # The constant direction is neither dropped nor blown up.
    e = np.eye(4)[3]
    assert 0.1 < np.linalg.norm(e @ t) < 10.0
    mapped = (z - z.mean(0)) @ t
    np.testing.assert_allclose(np.einsum("pg,pg->", mapped, mapped) / len(z), 4.0)


def test_within_metric_round_trips_and_old_arrays_match_euclidean() -> None:
    rng = np.random.default_rng(9)
    x, y, g = _clusters(rng)
    m = PrototypeMatcher(metric="within", shrinkage=0.2).fit(x, y, g)
    arrays = m.to_arrays()
    params = {"normalization": "zscore", "rejection_k": 5.0}
    back = PrototypeMatcher.from_arrays(arrays, metric="within", shrinkage=0.2, **params)
    q = rng.normal(size=(6, 4))
    np.testing.assert_array_equal(back.class_distances(q), m.class_distances(q))
    e = PrototypeMatcher().fit(x, y, g)
    old = {k: v for k, v in e.to_arrays().items() if k != "transform"}
    np.testing.assert_array_equal(
        PrototypeMatcher.from_arrays(old, **params).class_distances(q), e.class_distances(q)
    )
    arrays["transform"] = arrays["transform"][:2]
    with pytest.raises(SpecError, match="inconsistent"):
        PrototypeMatcher.from_arrays(arrays, metric="within", **params)


@pytest.mark.parametrize("metric", ["euclidean", "within"])
def test_neighbours_average_the_k_nearest_prototypes_of_each_class(metric: str) -> None:
    rng = np.random.default_rng(12)
    x, y, g = _clusters(rng)
    # Class "c" of only two prototypes: k larger than a class takes all of it.
    c_rows = [i for i, lab in enumerate(y) if lab == "c"][:2]
    keep = [i for i, lab in enumerate(y) if lab != "c"] + c_rows
    x, y, g = x[keep], [y[i] for i in keep], [g[i] for i in keep]
    q = rng.normal(scale=3.0, size=(11, 4))
    one = PrototypeMatcher(metric=metric).fit(x, y, g)
    m = PrototypeMatcher(metric=metric, neighbours=3).fit(x, y, g)
    np.testing.assert_array_equal(m.transform_, one.transform_)
    zq = ((q - one.mean_) / one.scale_) @ one.transform_
    mapped = one.prototypes_ @ one.transform_
    d = np.sqrt(((zq[:, None, :] - mapped[None]) ** 2).sum(-1))
    for j in range(len(m.classes_)):
        dc = np.sort(d[:, one.proto_class_ == j], axis=1)[:, :3]
        np.testing.assert_allclose(m.class_distances(q)[:, j], dc.mean(1), rtol=1e-4, atol=2e-3)
    # The thresholds: each prototype's mean distance to its 3 nearest of another trial.
    groups = np.array(g)[np.argsort([m.classes_.index(c) for c in y], kind="stable")]
    for j in range(len(m.classes_)):
        idx = np.flatnonzero(m.proto_class_ == j)
        dd = np.sqrt(((mapped[idx][:, None] - mapped[idx][None]) ** 2).sum(-1))
        gi = groups[idx]
        one_trial = len(set(gi)) < 2  # then only the prototype itself is left out
        dd[np.eye(len(idx), dtype=bool) if one_trial else gi[:, None] == gi[None, :]] = np.inf
        near = np.array([np.sort(row[np.isfinite(row)])[:3].mean() for row in dd])
        np.testing.assert_allclose(m.calibration_[j], (near.mean(), near.std()), rtol=1e-9)
    back = PrototypeMatcher.from_arrays(
        m.to_arrays(), normalization="zscore", rejection_k=5.0, metric=metric, neighbours=3
    )
    np.testing.assert_array_equal(back.class_distances(q), m.class_distances(q))
    with pytest.raises(SpecError, match="neighbours"):
        PrototypeMatcher(neighbours=0).fit(x, y, g)
