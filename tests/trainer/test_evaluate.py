"""``motiond evaluate`` and the train / inspect / evaluate commands end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from motiond.cli import main
from motiond.errors import SpecError
from motiond.io.loader import load_motion
from motiond.models.recogniser import load_recogniser
from motiond.trainer.evaluate import EVALUATION_FORMAT, evaluate
from motiond.trainer.labelled import LabelledFile, find_labelled

pytestmark = pytest.mark.data


def test_held_out_trials_are_recognised(
    tiny_bundle: Path, tiny_held_out: list[tuple[Path, str]]
) -> None:
    model = load_recogniser(tiny_bundle)
    items = [LabelledFile(p, label, "held-out") for p, label in tiny_held_out]
    ev = evaluate(model, items)
    assert ev.report.n == ev.windows > 50
    # Three easy classes of the same subjects, one unseen trial each.
    assert ev.report.accuracy >= 0.8
    assert ev.file_accuracy == 1.0
    doc = ev.to_dict()
    assert doc["format"] == EVALUATION_FORMAT
    assert doc["version"] == 1
    assert doc["model"] == model.info()
    assert set(doc["per_class"]) == set(model.classes)
    assert doc["confusion"]["columns"][-1] == "unknown"
    assert sum(map(sum, doc["confusion"]["counts"])) == doc["windows"]
    assert [f["predicted"] for f in doc["files"]] == [label for _, label in tiny_held_out]
    assert doc["cost"]["ms_per_window"] > 0
    json.dumps(doc)  # JSON-ready


def test_unseen_classes_are_scored_as_rejection(tiny_bundle: Path, cmu_dir: Path) -> None:
    model = load_recogniser(tiny_bundle)
    items = find_labelled(cmu_dir, cmu_dir / "INDEX.tsv", classes=["climb"])[:2]
    ev = evaluate(model, items)
    assert ev.report.n == 0  # no window of a known class
    assert set(ev.unseen) == {"climb"}
    u = ev.unseen["climb"]
    windows = sum(len(v) for v in ev.predictions.values())
    assert u["windows"] == windows > 0
    unknown = sum(p.label == "unknown" for v in ev.predictions.values() for p in v)
    assert u["unknown_rate"] == pytest.approx(unknown / windows)


def test_files_the_bundle_cannot_score_are_refused_by_name(
    tiny_bundle: Path, tiny_held_out: list[tuple[Path, str]]
) -> None:
    model = load_recogniser(tiny_bundle)
    path, label = tiny_held_out[0]
    motion = load_motion(path)
    item = [LabelledFile(path, label, "held-out")]
    keep = [c for c in motion.channels if c != model.preprocessor.input_channels_[-1]]
    for changed, why in (
        (motion.select(keep), "missing channels"),
        (motion.replace(up_axis="z"), "up axis"),
        (motion.replace(length_unit_m=1.0), "units of 1 m"),
    ):
        with pytest.raises(SpecError, match=rf"^{path}: .*{why}"):
            evaluate(model, item, motions={path: changed})


def test_train_inspect_evaluate_commands(
    cmu_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "one-class"
    index = str(cmu_dir / "INDEX.tsv")
    args = ["train", "--data", str(cmu_dir), "--labels", index, "--classes", "golf,sit"]
    args += ["--exclude-class", "sit", "--out", str(out), "--rounds", "3", "--max-frames", "80"]
    # Excluding the only other class leaves one: still a valid (if trivial) bundle.
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "golf" in text
    assert "sit " not in text
    assert main(["inspect", str(out), "--json"]) == 0
    manifest = json.loads(capsys.readouterr().out)
    assert manifest["classes"] == ["golf"]
    ev_args = ["evaluate", "--model", str(out), "--data", str(cmu_dir), "--labels", index]
    rc = main([*ev_args, "--classes", "golf,sit", "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["rejection"]["unseen"]["sit"]["windows"] > 0
    assert doc["per_class"]["golf"]["support"] > 0
    # A second train into the same folder needs --overwrite.
    assert main(args) == 2
    assert "exists" in capsys.readouterr().err


def test_a_file_is_streamed_at_its_tables_rate(
    tiny_bundle: Path, tiny_held_out: list[tuple[Path, str]]
) -> None:
    # The same frames declared at half the rate last twice as long: twice the windows.
    model = load_recogniser(tiny_bundle)
    path, label = tiny_held_out[0]
    own = evaluate(model, [LabelledFile(path, label, "s")])
    half = evaluate(model, [LabelledFile(path, label, "s", frame_rate=60.0)])
    assert own.frames == half.frames
    assert 1.9 * own.windows <= half.windows <= 2.1 * own.windows + 1
