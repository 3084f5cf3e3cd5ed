"""The held-out folds of the cross-fitted prototypes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motiond.errors import ConfigError, SpecError
from motiond.io.labels import Span
from motiond.trainer.crossfit import Alignment, crossfit_plan, procrustes
from motiond.trainer.labelled import LabelledFile


def _item(name: str, label: str, subject: str) -> LabelledFile:
    return LabelledFile(Path(f"{subject}/{name}.amc"), label, subject)


ITEMS = [
    _item("a1", "walk", "A"),
    _item("a2", "walk", "A"),
    _item("b1", "walk", "B"),
    _item("c1", "walk", "C"),
    _item("a3", "run", "A"),  # subject A also runs
    _item("g1", "golf", "G"),
    _item("g2", "golf", "G"),
    _item("g3", "golf", "G"),
    _item("k1", "kick", "K"),  # one trial: no fold
]
BY_SPACE = {c: [it for it in ITEMS if it.label == c] for c in ("walk", "run", "golf", "kick")}


def test_subjects_are_held_out_together_and_described_in_every_class() -> None:
    plan = crossfit_plan(BY_SPACE, ITEMS, 2)
    walk = [h for h in plan if h.space == "walk"]
    # Three subjects dealt to two folds in sorted order: {A, C} and {B}.
    assert [sorted(p.stem for p in h.held) for h in walk] == [["a1", "a2", "c1"], ["b1"]]
    # Subject A's run is described in the walk space by the fit without A.
    assert Path("A/a3.amc") in walk[0].describes
    assert Path("A/a3.amc") not in walk[1].describes


def test_a_single_subject_class_holds_out_trials_and_one_trial_has_no_fold() -> None:
    plan = crossfit_plan(BY_SPACE, ITEMS, 4)
    golf = [h for h in plan if h.space == "golf"]
    assert [h.held for h in golf] == [(Path(f"G/g{i}.amc"),) for i in (1, 2, 3)]
    assert all(h.describes == h.held for h in golf)
    assert not [h for h in plan if h.space in ("kick", "run")]  # one trial, one subject


def test_every_trial_is_described_at_most_once_per_space() -> None:
    plan = crossfit_plan(BY_SPACE, ITEMS, 3)
    seen: set[tuple[str, Path]] = set()
    for h in plan:
        for p in h.describes:
            assert (h.space, p) not in seen
            seen.add((h.space, p))
        assert set(h.held) <= set(h.describes)


@pytest.mark.parametrize("bad", [0, 1, 2.5, True])
def test_fold_counts_below_two_are_refused(bad: object) -> None:
    with pytest.raises(ConfigError, match=">= 2"):
        crossfit_plan(BY_SPACE, ITEMS, bad)  # type: ignore[arg-type]


def test_the_spans_of_one_file_are_one_trial() -> None:
    spans = [
        LabelledFile(Path("G/g1.amc"), "golf", "G", span=Span(0.0, 2.0, "s", "t:2")),
        LabelledFile(Path("G/g1.amc"), "golf", "G", span=Span(3.0, 5.0, "s", "t:3")),
    ]
    assert crossfit_plan({"golf": spans}, spans, 4) == []  # one file: no fold
    two = [*spans, LabelledFile(Path("G/g2.amc"), "golf", "G")]
    plan = crossfit_plan({"golf": two}, two, 4)
    assert [h.held for h in plan] == [(Path("G/g1.amc"),), (Path("G/g2.amc"),)]


@settings(max_examples=50, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    scale=st.floats(0.1, 10.0),
    reflect=st.booleans(),
)
def test_procrustes_recovers_a_similarity_map(seed: int, scale: float, reflect: bool) -> None:
    rng = np.random.default_rng(seed)
    source = rng.normal(size=(40, 3))
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if reflect != (np.linalg.det(rotation) < 0):
        rotation[:, 0] *= -1
    shift = rng.normal(size=3) * 5
    target = scale * source @ rotation.T + shift
    align = procrustes(source, target)
    np.testing.assert_allclose(align.apply(source), target, atol=1e-8 * max(scale, 1.0) * 10)
    np.testing.assert_allclose(align.rotation @ align.rotation.T, np.eye(3), atol=1e-10)
    assert align.scale == pytest.approx(scale, rel=1e-9)
    assert align.rms < 1e-9
    # Noise the map cannot explain shows in the residual.
    noisy = procrustes(source, target + rng.normal(size=target.shape) * scale)
    assert noisy.rms > 0.05


def test_procrustes_refuses_what_it_cannot_align() -> None:
    with pytest.raises(SpecError, match="N > Q"):
        procrustes(np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(SpecError, match="one shape"):
        procrustes(np.zeros((10, 3)), np.zeros((9, 3)))
    with pytest.raises(SpecError, match="do not spread"):
        procrustes(np.ones((10, 3)), np.zeros((10, 3)))
    assert np.array_equal(Alignment.identity(3).apply(np.eye(3)), np.eye(3))
