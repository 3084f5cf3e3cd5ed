"""``load_motion`` dispatches on the suffix and passes its arguments on."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from motiond.errors import MocapFormatError, SpecError
from motiond.io.arrays import write_csv, write_npz
from motiond.io.asfamc import load_amc
from motiond.io.bvh import write_bvh
from motiond.io.loader import SUPPORTED_SUFFIXES, load_motion
from motiond.models.motion import Motion


@pytest.fixture(scope="module")
def walk(cmu_dir: Path) -> Motion:
    return load_amc(cmu_dir / "16" / "16_15.amc")


def test_supported_suffixes() -> None:
    assert SUPPORTED_SUFFIXES == (".amc", ".bvh", ".csv", ".npy", ".npz")


@pytest.mark.data
def test_every_format_loads_the_same_motion(tmp_path: Path, cmu_dir: Path, walk: Motion) -> None:
    write_bvh(tmp_path / "w.bvh", walk)
    write_csv(tmp_path / "w.csv", walk)
    write_npz(tmp_path / "w.npz", walk)
    np.save(tmp_path / "w.npy", walk.frames)
    loaded = {
        ".amc": load_motion(cmu_dir / "16" / "16_15.amc"),
        ".bvh": load_motion(tmp_path / "w.bvh"),
        ".csv": load_motion(tmp_path / "w.csv"),
        ".npz": load_motion(tmp_path / "w.npz"),
        ".npy": load_motion(tmp_path / "w.npy", frame_rate=120.0, channels=walk.channels),
    }
    assert set(loaded) == set(SUPPORTED_SUFFIXES)
    for suffix, motion in loaded.items():
        np.testing.assert_array_equal(motion.select(walk.channels).frames, walk.frames, suffix)
        assert motion.frame_rate == pytest.approx(120.0, rel=1e-9), suffix


@pytest.mark.data
def test_suffixes_are_case_insensitive(tmp_path: Path, cmu_dir: Path, walk: Motion) -> None:
    shutil.copy(cmu_dir / "16" / "16_15.amc", tmp_path / "16_15.AMC")
    shutil.copy(cmu_dir / "16" / "16.asf", tmp_path / "16.ASF")
    np.testing.assert_array_equal(load_motion(tmp_path / "16_15.AMC").frames, walk.frames)
    write_csv(tmp_path / "w.CsV", walk)
    np.testing.assert_array_equal(load_motion(tmp_path / "w.CsV").frames, walk.frames)


def test_unknown_suffix_lists_the_supported_ones(tmp_path: Path) -> None:
    with pytest.raises(MocapFormatError) as info:
        load_motion(tmp_path / "walk.c3d")
    assert "'.c3d'" in info.value.message
    for suffix in SUPPORTED_SUFFIXES:
        assert suffix in info.value.message
    with pytest.raises(MocapFormatError, match="no suffix"):
        load_motion(tmp_path / "walk")


@pytest.mark.data
def test_skeleton_and_frame_rate_are_passed_on(tmp_path: Path, cmu_dir: Path, walk: Motion) -> None:
    shutil.copy(cmu_dir / "16" / "16_15.amc", tmp_path / "walk.amc")
    shutil.copy(cmu_dir / "16" / "16.asf", tmp_path / "a.asf")
    shutil.copy(cmu_dir / "16" / "16.asf", tmp_path / "b.asf")
    with pytest.raises(MocapFormatError, match="skeleton="):
        load_motion(tmp_path / "walk.amc")
    motion = load_motion(tmp_path / "walk.amc", skeleton=str(tmp_path / "b.asf"), frame_rate=30)
    assert motion.frame_rate == 30.0
    np.testing.assert_array_equal(motion.frames, walk.frames)
    write_bvh(tmp_path / "w.bvh", walk)
    assert load_motion(tmp_path / "w.bvh", frame_rate=60.0).frame_rate == 60.0


def test_arguments_for_other_formats_are_refused(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match=r"skeleton= applies to \.amc files only"):
        load_motion(tmp_path / "w.bvh", skeleton="x.asf")
    with pytest.raises(SpecError, match=r"channels= applies to plain \.npy"):
        load_motion(tmp_path / "w.csv", channels=["a.tx"])
