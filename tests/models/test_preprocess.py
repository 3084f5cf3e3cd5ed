"""The preprocessing spec: channels, root handling, continuity, resampling, fitting."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from synthetic import turned, walking_in_circles

from motiond.errors import NotFittedError, SpecError
from motiond.models.preprocess import Preprocessor
from motiond.models.resample import resample

HEADINGS = [0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0]


@pytest.fixture(scope="module")
def motion():
    return walking_in_circles()


def test_default_channels_drop_hands_and_toes(motion) -> None:
    spec = Preprocessor().fit(motion)
    assert "lhand.rx" not in spec.input_channels_
    assert "rtoes.rx" not in spec.input_channels_
    assert spec.input_channels_[:6] == (
        "root.tx",
        "root.ty",
        "root.tz",
        "root.rx",
        "root.ry",
        "root.rz",
    )
    assert spec.feature_names_[:6] == (
        "root.ty", "root.vz_h", "root.vx_h", "root.yaw_rate", "root.rx_h", "root.rz_h",
    )  # fmt: skip
    assert len(spec.feature_names_) == len(spec.input_channels_)
    assert spec.transform(motion).shape == (160, len(spec.feature_names_))


def test_the_euler_flip_is_in_the_input(motion) -> None:
    # The synthetic root heads through +-90 deg: rx and rz jump by ~180 deg there,
    # which is what the heading split has to undo.
    rx = motion.column("root.rx")
    assert np.abs(np.diff(rx)).max() > 150.0


@pytest.mark.parametrize("heading", HEADINGS)
def test_features_do_not_depend_on_heading_or_place(motion, heading: float) -> None:
    spec = Preprocessor().fit(motion)
    moved = turned(motion, heading, (130.0, 0.0, -75.0))
    np.testing.assert_allclose(spec.transform(moved), spec.transform(motion), atol=1e-7)


def test_root_features_are_continuous_and_right(motion) -> None:
    spec = Preprocessor(target_rate=None).fit(motion)
    f = spec.features(motion)
    names = spec.feature_names_
    tilt_x = f[:, names.index("root.rx_h")]
    t = np.arange(motion.n_frames) / motion.frame_rate
    np.testing.assert_allclose(tilt_x, 8.0 * np.sin(2 * np.pi * t) + 3.0, atol=1e-8)
    # 1.25 turns over 4 s of a 20-unit circle: speed and turn rate are constant.
    yaw = f[1:, names.index("root.yaw_rate")]
    np.testing.assert_allclose(yaw, 360.0 * 1.25 / t[-1], rtol=1e-9)
    speed = np.hypot(f[1:, names.index("root.vz_h")], f[1:, names.index("root.vx_h")])
    chord = 2 * 20.0 * np.sin(np.deg2rad(360.0 * 1.25 / (motion.n_frames - 1)) / 2)
    np.testing.assert_allclose(speed, chord * motion.frame_rate, rtol=1e-9)
    assert np.abs(np.diff(f[:, names.index("root.rz_h")])).max() < 1.0


def test_unwrap_removes_jumps_at_180() -> None:
    motion = walking_in_circles()
    frames = motion.frames.copy()
    col = motion.index(["lfemur.ry"])[0]
    frames[:, col] = (np.linspace(150.0, 230.0, motion.n_frames) + 180.0) % 360.0 - 180.0
    wrapped = motion.replace(frames=frames)
    spec = Preprocessor(target_rate=None).fit(wrapped)
    got = spec.features(wrapped)[:, spec.feature_names_.index("lfemur.ry")]
    np.testing.assert_allclose(got, np.linspace(150.0, 230.0, motion.n_frames), atol=1e-9)
    raw = Preprocessor(target_rate=None, unwrap=False).fit(wrapped)
    assert (
        np.abs(np.diff(raw.features(wrapped)[:, raw.feature_names_.index("lfemur.ry")])).max() > 300
    )


def test_resampling_matches_the_resampler(motion) -> None:
    full = Preprocessor(target_rate=None).fit(motion).features(motion)
    at40 = Preprocessor(target_rate=40.0).fit(motion).features(motion)
    np.testing.assert_allclose(at40, resample(full, 120.0, 40.0), atol=1e-9)


def test_mean_and_scale_are_fitted(motion) -> None:
    spec = Preprocessor(scale="std").fit([motion, turned(motion, 30.0, (0.0, 0.0, 0.0))])
    y = spec.transform(motion)
    np.testing.assert_allclose(y.mean(axis=0), 0.0, atol=1e-9)
    assert spec.n_frames_fit_ == 2 * y.shape[0]
    np.testing.assert_allclose(y.std(axis=0)[spec.scale_ != 1.0], 1.0, rtol=1e-9)


def test_spec_round_trips_through_json(motion) -> None:
    spec = Preprocessor(scale="std").fit(motion)
    again = Preprocessor.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert again.input_channels_ == spec.input_channels_
    np.testing.assert_array_equal(again.transform(motion), spec.transform(motion))


def test_spec_version_and_consistency_are_checked(motion) -> None:
    data = Preprocessor().fit(motion).to_dict()
    with pytest.raises(SpecError, match="version"):
        Preprocessor.from_dict({**data, "version": 99})
    with pytest.raises(SpecError, match="inconsistent"):
        Preprocessor.from_dict({**data, "mean": data["mean"][:-1]})
    with pytest.raises(SpecError, match="missing"):
        Preprocessor.from_dict({k: v for k, v in data.items() if k != "rate"})


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(1, 50), min_size=1, max_size=20), st.sampled_from([120.0, 100.0, 30.0]))
def test_stream_equals_batch(chunks: list[int], rate: float) -> None:
    motion = walking_in_circles(n_frames=300, frame_rate=rate)
    spec = Preprocessor(scale="std").fit(motion)
    stream = spec.stream(motion.frame_rate)
    raw = spec.inputs(motion)
    out, i, k = [], 0, 0
    while i < raw.shape[0]:
        step = chunks[k % len(chunks)]
        out.append(stream.update(raw[i : i + step]))
        i, k = i + step, k + 1
    out.append(stream.flush())
    np.testing.assert_allclose(np.concatenate(out), spec.transform(motion), atol=1e-9)


def test_drop_and_raw_root_modes(motion) -> None:
    drop = Preprocessor(root="drop").fit(motion)
    assert drop.feature_names_[:3] == ("root.ty", "root.rx_h", "root.rz_h")
    np.testing.assert_allclose(
        drop.transform(turned(motion, 123.0, (5.0, 0.0, 5.0))), drop.transform(motion), atol=1e-7
    )
    raw = Preprocessor(root="raw").fit(motion)
    assert raw.feature_names_[:6] == raw.input_channels_[:6] == (
        "root.tx", "root.ty", "root.tz", "root.rx", "root.ry", "root.rz",
    )  # fmt: skip


def test_errors_say_what_is_wrong(motion) -> None:
    with pytest.raises(NotFittedError, match="fit"):
        Preprocessor().transform(motion)
    no_root = motion.select([c for c in motion.channels if not c.startswith("root.")])
    with pytest.raises(SpecError, match="root='raw'"):
        Preprocessor().fit(no_root)
    spec = Preprocessor().fit(motion)
    with pytest.raises(SpecError, match="expected frames of"):
        spec.stream(120.0).update(np.zeros((2, 3)))
    # Channels the spec never reads may go; one it reads may not.
    spec.transform(motion.select([c for c in motion.channels if c != "lhand.rx"]))
    with pytest.raises(SpecError, match=r"missing channels \['lfemur.rx'\]"):
        spec.transform(motion.select([c for c in motion.channels if c != "lfemur.rx"]))
    with pytest.raises(SpecError, match="root must be one of"):
        Preprocessor(root="sideways").fit(motion)  # type: ignore[arg-type]


# ---------------------------------------------------------------- real CMU trials

REAL_TRIALS = ["35/35_01", "64/64_01", "05/05_06", "14/14_32", "135/135_02"]


@pytest.fixture(scope="module")
def real_trials(cmu_dir):
    from motiond.io.loader import load_motion

    return {name: load_motion(cmu_dir / f"{name}.amc") for name in REAL_TRIALS}


def test_cmu_gives_the_papers_50_dofs(real_trials) -> None:
    motion = real_trials["35/35_01"]
    assert len(motion.channels) == 62
    spec = Preprocessor().fit(motion)
    assert len(spec.input_channels_) == len(spec.feature_names_) == 50
    assert not {c.split(".")[0] for c in spec.input_channels_} & {
        "rhand", "rfingers", "rthumb", "lhand", "lfingers", "lthumb", "rtoes", "ltoes",
    }  # fmt: skip
    # 358 frames at 120 Hz are 120 frames at 40 Hz.
    assert spec.transform(motion).shape == (120, 50)


@pytest.mark.parametrize("name", REAL_TRIALS)
def test_real_trials_do_not_depend_on_heading_or_place(real_trials, name: str) -> None:
    motion = real_trials[name]
    spec = Preprocessor().fit(motion)
    reference = spec.transform(motion)
    for heading in HEADINGS[1:]:
        moved = turned(motion, heading, (310.0, 0.0, -140.0))
        # The raw Euler angles change a lot (dropping ry alone would not do) ...
        assert np.abs(moved.column("root.rx") - motion.column("root.rx")).max() > 1.0
        # ... the features do not.
        np.testing.assert_allclose(spec.transform(moved), reference, atol=1e-8)


def test_real_root_features_are_continuous(real_trials) -> None:
    # Golf 64_01 turns through +-180 deg of heading, where CMU's rx/rz swing by ~180 deg.
    motion = real_trials["64/64_01"]
    assert np.ptp(motion.column("root.rx")) > 150.0
    spec = Preprocessor(target_rate=None).fit(motion)
    f = spec.features(motion)
    for name in ("root.rx_h", "root.rz_h"):
        assert np.abs(np.diff(f[:, spec.feature_names_.index(name)])).max() < 5.0
