"""Window and file scores against hand-computed small cases."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from motiond.errors import SpecError
from motiond.trainer.scores import classification_report, file_accuracy, majority_vote

LABELS = ("a", "b", "c")
#                 a    a    a    a    b    b    b    c
Y_TRUE = ["a", "a", "a", "a", "b", "b", "b", "c"]
Y_PRED = ["a", "a", "b", "unknown", "b", "b", "a", "unknown"]


def test_hand_computed_case() -> None:
    rep = classification_report(Y_TRUE, Y_PRED, LABELS)
    assert rep.n == 8
    assert rep.accuracy == pytest.approx(4 / 8)  # the two rejections are errors
    assert rep.rejection_rate == pytest.approx(2 / 8)
    np.testing.assert_array_equal(
        rep.confusion,
        [
            [2, 1, 0, 1],
            [1, 2, 0, 0],
            [0, 0, 0, 1],
        ],
    )
    np.testing.assert_array_equal(rep.support, [4, 3, 1])
    # recall: a 2/4, b 2/3, c 0/1; precision: a 2/3, b 2/3, c never predicted -> 0
    np.testing.assert_allclose(rep.recall, [0.5, 2 / 3, 0.0])
    np.testing.assert_allclose(rep.precision, [2 / 3, 2 / 3, 0.0])
    f1_a = 2 * (2 / 3) * 0.5 / (2 / 3 + 0.5)  # 4/7
    np.testing.assert_allclose(rep.f1, [f1_a, 2 / 3, 0.0])
    assert rep.macro_f1 == pytest.approx((4 / 7 + 2 / 3 + 0.0) / 3)


def test_classes_without_support_are_not_averaged() -> None:
    # c has no test window and is never predicted: undefined, left out of macro-F1.
    rep = classification_report(["a", "b"], ["a", "a"], LABELS)
    assert math.isnan(rep.recall[2])
    assert math.isnan(rep.precision[2])
    assert math.isnan(rep.f1[2])
    # a: P 1/2, R 1 -> 2/3; b: R 0 -> 0
    assert rep.macro_f1 == pytest.approx((2 / 3 + 0.0) / 2)
    # a wrong prediction *into* a class without support gives that class precision 0
    rep = classification_report(["a"], ["c"], LABELS)
    assert rep.precision[2] == 0.0
    assert math.isnan(rep.recall[2])
    assert rep.macro_f1 == 0.0


def test_dict_and_text_forms() -> None:
    rep = classification_report(Y_TRUE, Y_PRED, LABELS)
    d = rep.to_dict()
    assert list(d) == [
        "labels",
        "unknown",
        "n",
        "accuracy",
        "macro_f1",
        "rejection_rate",
        "per_class",
        "confusion",
    ]
    assert d["confusion"]["columns"] == ["a", "b", "c", "unknown"]
    assert d["per_class"]["c"] == {"support": 1, "recall": 0.0, "precision": 0.0, "f1": 0.0}
    json.dumps(d)  # JSON-ready
    empty = classification_report(["a"], ["a"], LABELS).to_dict()
    assert empty["per_class"]["b"]["recall"] is None  # NaN -> None
    text = rep.format()
    assert "accuracy 0.50" in text
    lines = text.splitlines()
    rows = lines[-3:]
    assert rows[0].split() == ["a", "2", "1", "0", "1"]
    assert len({len(line) for line in rows}) == 1  # aligned


def test_majority_vote_and_file_accuracy() -> None:
    files = ["f1", "f1", "f1", "f2", "f2", "f3", "f3", "f4", "f4"]
    pred = ["a", "b", "b", "c", "a", "unknown", "unknown", "unknown", "c"]
    votes = majority_vote(files, pred)
    # f2 is a tie: the label voted first wins; f3 all rejected; rejections never vote.
    assert votes == {"f1": "b", "f2": "c", "f3": "unknown", "f4": "c"}
    assert list(votes) == ["f1", "f2", "f3", "f4"]
    true = ["b"] * 3 + ["a"] * 2 + ["c"] * 2 + ["c"] * 2
    acc, _ = file_accuracy(files, true, pred)
    assert acc == pytest.approx(2 / 4)  # f1 and f4 right


def test_bad_input_is_named() -> None:
    with pytest.raises(SpecError, match=r"y_true has labels \['z'\]"):
        classification_report(["z"], ["a"], LABELS)
    with pytest.raises(SpecError, match=r"y_pred has labels \['z'\]"):
        classification_report(["a"], ["z"], LABELS)
    with pytest.raises(SpecError, match="one pair per window"):
        classification_report(["a", "b"], ["a"], LABELS)
    with pytest.raises(SpecError, match="must not be one of the known labels"):
        classification_report(["a"], ["a"], LABELS, unknown="a")
    with pytest.raises(SpecError, match="labelled 'a' and 'b'"):
        file_accuracy(["f", "f"], ["a", "b"], ["a", "a"])
