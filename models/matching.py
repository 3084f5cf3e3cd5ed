"""Nearest-prototype matching of window descriptors, with per-class rejection.

:class:`PrototypeMatcher` stores the descriptors of training windows (the
prototypes; :mod:`motiond.models.recognition` computes them), normalises
columns (z-score, or the paper's division by the column maximum), and scores
a window by its distance to each class: the mean distance to the class's
``neighbours`` nearest prototypes (1: the nearest prototype). The
distance is Euclidean in the normalised columns, or (``metric="within"``)
Euclidean after a linear map learned from the prototypes,
:func:`within_class_transform`: the pooled within-class covariance's inverse
square root (the Mahalanobis distance of linear discriminant analysis), so
that directions along which windows of one class vary little count more
than directions along which every class spreads. Per-class
rejection thresholds are calibrated on the training windows: a class's
threshold is ``mean + k std`` of its prototypes' distances to the nearest
prototype of the same class from *another* trial (a window's neighbours in
its own trial overlap it and would make the threshold far too tight). A
window beyond the threshold of its nearest class is labelled :data:`UNKNOWN`.

Training fits the matcher and writes it into the bundle's ``prototypes.npz``
(:meth:`PrototypeMatcher.to_arrays`); the daemon reads it back
(:meth:`PrototypeMatcher.from_arrays`) and matches every completed window.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from motiond.errors import NotFittedError, SpecError
from motiond.types import FloatArray, IntArray

__all__ = [
    "METRICS",
    "NORMALIZATIONS",
    "UNKNOWN",
    "Match",
    "PrototypeMatcher",
    "within_class_transform",
]

#: Label of a window that no class claims.
UNKNOWN: Final = "unknown"
#: Column normalisations of :class:`PrototypeMatcher`.
NORMALIZATIONS: Final = ("zscore", "max")
#: Distances of :class:`PrototypeMatcher`.
METRICS: Final = ("euclidean", "within")
#: Prototypes per block of the threshold calibration's distances.
_CALIBRATION_ROWS: Final = 1024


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
        One of :data:`NORMALIZATIONS`: ``"zscore"`` (columns centred and
        divided by their standard deviation over the prototypes; the default)
        or ``"max"`` (divided by the column's maximum absolute value, the
        paper's Table III).
    rejection_k : float
        Threshold of class c: mean + ``rejection_k`` std of the calibration
        distances of c's prototypes.
    metric : str
        One of :data:`METRICS`: ``"euclidean"`` (distances between
        normalised descriptors) or ``"within"`` (after
        :func:`within_class_transform`, learned from the prototypes).
    shrinkage : float
        In [0, 1]: with ``"within"``, how far the within-class covariance is
        pulled towards a multiple of the identity (0: not at all; 1: the
        Euclidean distance, up to scale).
    neighbours : int
        k >= 1: a window's distance to a class is the mean of its distances
        to the class's k nearest prototypes (all of them in a class of fewer;
        1: the nearest prototype). Thresholds are calibrated the same way.

    All are checked by :meth:`fit` and :meth:`from_arrays`, not on
    construction (the scikit-learn convention).

    Attributes
    ----------
    classes_ : tuple of C str
    mean_ : (G,) float array
        Subtracted from every descriptor column: the mean of the training
        descriptors (``"zscore"``), or zeros (``"max"``). Stored in the
        bundle under the key ``"center"``.
    scale_ : (G,) float array
        Divides every centred column.
    prototypes_ : (P, G) float array
        Normalised descriptors, sorted by class.
    transform_ : (G, G) float array
        Distances are taken between normalised descriptors times this
        matrix: the identity (``"euclidean"``) or
        :func:`within_class_transform` of the prototypes (``"within"``).
    proto_class_ : (P,) int array
        Class index of each prototype (non-decreasing).
    thresholds_ : (C,) float array
    calibration_ : (C, 2) float array
        Mean and std of each class's calibration distances.
    """

    normalization: str = "zscore"
    rejection_k: float = 5.0
    metric: str = "euclidean"
    shrinkage: float = 0.0
    neighbours: int = 1
    classes_: tuple[str, ...] = field(init=False, default=())
    mean_: FloatArray = field(init=False, repr=False)
    scale_: FloatArray = field(init=False, repr=False)
    prototypes_: FloatArray = field(init=False, repr=False)
    transform_: FloatArray = field(init=False, repr=False)
    proto_class_: IntArray = field(init=False, repr=False)
    thresholds_: FloatArray = field(init=False, repr=False)
    calibration_: FloatArray = field(init=False, repr=False)

    def _check_params(self) -> None:
        if self.normalization not in NORMALIZATIONS:
            raise SpecError(
                f"normalization must be one of {NORMALIZATIONS}, got {self.normalization!r}"
            )
        if not np.isfinite(self.rejection_k) or self.rejection_k < 0:
            raise SpecError(f"rejection_k must be a finite number >= 0, got {self.rejection_k}")
        if self.metric not in METRICS:
            raise SpecError(f"metric must be one of {METRICS}, got {self.metric!r}")
        if not 0.0 <= self.shrinkage <= 1.0:
            raise SpecError(f"shrinkage must be in [0, 1], got {self.shrinkage}")
        k = self.neighbours
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
            raise SpecError(f"neighbours must be an integer >= 1, got {k!r}")

    def fit(
        self,
        descriptors: ArrayLike,
        labels: Sequence[str],
        groups: Sequence[str] | None = None,
    ) -> PrototypeMatcher:
        """Store the prototypes and calibrate the thresholds.

        Parameters
        ----------
        descriptors : (P, G) float array
            Descriptors of the training windows.
        labels : sequence of P str
            Their classes.
        groups : sequence of P str, optional
            Their trials (files). Thresholds are calibrated on distances to
            prototypes of other groups of the same class; a class with a
            single group uses its other prototypes instead.

        Raises
        ------
        SpecError
            If a hyperparameter is out of range, the arrays do not fit
            together, or a class is named :data:`UNKNOWN`.
        """
        self._check_params()
        x = np.asarray(descriptors, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] < 1:
            raise SpecError(f"descriptors must be a (P, G) array with P >= 1, got shape {x.shape}")
        if len(labels) != x.shape[0]:
            raise SpecError(f"{x.shape[0]} descriptor rows but {len(labels)} labels")
        if not np.isfinite(x).all():
            raise SpecError("descriptors contain NaN or infinite values")
        grp = (
            [str(g) for g in groups] if groups is not None else [str(i) for i in range(len(labels))]
        )
        if len(grp) != x.shape[0]:
            raise SpecError(f"{x.shape[0]} descriptor rows but {len(grp)} groups")
        classes = tuple(dict.fromkeys(str(label) for label in labels))
        if UNKNOWN in classes:
            raise SpecError(f"{UNKNOWN!r} is reserved for rejected windows; rename that class")
        index = {c: i for i, c in enumerate(classes)}
        cls = np.array([index[str(label)] for label in labels], dtype=np.intp)
        order = np.argsort(cls, kind="stable")
        if self.normalization == "zscore":
            mean = x.mean(axis=0)
            scale = x.std(axis=0)
        else:
            mean = np.zeros(x.shape[1])
            scale = np.abs(x).max(axis=0)
        # A constant column carries no information: scale 1 keeps it at 0 distance.
        scale = np.where(scale > 1e-12, scale, 1.0)
        self.classes_ = classes
        self.mean_ = mean
        self.scale_ = scale
        self.prototypes_ = (x[order] - mean) / scale
        self.proto_class_ = cls[order]
        if self.metric == "within":
            self.transform_ = within_class_transform(
                self.prototypes_, self.proto_class_, len(classes), self.shrinkage
            )
        else:
            self.transform_ = np.eye(x.shape[1])
        self._segments()
        self.calibration_, self.thresholds_ = self._calibrate(np.array(grp)[order])
        return self

    def _segments(self) -> None:
        c = len(self.classes_)
        counts = np.bincount(self.proto_class_, minlength=c)
        if (counts == 0).any():
            raise SpecError("every class needs at least one prototype")
        self._starts = np.r_[0, np.cumsum(counts)[:-1]]
        self._stops = np.cumsum(counts)
        # The identity is skipped, so Euclidean matching stays what it was.
        g = self.prototypes_.shape[1]
        self._identity = bool(np.array_equal(self.transform_, np.eye(g)))
        self._mapped = self.prototypes_ if self._identity else self.prototypes_ @ self.transform_
        # Matching runs in float32: faster than float64 for the one
        # (n, G) x (G, P) product that dominates it (docs/decisions.md); the
        # squared distances keep ~7 digits, far more than separates classes.
        self._proto32 = np.ascontiguousarray(self._mapped.T, dtype=np.float32)
        self._sq32 = np.einsum("pg,pg->p", self._mapped, self._mapped).astype(np.float32)

    def _calibrate(self, groups: NDArray[np.str_]) -> tuple[FloatArray, FloatArray]:
        c = len(self.classes_)
        calib = np.zeros((c, 2))
        for j in range(c):
            idx = np.flatnonzero(self.proto_class_ == j)
            if len(idx) < 2:
                calib[j] = (0.0, 0.0)
                continue
            p = self._mapped[idx]
            g = groups[idx]
            one_group = len(set(g.tolist())) < 2
            near = np.empty(len(idx))
            # Blocks of rows: a class of P_c prototypes needs (block, P_c) distances
            # at a time, not (P_c, P_c) (augmented training has tens of thousands).
            for start in range(0, len(idx), _CALIBRATION_ROWS):
                stop = min(start + _CALIBRATION_ROWS, len(idx))
                d = np.sqrt(np.maximum(_sq_dist(p[start:stop], p), 0.0))
                if one_group:
                    d[np.arange(stop - start), np.arange(start, stop)] = np.inf
                else:
                    d[g[start:stop, None] == g[None, :]] = np.inf
                near[start:stop] = _mean_of_nearest(d, self.neighbours)
            near = near[np.isfinite(near)]
            calib[j] = (near.mean(), near.std())
        return calib, calib[:, 0] + self.rejection_k * calib[:, 1]

    def _check_fitted(self) -> None:
        if not self.classes_:
            raise NotFittedError("the PrototypeMatcher is not fitted; call fit() or from_arrays()")

    def class_distances(self, descriptors: ArrayLike) -> FloatArray:
        """(n, C) distance from each window to the nearest prototype of each class.

        Computed in float32: the squared distances carry an absolute error of
        about 1e-7 times ``|z|^2 + |p|^2`` (G = 63 z-scored columns: ~1e-5),
        so a distance near 0 reads as up to ~0.005; class distances that
        decide anything are 1 or more.

        Parameters
        ----------
        descriptors : (n, G) float array
            Unnormalised descriptors.
        """
        self._check_fitted()
        x = np.asarray(descriptors, dtype=np.float64)
        g = self.prototypes_.shape[1]
        if x.ndim != 2 or x.shape[1] != g:
            raise SpecError(f"descriptors must be (n, {g}), got shape {x.shape}")
        zn = (x - self.mean_) / self.scale_
        z = (zn if self._identity else zn @ self.transform_).astype(np.float32)
        d2 = z @ self._proto32
        d2 *= -2.0
        d2 += self._sq32
        zz = np.einsum("ng,ng->n", z, z, dtype=np.float64)[:, None]
        if self.neighbours == 1:
            per_class = np.minimum.reduceat(d2, self._starts, axis=1).astype(np.float64)
            per_class += zz
            out: FloatArray = np.sqrt(np.maximum(per_class, 0.0))
            return out
        out = np.empty((x.shape[0], len(self.classes_)))
        for j, (start, stop) in enumerate(zip(self._starts, self._stops, strict=True)):
            near = _k_smallest(d2[:, start:stop], self.neighbours).astype(np.float64)
            out[:, j] = np.sqrt(np.maximum(near + zz, 0.0)).mean(axis=1)
        return out

    def match(self, descriptors: ArrayLike, *, reject: bool = True) -> Match:
        """Decide n windows.

        Parameters
        ----------
        descriptors : (n, G) float array
        reject : bool
            Apply the per-class thresholds.
        """
        d = self.class_distances(descriptors)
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
        """The fitted state as plain arrays (the bundle's ``prototypes.npz``).

        The keys are the bundle format's: ``"center"`` holds :attr:`mean_`.
        """
        self._check_fitted()
        return {
            "classes": np.array(self.classes_, dtype=np.str_),
            "center": self.mean_,
            "scale": self.scale_,
            "prototypes": self.prototypes_,
            "transform": self.transform_,
            "proto_class": self.proto_class_.astype(np.int64),
            "thresholds": self.thresholds_,
            "calibration": self.calibration_,
        }

    @classmethod
    def from_arrays(
        cls,
        arrays: Mapping[str, NDArray[Any]],
        *,
        normalization: str,
        rejection_k: float,
        metric: str = "euclidean",
        shrinkage: float = 0.0,
        neighbours: int = 1,
    ) -> PrototypeMatcher:
        """Inverse of :meth:`to_arrays`.

        Arrays without ``"transform"`` (bundles from before the learned
        metric) match with the identity.

        Raises
        ------
        SpecError
            If a hyperparameter is out of range, or an array is missing or
            does not fit the others.
        """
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
        m = cls(
            normalization=normalization,
            rejection_k=rejection_k,
            metric=metric,
            shrinkage=shrinkage,
            neighbours=neighbours,
        )
        m._check_params()
        m.classes_ = tuple(str(c) for c in arrays["classes"].tolist())
        m.mean_ = np.asarray(arrays["center"], dtype=np.float64)
        m.scale_ = np.asarray(arrays["scale"], dtype=np.float64)
        m.prototypes_ = np.asarray(arrays["prototypes"], dtype=np.float64)
        m.proto_class_ = np.asarray(arrays["proto_class"], dtype=np.intp)
        m.thresholds_ = np.asarray(arrays["thresholds"], dtype=np.float64)
        m.calibration_ = np.asarray(arrays["calibration"], dtype=np.float64)
        g = m.prototypes_.shape[1] if m.prototypes_.ndim == 2 else -1
        c = len(m.classes_)
        m.transform_ = (
            np.asarray(arrays["transform"], dtype=np.float64)
            if "transform" in arrays
            else np.eye(max(g, 0))
        )
        if (
            g < 1
            or m.transform_.shape != (g, g)
            or not np.isfinite(m.transform_).all()
            or m.mean_.shape != (g,)
            or m.scale_.shape != (g,)
            or m.proto_class_.shape != (m.prototypes_.shape[0],)
            or m.thresholds_.shape != (c,)
            or (m.proto_class_.size and (np.diff(m.proto_class_) < 0).any())
            or (m.proto_class_.size and (m.proto_class_.min() < 0 or m.proto_class_.max() >= c))
        ):
            raise SpecError("prototype arrays are inconsistent (shapes or class order)")
        m._segments()
        return m


def within_class_transform(
    z: ArrayLike, classes: ArrayLike, n_classes: int, shrinkage: float = 0.0
) -> FloatArray:
    """The linear map of the ``"within"`` metric, learned from labelled descriptors.

    ``S`` is the pooled within-class covariance of ``z`` (each row minus
    its class mean, all rows together), shrunk as
    ``(1 - shrinkage) S + shrinkage tr(S) / G I``; the map is ``S^(-1/2)``
    (symmetric), scaled so that the mapped rows' mean squared distance from
    their mean is G, as for z-scored columns: distances keep the scale the
    label rules' margins are set in.

    Parameters
    ----------
    z : (P, G) float array
        Normalised descriptors.
    classes : (P,) int array
        Class index of each row, in ``range(n_classes)``.
    n_classes : int
        C.
    shrinkage : float
        In [0, 1].

    Returns
    -------
    (G, G) float array

    Notes
    -----
    A column constant over every row (a z-scored column of 0s) keeps unit
    variance, as Euclidean matching treats it; eigenvalues below 1e-9 of the
    largest are raised to that, so collinear columns cannot blow a direction
    up without bound.
    """
    x = np.asarray(z, dtype=np.float64)
    cls = np.asarray(classes, dtype=np.intp)
    p, g = x.shape
    counts = np.bincount(cls, minlength=n_classes).astype(np.float64)
    means = np.zeros((n_classes, g))
    np.add.at(means, cls, x)
    means /= np.maximum(counts, 1.0)[:, None]
    r = x - means[cls]
    s = r.T @ r / max(p, 1)
    constant = np.ptp(x, axis=0) == 0.0
    s[constant, :] = 0.0
    s[:, constant] = 0.0
    s[constant, constant] = 1.0
    s = (1.0 - shrinkage) * s + shrinkage * (np.trace(s) / g) * np.eye(g)
    ev, v = np.linalg.eigh(s)
    ev = np.maximum(ev, 1e-9 * max(float(ev.max()), 1e-300))
    t: FloatArray = (v / np.sqrt(ev)) @ v.T
    centred = (x - x.mean(axis=0)) @ t
    spread = float(np.einsum("pg,pg->", centred, centred)) / max(p, 1)
    if spread > 0.0:
        t *= np.sqrt(g / spread)
    return t


def _k_smallest(d: NDArray[Any], k: int) -> NDArray[Any]:
    """(n, min(k, m)) the k smallest entries of each row of ``d`` (n, m), in no order."""
    k = min(k, d.shape[1])
    return np.partition(d, k - 1, axis=1)[:, :k] if k < d.shape[1] else d


def _mean_of_nearest(d: FloatArray, k: int) -> FloatArray:
    """(n,) mean of each row's k smallest finite entries (inf: none is finite)."""
    part = _k_smallest(d, k)
    finite = np.isfinite(part)
    count = finite.sum(axis=1)
    total = np.where(finite, part, 0.0).sum(axis=1)
    out: FloatArray = np.where(count > 0, total / np.maximum(count, 1), np.inf)
    return out


def _sq_dist(a: FloatArray, b: FloatArray) -> FloatArray:
    out: FloatArray = (
        np.einsum("ig,ig->i", a, a)[:, None] - 2.0 * (a @ b.T) + np.einsum("jg,jg->j", b, b)
    )
    return out
