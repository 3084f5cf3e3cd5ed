"""Subject-grouped cross-validation folds over a labels table.

Recognition is meant to work on people it has never seen, so a score must come
from trials whose *subject* was absent from training: windows of one trial, or
of another trial of the same person, share body proportions and style and make
nearest-neighbour scores look far better than they are. :func:`subject_folds`
builds the folds every motiond evaluation uses (``bench/`` and tests).

The rule
--------
Let a *multi-subject class* be a class performed by at least two subjects in
the table, and a *single-subject class* one performed by a single subject.

1. **Leave one subject out.** For every subject that has at least one trial of
   a multi-subject class, in subject order (numeric where the ids are numbers),
   there is one fold ``subject-<id>``. Its test set is every trial of that
   subject in a multi-subject class; its training set is every trial of every
   *other* subject (all classes). No trial of the held-out subject is ever in
   training, not even one of another class, so nothing about that person leaks.
   A single-subject class whose only subject is held out therefore has no
   training trials in that fold (e.g. with the CMU sample, ``dance`` in fold
   ``subject-05``): the fold simply cannot predict it, which only makes the
   fold a little easier, never leaky. :attr:`Fold.untrained` lists such classes.
2. **Leave one trial out for single-subject classes.** A class with one subject
   cannot be tested on an unseen subject at all. Its trials are tested one at a
   time, in file order, in folds ``trial-<file>``: the test set is that one
   trial, the training set every other trial of the table. This is grouped by
   trial (windows of the tested trial never train), but the subject *is* seen in
   training through its other trials, so these folds are optimistic compared
   with rule 1; reports should show the two kinds apart (:attr:`Fold.kind`).
3. A single-subject class with a single trial cannot be tested without
   training on its test file: it is an error (drop it with ``classes=``).

Consequences: every labelled trial of the selected classes is a test trial in
exactly one fold; no fold has a test file in its training set; the folds depend
only on the set of (file, label, subject) rows, not on their order.

This differs from a per-(class, subject) rule (holding out one subject's trials
of one class while training on that subject's other classes): leave-one-
subject-out is the standard protocol, never trains on the tested person, and
gives fewer, larger folds.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal

from motiond.errors import ConfigError
from motiond.io.labels import SKELETON_LABEL, IndexRow

__all__ = ["Fold", "FoldKind", "subject_folds"]

#: Label of rows that name skeleton (ASF) files, never motions.

FoldKind = Literal["subject", "trial"]


@dataclass(frozen=True)
class Fold:
    """One train/test split of labelled trials.

    Attributes
    ----------
    name : str
        ``subject-<id>`` (rule 1) or ``trial-<file>`` (rule 2).
    train_files : tuple of str
        Index ``file`` entries to fit on, sorted.
    test_files : tuple of str
        Index ``file`` entries to evaluate on, sorted; disjoint from ``train_files``.
    kind : {"subject", "trial"}
        Which rule made the fold.
    untrained : tuple of str
        Selected classes with no training file in this fold, sorted.
    """

    name: str
    train_files: tuple[str, ...]
    test_files: tuple[str, ...]
    kind: FoldKind = "subject"
    untrained: tuple[str, ...] = field(default=())


def _subject_key(subject: str) -> tuple[int, int, str]:
    # Numeric ids sort as numbers ("02" < "16" < "118"); others after them, as text.
    return (0, int(subject), subject) if subject.isdigit() else (1, 0, subject)


def subject_folds(rows: Iterable[IndexRow], *, classes: Sequence[str] | None = None) -> list[Fold]:
    """Build the subject-grouped folds of the module's rule.

    Parameters
    ----------
    rows : iterable of IndexRow
        A labels table (:func:`motiond.io.labels.read_index`); ``skeleton`` rows are
        ignored. Every motion row needs a subject.
    classes : sequence of str, optional
        Classes to use (default: every label in the table). Rows of other
        classes take part in no fold, neither as training nor as test files.

    Returns
    -------
    list of Fold
        Subject folds first (by subject), then trial folds (by file).

    Raises
    ------
    ConfigError
        If a row has no subject, a file appears twice, a requested class is not
        in the table, no row is selected, or a single-subject class has only one
        trial.
    """
    motion_rows = [r for r in rows if r.label != SKELETON_LABEL]
    present = {r.label for r in motion_rows}
    if classes is not None:
        wanted = list(dict.fromkeys(classes))
        missing = sorted(set(wanted) - present)
        if missing:
            raise ConfigError(
                f"classes {missing} are not in the labels table (it has {sorted(present)}); "
                "fix the class list or the table"
            )
        selected = [r for r in motion_rows if r.label in set(wanted)]
    else:
        selected = motion_rows
    if not selected:
        raise ConfigError("no labelled motion rows to build folds from; expected at least one")

    label_of: dict[str, str] = {}
    subject_of: dict[str, str] = {}
    for r in selected:
        if not r.subject:
            raise ConfigError(
                f"{r.file}: row has no subject; subject-grouped folds need a 'subject' column"
            )
        if r.file in label_of:
            raise ConfigError(f"{r.file} appears twice in the labels table; expected one row")
        label_of[r.file] = r.label
        subject_of[r.file] = r.subject

    subjects_of_class: dict[str, set[str]] = {}
    for f, label in label_of.items():
        subjects_of_class.setdefault(label, set()).add(subject_of[f])
    multi = {c for c, subs in subjects_of_class.items() if len(subs) >= 2}
    all_files = sorted(label_of)
    all_classes = set(subjects_of_class)

    def make(name: str, kind: FoldKind, test: list[str]) -> Fold:
        test_set = set(test)
        held = {subject_of[f] for f in test} if kind == "subject" else set()
        train = [f for f in all_files if f not in test_set and subject_of[f] not in held]
        trained = {label_of[f] for f in train}
        return Fold(
            name, tuple(train), tuple(sorted(test)), kind, tuple(sorted(all_classes - trained))
        )

    folds: list[Fold] = []
    tested_subjects = sorted(
        {subject_of[f] for f in all_files if label_of[f] in multi}, key=_subject_key
    )
    for s in tested_subjects:
        test = [f for f in all_files if subject_of[f] == s and label_of[f] in multi]
        folds.append(make(f"subject-{s}", "subject", test))

    for c in sorted(all_classes - multi):
        trials = [f for f in all_files if label_of[f] == c]
        if len(trials) < 2:
            raise ConfigError(
                f"class {c!r} has one subject and one trial ({trials[0]}): it cannot be tested "
                "without training on its test file; add trials or leave the class out via classes="
            )
    for f in all_files:
        if label_of[f] not in multi:
            folds.append(make(f"trial-{f}", "trial", [f]))
    return folds
