"""Subject-grouped folds: no leakage, every trial tested once, the documented rule, determinism."""

from __future__ import annotations

import random
from collections import Counter

import pytest

from motiond.errors import ConfigError
from motiond.io.labels import IndexRow
from motiond.trainer.folds import subject_folds

NINE = ("walk", "run", "jump", "kick", "golf", "karate", "dance", "sit", "climb")


def _row(file: str, label: str, subject: str) -> IndexRow:
    return IndexRow(file=file, label=label, subject=subject, frames=None, fields={})


def _motion_rows(rows: list[IndexRow], classes: tuple[str, ...]) -> list[IndexRow]:
    return [r for r in rows if r.label in classes]


@pytest.mark.data
def test_no_leak_and_each_trial_tested_once(cmu_index: list[IndexRow]) -> None:
    folds = subject_folds(cmu_index, classes=NINE)
    subject_of = {r.file: r.subject for r in cmu_index}
    for fold in folds:
        assert fold.test_files
        assert not set(fold.test_files) & set(fold.train_files), fold.name
        if fold.kind == "subject":
            # Not one trial of the held-out person trains, of any class.
            held = {subject_of[f] for f in fold.test_files}
            assert len(held) == 1
            assert not held & {subject_of[f] for f in fold.train_files}, fold.name
    tested = Counter(f for fold in folds for f in fold.test_files)
    labelled = {r.file for r in _motion_rows(cmu_index, NINE)}
    assert set(tested) == labelled
    assert set(tested.values()) == {1}


@pytest.mark.data
def test_rule_on_the_cmu_sample(cmu_index: list[IndexRow]) -> None:
    folds = {f.name: f for f in subject_folds(cmu_index, classes=NINE)}
    # walk, run and jump have several subjects: their subjects are held out whole.
    subject_names = [n for n, f in folds.items() if f.kind == "subject"]
    assert subject_names == [f"subject-{s}" for s in ("02", "05", "09", "16", "35", "118", "127")]
    sixteen = folds["subject-16"]
    assert {f.split("/")[0] for f in sixteen.test_files} == {"16"}
    assert len(sixteen.test_files) == 13  # 5 walk + 4 run + 4 jump
    # Subject 05's only dance trials leave with it: dance cannot be trained in that fold.
    assert folds["subject-05"].test_files == ("05/05_01.amc",)
    assert folds["subject-05"].untrained == ("dance",)
    # Single-subject classes are tested one trial at a time, trained on everything else.
    climb = folds["trial-14/14_21.amc"]
    assert climb.kind == "trial"
    assert climb.test_files == ("14/14_21.amc",)
    assert "14/14_22.amc" in climb.train_files
    assert len(climb.train_files) == len(_motion_rows(cmu_index, NINE)) - 1
    # box was left out: it appears nowhere.
    assert not any(
        "14_02" in f or "17_10" in f for fold in folds.values() for f in fold.train_files
    )


@pytest.mark.data
def test_deterministic_and_order_free(cmu_index: list[IndexRow]) -> None:
    first = subject_folds(cmu_index, classes=NINE)
    shuffled = list(cmu_index)
    random.Random(3).shuffle(shuffled)
    assert subject_folds(shuffled, classes=list(reversed(NINE))) == first


def test_small_table_by_hand() -> None:
    rows = [
        _row("a/1", "walk", "a"),
        _row("a/2", "sit", "a"),
        _row("a/3", "sit", "a"),
        _row("b/1", "walk", "b"),
        _row("c/1", "golf", "c"),
        _row("c/2", "golf", "c"),
    ]
    folds = subject_folds(rows)
    got = [(f.name, f.kind, f.train_files, f.test_files, f.untrained) for f in folds]
    assert got == [
        ("subject-a", "subject", ("b/1", "c/1", "c/2"), ("a/1",), ("sit",)),
        ("subject-b", "subject", ("a/1", "a/2", "a/3", "c/1", "c/2"), ("b/1",), ()),
        ("trial-a/2", "trial", ("a/1", "a/3", "b/1", "c/1", "c/2"), ("a/2",), ()),
        ("trial-a/3", "trial", ("a/1", "a/2", "b/1", "c/1", "c/2"), ("a/3",), ()),
        ("trial-c/1", "trial", ("a/1", "a/2", "a/3", "b/1", "c/2"), ("c/1",), ()),
        ("trial-c/2", "trial", ("a/1", "a/2", "a/3", "b/1", "c/1"), ("c/2",), ()),
    ]
    # sit has one subject and one trial: it cannot be tested, so asking for it is an error.
    with pytest.raises(ConfigError, match="'sit' has one subject and one trial"):
        subject_folds([*rows[:2], rows[3]], classes=["walk", "sit"])
    # ... unless it is left out; skeleton rows never take part.
    assert (
        len(
            subject_folds(
                [*rows[:2], *rows[3:], _row("x/x.asf", "skeleton", "x")], classes=["walk", "golf"]
            )
        )
        == 4
    )


def test_errors_say_what_is_wrong() -> None:
    rows = [_row("a/1", "walk", "a"), _row("b/1", "walk", "b")]
    with pytest.raises(ConfigError, match=r"classes \['run'\] are not in the labels table"):
        subject_folds(rows, classes=["walk", "run"])
    with pytest.raises(ConfigError, match="no subject"):
        subject_folds([*rows, _row("c/1", "walk", "")])
    with pytest.raises(ConfigError, match="appears twice"):
        subject_folds([*rows, _row("a/1", "walk", "a")])
    with pytest.raises(ConfigError, match="no labelled motion rows"):
        subject_folds([_row("a/a.asf", "skeleton", "a")])
