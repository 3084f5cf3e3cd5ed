"""Descriptor distances: the paper's Table II -> Table III rule, and the helpers."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from motiond.errors import SpecError
from motiond.models import distances as dist_mod
from motiond.models.distances import (
    column_max_abs,
    distance_matrix,
    max_normalize,
    nearest_other,
)

TABLES = Path(__file__).parents[1] / "data" / "paper_tables.json"


@pytest.fixture(scope="module")
def paper() -> dict[str, Any]:
    data: dict[str, Any] = json.loads(TABLES.read_text())
    return data


def test_paper_tables_are_consistent(paper: dict[str, Any]) -> None:
    table2, table3 = np.array(paper["table2"]), np.array(paper["table3"])
    n = len(paper["motions"])
    assert table2.shape == (n, 4)
    assert table3.shape == (n, n)
    assert len(paper["classes"]) == n
    np.testing.assert_array_equal(table3, table3.T)
    np.testing.assert_array_equal(np.diag(table3), np.zeros(n))


def test_table_ii_reproduces_table_iii(paper: dict[str, Any]) -> None:
    got = distance_matrix(max_normalize(paper["table2"]))
    table3 = np.array(paper["table3"])
    # Table III is printed to 2 decimals; every entry matches to within 0.01
    # (the largest gap is 0.0055: Walk2-Golf3, 0.7245 printed as 0.73).
    assert np.abs(got - table3).max() <= 0.01


def test_nearest_other_is_same_class(paper: dict[str, Any]) -> None:
    classes = np.array(paper["classes"])
    for table in (distance_matrix(max_normalize(paper["table2"])), np.array(paper["table3"])):
        nearest = nearest_other(table)
        assert (classes[nearest] == classes).all()


def test_max_normalize() -> None:
    feats = np.array([[2.0, 0.0, -4.0], [1.0, 0.0, 2.0], [-1.0, 0.0, 1.0]])
    out = max_normalize(feats)
    np.testing.assert_allclose(out, [[1.0, 0.0, -1.0], [0.5, 0.0, 0.5], [-0.5, 0.0, 0.25]])
    np.testing.assert_array_equal(column_max_abs(feats), [2.0, 0.0, 4.0])
    # A reference set's scale applies to new rows.
    np.testing.assert_allclose(
        max_normalize([[4.0, 1.0, 4.0]], scale=column_max_abs(feats)), [[2.0, 0.0, 1.0]]
    )
    assert max_normalize(np.zeros((0, 3))).shape == (0, 3)
    with pytest.raises(SpecError, match="scale"):
        max_normalize(feats, scale=[1.0, 2.0])
    with pytest.raises(SpecError, match="scale"):
        max_normalize(feats, scale=[1.0, -2.0, 1.0])
    with pytest.raises(SpecError, match="2-D"):
        max_normalize(np.zeros(4))
    with pytest.raises(SpecError, match="NaN"):
        max_normalize([[1.0, np.nan]])


def test_distance_matrix(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(13, 4)), rng.normal(size=(5, 4))
    naive = np.sqrt(((a[:, None, :] - a[None, :, :]) ** 2).sum(axis=-1))
    d = distance_matrix(a)
    np.testing.assert_allclose(d, naive, rtol=1e-14)
    np.testing.assert_array_equal(d, d.T)
    np.testing.assert_array_equal(np.diag(d), np.zeros(13))
    cross = distance_matrix(a, b)
    assert cross.shape == (13, 5)
    np.testing.assert_allclose(cross[3, 2], np.linalg.norm(a[3] - b[2]), rtol=1e-14)
    # Row blocks give the same result.
    monkeypatch.setattr(dist_mod, "_BLOCK_ELEMENTS", 8)
    np.testing.assert_array_equal(distance_matrix(a), d)
    with pytest.raises(SpecError, match="same number of columns"):
        distance_matrix(a, b[:, :3])


def test_close_rows_keep_precision() -> None:
    # |a|^2 + |b|^2 - 2 a.b would return 0 (or NaN) here.
    a = np.array([[1e8, 1.0], [1e8, 1.0 + 1e-6]])
    assert distance_matrix(a)[0, 1] == pytest.approx(1e-6, rel=1e-6)


def test_nearest_other() -> None:
    d = np.array([[0.0, 2.0, 2.0], [2.0, 0.0, 1.0], [2.0, 1.0, 0.0]])
    np.testing.assert_array_equal(nearest_other(d), [1, 2, 1])  # tie -> lowest index
    assert nearest_other(d).dtype == np.intp
    for bad in (np.zeros((1, 1)), np.zeros((2, 3)), np.zeros(3)):
        with pytest.raises(SpecError, match="square"):
            nearest_other(bad)
