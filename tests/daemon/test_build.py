"""The serving pipeline built from settings and a bundle, and the bundle's smoke test."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from motiond.daemon.build import smoke_test
from motiond.daemon.pipeline import BatchStats, Pipeline, PipelineSettings
from motiond.errors import BundleError
from motiond.models.recogniser import Recogniser, load_recogniser

pytestmark = pytest.mark.data


def test_the_smoke_test_refuses_a_bundle_that_cannot_classify(
    tiny_bundle: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    model = load_recogniser(tiny_bundle)
    settings = PipelineSettings(shard_count=2, shard_index=1)
    smoke_test(model, settings)  # a good bundle passes, on any shard

    def nan(self: Recogniser, features: Any) -> np.ndarray:
        return np.full((len(features), len(self.spaces), self.n_latent), np.nan)

    def nan_with_fit(self: Recogniser, features: Any) -> tuple[np.ndarray, np.ndarray]:
        return nan(self, features), np.zeros((len(features), len(self.spaces)))

    # Bundles with the fit block project through project_with_fit.
    monkeypatch.setattr(Recogniser, "project", nan)
    monkeypatch.setattr(Recogniser, "project_with_fit", nan_with_fit)
    with pytest.raises(BundleError, match="smoke test failed: SpecError: latents contain NaN"):
        smoke_test(model, settings)
    monkeypatch.undo()

    def nothing(self: Pipeline, blocks: Any, now: Any = None) -> Any:
        return [], [], BatchStats()

    monkeypatch.setattr(Pipeline, "process", nothing)
    with pytest.raises(BundleError, match="no prediction"):
        smoke_test(model, settings)
