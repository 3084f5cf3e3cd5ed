"""From settings and a bundle to a serving :class:`~motiond.daemon.pipeline.Pipeline`.

``motiond serve`` builds its pipeline here at start and again at every reload
(:mod:`motiond.daemon.server`): load the bundle, turn the daemon's settings in
seconds into frames at the model's rate (:func:`pipeline_settings`), and
classify a scratch stream of zeros (:func:`smoke_test`) so that a bundle that
loads but cannot classify is refused before it serves anyone.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from motiond.daemon.config import DaemonConfig
from motiond.daemon.pipeline import Pipeline, PipelineSettings
from motiond.daemon.protocol import FrameBlock
from motiond.errors import BundleError, MotiondError
from motiond.models.recogniser import Recogniser, load_recogniser

__all__ = ["build_pipeline", "pipeline_settings", "smoke_test"]


def pipeline_settings(config: DaemonConfig, model: Recogniser) -> PipelineSettings:
    """The :class:`PipelineSettings` of ``config`` (seconds -> frames at ``model.rate``)."""
    window = hop = None
    if config.window_seconds is not None:
        window = max(1, round(config.window_seconds * model.rate))
    if config.hop_seconds is not None:
        hop = max(1, round(config.hop_seconds * model.rate))
    return PipelineSettings(
        window=window,
        hop=hop,
        smoothing=config.smoothing_windows,
        rule=config.label_rule,
        hysteresis_margin=config.hysteresis_margin,
        hysteresis_windows=config.hysteresis_windows,
        switch_cost=config.switch_cost,
        onset_margin=config.onset_margin,
        publish_mode=config.publish_mode,
        top_k=config.top_k,
        rejection=config.rejection,
        max_streams=config.max_streams,
        stream_ttl=config.stream_ttl_seconds,
        batch_max_frames=config.batch_max_frames,
        shard_index=config.shard_index,
        shard_count=config.shard_count,
    )


def smoke_test(model: Recogniser, settings: PipelineSettings) -> None:
    """Classify a window and a hop of zero frames on a scratch pipeline.

    Raises
    ------
    BundleError
        If no prediction comes out, or one is not finite (the bundle loads
        but cannot classify).
    """
    # The scratch stream is not a client's: whichever shard this daemon is, it is taken;
    # and every window is published (in "change" mode a stream of unknown sends nothing).
    scratch = Pipeline(model, replace(settings, shard_index=0, shard_count=1, publish_mode="every"))
    n = math.ceil((scratch.window + scratch.hop) * model.input_rate / model.rate) + 16
    zeros = np.zeros((n, len(model.channels)), dtype=np.float32)
    try:
        preds, errors, _ = scratch.process([FrameBlock("smoke-test", 0, 0.0, zeros)])
    # A graph that gives NaN latents (a SpecError), or one onnxruntime loads but cannot
    # run (its own exception types), or arrays of shapes that do not fit: the bundle's.
    except Exception as err:
        raise BundleError(f"the smoke test failed: {type(err).__name__}: {err}") from err
    if errors:
        raise BundleError(f"the smoke test was rejected: {errors[0].reason}: {errors[0].detail}")
    if not preds:
        raise BundleError(f"{n} frames of zeros gave no prediction: the bundle cannot classify")
    bad = [p for p in preds if not (math.isfinite(p.distance) and math.isfinite(p.margin))]
    if bad:
        raise BundleError(f"the smoke test gave a non-finite distance ({bad[0].distance})")


def build_pipeline(
    config: DaemonConfig, *, clock: Callable[[], float] = time.monotonic
) -> Pipeline:
    """Load ``config.model``, smoke-test it and build the serving pipeline.

    The loaded bundle is the pipeline's :attr:`~motiond.daemon.pipeline.Pipeline.model`.

    Raises
    ------
    BundleError, ConfigError
        A broken bundle, or settings that do not fit it (a window of another
        length than the bundle's).
    """
    model = load_recogniser(config.model, intra_op_threads=config.intra_op_threads)
    try:
        settings = pipeline_settings(config, model)
        pipeline = Pipeline(model, settings, clock=clock)
    except MotiondError:
        raise
    except Exception as err:  # values of the bundle the loader's checks let through
        raise BundleError(
            f"{config.model}: the bundle loads but no pipeline can be built from it "
            f"({type(err).__name__}: {err}); retrain it with `motiond train`"
        ) from err
    smoke_test(model, settings)
    return pipeline
