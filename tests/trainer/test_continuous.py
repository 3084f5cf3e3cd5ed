"""``motiond evaluate --continuous``: the published label of whole streams, against spans."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from motiond.cli import main
from motiond.models.recogniser import load_recogniser
from motiond.trainer.continuous import CONTINUOUS_FORMAT, evaluate_continuous, timeline
from motiond.trainer.evaluate import evaluate
from motiond.trainer.labelled import LabelledFile, find_labelled
from motiond.trainer.segmental import NOTHING

pytestmark = pytest.mark.data


def _table(tmp_path: Path, root: Path, rows: list[tuple[Path, str, str, str]]) -> Path:
    table = tmp_path / "spans.tsv"
    table.write_text(
        "file\tlabel\tstart\tend\n"
        + "".join(f"{p.relative_to(root)}\t{label}\t{a}\t{b}\n" for p, label, a, b in rows)
    )
    return table


def test_the_timeline_holds_each_prediction_until_the_next() -> None:
    from motiond.daemon.events import Prediction

    def pred(frames: int, label: str) -> Prediction:
        return Prediction("s", 0, 0.0, 0.0, label, label, 1.0, 0.5, (), (0.0,) * 4, frames)

    tl = timeline("f", [(0.0, 0.2, "a"), (0.3, 1.0, "b")], [pred(3, "a"), pred(6, "b")], 8, 10.0)
    assert tl.truth == ["a", "a", None, "b", "b", "b", "b", "b"]
    assert tl.published == [NOTHING, NOTHING, "a", "a", "a", "b", "b", "b"]
    assert math.isnan(tl.confidence[0])
    assert tl.confidence[2:] == [0.5] * 6
    # The unknown a stream opens with is nothing published; an unknown after a class is.
    preds = [pred(1, "unknown"), pred(3, "a"), pred(5, "unknown"), pred(6, "b")]
    tl = timeline("f", [(0.0, 0.8, "a")], preds, 8, 10.0)
    assert tl.published == [NOTHING, NOTHING, "a", "a", "unknown", "b", "b", "b"]
    assert tl.raw[:2] == ["unknown", "unknown"]  # the windows themselves, as they came


def test_whole_files_publish_what_the_clip_evaluation_publishes(
    tiny_bundle: Path, tiny_held_out: list[tuple[Path, str]]
) -> None:
    model = load_recogniser(tiny_bundle)
    items = [LabelledFile(p, label, "held-out") for p, label in tiny_held_out]
    clips = evaluate(model, items)
    cont = evaluate_continuous(model, items)
    w = model.spec.window
    for it, tl in zip(items, cont.timelines, strict=True):
        preds = clips.predictions[str(it.path)]
        assert tl.truth == [it.label] * len(tl.truth)
        # Nothing is published before the first window ends; then each window's label.
        assert tl.published[: w - 1] == [NOTHING] * (w - 1)
        assert [tl.published[p.frames - 1] for p in preds] == [p.label for p in preds]
        assert [tl.raw[p.frames - 1] for p in preds] == [p.raw_label for p in preds]
        # One step per feature frame of the whole file; the last window ends in its last hop.
        assert len(tl.truth) == model.preprocessor.features(it.load()).shape[0]
        assert 0 <= len(tl.truth) - preds[-1].frames < model.spec.hop
    total = cont.total
    assert total.changes == 0
    assert total.annotated == sum(len(tl.truth) for tl in cont.timelines)
    assert cont.summary()["frame_accuracy"] == pytest.approx(total.correct / total.annotated)


def test_spans_are_scored_and_unannotated_time_is_not(
    tiny_bundle: Path, tiny_held_out: list[tuple[Path, str]], tmp_path: Path, cmu_dir: Path
) -> None:
    model = load_recogniser(tiny_bundle)
    (walk, _), (golf, _) = tiny_held_out[:2]
    table = _table(
        tmp_path,
        cmu_dir,
        [(walk, "walk", "0", "1.5"), (walk, "climb", "2", "3"), (golf, "golf", "", "")],
    )
    items = find_labelled(cmu_dir, table)
    cont = evaluate_continuous(model, items)
    assert [tl.file for tl in cont.timelines] == [str(walk), str(golf)]
    tl = cont.timelines[0]
    rate = model.rate
    assert tl.truth[: int(1.5 * rate)] == ["walk"] * int(1.5 * rate)
    assert set(tl.truth[int(1.5 * rate) : int(2 * rate)]) == {None}
    # climb is no class of the bundle: rejecting it is the right answer.
    assert set(tl.truth[int(2 * rate) : int(3 * rate)]) == {"unknown"}
    assert set(tl.truth[int(3 * rate) :]) == {None}
    assert cont.scores[0].annotated == int(1.5 * rate) + int(1.0 * rate)
    assert cont.scores[0].changes == 1


def test_continuous_cli_prints_the_versioned_json_and_a_plot(
    tiny_bundle: Path,
    tiny_held_out: list[tuple[Path, str]],
    tmp_path: Path,
    cmu_dir: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    (walk, _), (golf, _), (sit, _) = tiny_held_out
    table = _table(
        tmp_path, cmu_dir, [(walk, "walk", "", ""), (golf, "golf", "", ""), (sit, "sit", "", "")]
    )
    args = ["evaluate", "--model", str(tiny_bundle), "--data", str(cmu_dir), "--labels", str(table)]
    assert main([*args, "--continuous", "--json", "--plot", str(tmp_path / "plots")]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert (doc["format"], doc["version"]) == (CONTINUOUS_FORMAT, 1)
    assert doc["streams_scored"] == 3
    assert set(doc["segmental_f1"]) == {"0.10", "0.25", "0.50"}
    assert set(doc["latency"]) == {"median_s", "p90_s", "changes", "caught", "misses"}
    assert 0.0 <= doc["frame_accuracy"] <= 1.0
    assert doc["rule"]["rule"]
    assert [s["truth"][0][0] for s in doc["streams"]] == ["walk", "golf", "sit"]
    assert (tmp_path / "plots" / "timelines.png").stat().st_size > 1000
    assert main([*args, "--continuous"]) == 0
    text = capsys.readouterr().out
    assert "segmental F1@0.10/0.25/0.50" in text
    assert "latency median" in text


def test_every_row_of_the_cmu_table_can_be_found_with_spans(cmu_dir: Path) -> None:
    # The CMU tables have no spans: every item is its whole file.
    assert all(it.span is None for it in find_labelled(cmu_dir, cmu_dir / "INDEX.tsv"))
