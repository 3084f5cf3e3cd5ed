"""The training, evaluation and bundle docs list every setting, JSON key and manifest field."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import pytest

from motiond.models.recogniser import load_recogniser
from motiond.trainer.evaluate import evaluate
from motiond.trainer.labelled import LabelledFile
from motiond.trainer.train import TrainConfig

DOCS = Path(__file__).resolve().parents[2] / "docs"


def test_training_doc_lists_every_setting() -> None:
    text = (DOCS / "training.md").read_text()
    for f in fields(TrainConfig):
        assert f"| `{f.name}` |" in text, f"docs/training.md does not document {f.name}"


@pytest.mark.data
def test_bundle_doc_lists_every_manifest_field(tiny_bundle: Path) -> None:
    text = (DOCS / "bundle.md").read_text()
    manifest = load_recogniser(tiny_bundle).manifest
    for key in manifest:
        assert f"| `{key}`" in text or f"`{key}` |" in text or f", `{key}`" in text, key
    for key in manifest["training"]:
        assert f"`{key}`" in text, f"docs/bundle.md does not document training.{key}"


@pytest.mark.data
def test_evaluation_doc_lists_every_json_key(
    tiny_bundle: Path, tiny_held_out: list[tuple[Path, str]]
) -> None:
    text = (DOCS / "evaluation.md").read_text()
    path, label = tiny_held_out[0]
    doc = evaluate(load_recogniser(tiny_bundle), [LabelledFile(path, label, "x")]).to_dict()
    for key in doc:
        assert f"| `{key}` |" in text, f"docs/evaluation.md does not document {key}"
    for key in (*doc["cost"], *doc["rejection"], *doc["files"][0]):
        assert f"`{key}`" in text, f"docs/evaluation.md does not document {key}"
