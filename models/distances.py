"""Distances between motion descriptors, as in the paper's Table III.

The paper normalises each invariant (column) by its maximum absolute value
over the motions compared, then takes Euclidean distances between the rows:
applied to its Table II this reproduces its Table III within 0.006 (the
largest gap, at Walk2-Golf3, is 0.7245 against a printed 0.73).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from motiond.errors import SpecError
from motiond.types import FloatArray, IntArray

__all__ = ["column_max_abs", "distance_matrix", "max_normalize", "nearest_other"]

# Rows of the first operand per block in distance_matrix: bounds the (rows, M, F)
# difference temporary to a few MB.
_BLOCK_ELEMENTS = 1 << 19


def _as_table(values: ArrayLike, name: str) -> FloatArray:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SpecError(f"{name} must be a numeric (N, F) array: {exc}") from None
    if arr.ndim != 2:
        raise SpecError(
            f"{name} must be a 2-D (N, F) array, one row per motion, got shape {arr.shape}"
        )
    if not np.isfinite(arr).all():
        raise SpecError(f"{name} contains NaN or infinite values; drop those rows first")
    return arr


def column_max_abs(features: ArrayLike) -> FloatArray:
    """Maximum absolute value of each column.

    Parameters
    ----------
    features : (N, F) float array

    Returns
    -------
    (F,) float array
        The scale :func:`max_normalize` divides by (0 for an all-zero or empty
        column); keep it to normalise new rows the same way.
    """
    arr = _as_table(features, "features")
    if arr.shape[0] == 0:
        return np.zeros(arr.shape[1])
    return np.asarray(np.abs(arr).max(axis=0), dtype=np.float64)


def max_normalize(features: ArrayLike, scale: ArrayLike | None = None) -> FloatArray:
    """Divide each column by its maximum absolute value (the paper's Table III rule).

    Parameters
    ----------
    features : (N, F) float array
        One row per motion, e.g. (m0, m1, m2, m3).
    scale : (F,) float array, optional
        Column scales to divide by, default :func:`column_max_abs` of
        ``features``. Pass the scale of a reference set to put new rows on
        the same footing.

    Returns
    -------
    (N, F) float array
        Columns whose scale is 0 stay 0.
    """
    arr = _as_table(features, "features")
    sc = column_max_abs(arr) if scale is None else np.asarray(scale, dtype=np.float64)
    if sc.shape != (arr.shape[1],) or not np.isfinite(sc).all() or (sc < 0).any():
        raise SpecError(
            f"scale must be {arr.shape[1]} finite non-negative numbers (one per column), "
            f"got shape {sc.shape}; compute it with column_max_abs"
        )
    ok = sc > 0.0
    return np.where(ok, arr / np.where(ok, sc, 1.0), 0.0)


def distance_matrix(features: ArrayLike, other: ArrayLike | None = None) -> FloatArray:
    """Euclidean distances between rows.

    Parameters
    ----------
    features : (N, F) float array
    other : (M, F) float array, optional
        Second set of rows; default ``features`` itself.

    Returns
    -------
    (N, M) float array
        ``d[i, j] = |features[i] - other[j]|``; computed from differences, not
        from ``|a|^2 + |b|^2 - 2 a.b``, so close rows keep full relative
        precision, the diagonal of a self-distance matrix is exactly 0 and the
        matrix is exactly symmetric.
    """
    a = _as_table(features, "features")
    b = a if other is None else _as_table(other, "other")
    if a.shape[1] != b.shape[1]:
        raise SpecError(
            f"features and other must have the same number of columns, got {a.shape[1]} "
            f"and {b.shape[1]}"
        )
    n, m, f = a.shape[0], b.shape[0], a.shape[1]
    out = np.empty((n, m))
    step = max(1, _BLOCK_ELEMENTS // max(1, m * f))
    for i in range(0, n, step):
        diff = a[i : i + step, None, :] - b[None, :, :]
        out[i : i + step] = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    return out


def nearest_other(dist: ArrayLike) -> IntArray:
    """Index of each row's nearest other row.

    Parameters
    ----------
    dist : (N, N) float array
        A self-distance matrix, N >= 2.

    Returns
    -------
    (N,) int array
        ``argmin_{j != i} dist[i, j]``; ties go to the lowest index.
    """
    d = np.asarray(dist, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] != d.shape[1] or d.shape[0] < 2:
        raise SpecError(
            f"dist must be a square (N, N) distance matrix with N >= 2 (each row needs "
            f"another row), got shape {d.shape}"
        )
    if np.isnan(d).any():
        raise SpecError("dist contains NaN; compute it with distance_matrix from finite rows")
    masked = d.copy()
    np.fill_diagonal(masked, np.inf)
    return np.asarray(np.argmin(masked, axis=1), dtype=np.intp)
