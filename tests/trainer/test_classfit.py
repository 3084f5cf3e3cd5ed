"""Per-class GPDM fits on real CMU data: parallel equals serial, and the summary is right."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from motiond.errors import ConfigError, NotFittedError, SpecError
from motiond.io.loader import load_motion
from motiond.models.preprocess import Preprocessor
from motiond.trainer.classfit import (
    CLASS_GPDM_DEFAULTS,
    FAST_GPDM_PARAMS,
    ClassModels,
    fit_class_models,
    format_summary,
)
from motiond.trainer.segments import take_segments

pytestmark = pytest.mark.data

#: Two classes: "run" (two short trials, 94 frames at 40 Hz: within the budget, kept
#: whole) and "golf" (two trials, 315 frames: cut to the budget).
TRIALS = {"run": ["09/09_01.amc", "09/09_02.amc"], "golf": ["64/64_01.amc", "64/64_02.amc"]}
BUDGET = 150
GPDM_PARAMS = {"n_rounds": 3, "iters_per_round": 10}


@pytest.fixture(scope="module")
def data(cmu_dir: Path, cmu_index) -> tuple[dict[str, list[np.ndarray]], Preprocessor]:
    labels = {row.file: row.label for row in cmu_index}
    motions = {label: [load_motion(cmu_dir / f) for f in files] for label, files in TRIALS.items()}
    for label, files in TRIALS.items():
        assert all(labels[f] == label for f in files)
    prep = Preprocessor(target_rate=40.0).fit([m for ms in motions.values() for m in ms])
    poses = {label: [prep.transform(m) for m in ms] for label, ms in motions.items()}
    return poses, prep


@pytest.fixture(scope="module")
def serial(data) -> ClassModels:
    poses, prep = data
    return fit_class_models(
        poses, prep, max_frames=BUDGET, gpdm_params=GPDM_PARAMS, seed=4, n_jobs=1
    )


def test_parallel_fit_equals_serial(data, serial: ClassModels) -> None:
    poses, prep = data
    parallel = fit_class_models(
        poses, prep, max_frames=BUDGET, gpdm_params=GPDM_PARAMS, seed=4, n_jobs=2
    )
    assert list(parallel.models) == list(serial.models) == ["run", "golf"]
    assert parallel.segments == serial.segments
    for label, model in serial.models.items():
        other = parallel.models[label]
        # One BLAS thread everywhere (run_parallel): the fits are the same to the bit.
        np.testing.assert_array_equal(other.X_, model.X_)
        assert other.objective_ == model.objective_
        np.testing.assert_array_equal(other.alpha_, model.alpha_)
        np.testing.assert_array_equal(other.beta_, model.beta_)


def test_the_fast_schedule_is_opt_in(data, serial: ClassModels) -> None:
    assert "warm_start" not in CLASS_GPDM_DEFAULTS
    assert not any(m.warm_start for m in serial.models.values())
    poses, prep = data
    one = {"run": poses["run"]}
    fast = fit_class_models(
        one, prep, max_frames=BUDGET, gpdm_params={**FAST_GPDM_PARAMS, "n_rounds": 3}, seed=4
    )
    model = fast.models["run"]
    assert model.warm_start
    assert model.n_rounds_ == 3
    # Same start and data, other search: carrying SCG's state ends elsewhere.
    assert model.objective_ != serial.models["run"].objective_


def test_summary_matches_the_models(data, serial: ClassModels) -> None:
    poses, prep = data
    assert serial.preprocessor is prep
    assert [r.label for r in serial.summary] == ["run", "golf"]
    for row in serial.summary:
        trials = poses[row.label]
        model = serial.models[row.label]
        segs = serial.segments[row.label]
        assert row.n_trials == len(trials)
        assert row.frames_available == sum(t.shape[0] for t in trials)
        assert row.frames_used == sum(s.n_frames for s in segs) == model.X_.shape[0]
        assert row.frames_used <= BUDGET
        assert row.n_segments == len(segs) == len(model.lengths_)
        assert row.trials_used == len({s.trial for s in segs})
        assert row.objective == model.objective_
        assert row.n_rounds == model.n_rounds_ <= GPDM_PARAMS["n_rounds"]
        assert row.n_evaluations == model.n_fev_ > 0
        assert row.seconds > 0
        # The model saw exactly the segments, each its own sequence, in order.
        parts = take_segments(trials, segs)
        np.testing.assert_array_equal(model.lengths_, [p.shape[0] for p in parts])
        np.testing.assert_allclose(model.mean_, np.vstack(parts).mean(axis=0), rtol=1e-12)
    run, golf = serial.summary
    assert run.frames_used == run.frames_available == 94  # short class: every frame
    assert [(s.start, s.stop) for s in serial.segments["run"]] == [(0, 50), (0, 44)]
    assert golf.frames_available == 315
    assert golf.frames_used == 120  # two 60-frame windows; a third would exceed 150
    assert golf.trials_used == 2
    text = format_summary(serial)
    assert "golf" in text
    assert "120" in text
    assert "315" in text


def test_inputs_are_checked(data) -> None:
    poses, prep = data
    with pytest.raises(NotFittedError, match="Preprocessor is not fitted"):
        fit_class_models(poses, Preprocessor())
    with pytest.raises(SpecError, match=r"expected a \(T, 50\) array"):
        fit_class_models({"run": [poses["run"][0][:, :10]]}, prep)
    with pytest.raises(SpecError, match="has no trials"):
        fit_class_models({"run": []}, prep)
    with pytest.raises(ConfigError, match="unknown GPDM settings"):
        fit_class_models(poses, prep, gpdm_params={"rounds": 3})
    with pytest.raises(ConfigError, match="cannot be sent to worker processes"):
        fit_class_models(poses, prep, gpdm_params={"callback": print})
    with pytest.raises(ConfigError, match="leaves no room"):
        fit_class_models(poses, prep, max_frames=20, gpdm_params=GPDM_PARAMS)
