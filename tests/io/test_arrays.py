"""CSV / NPZ / NPY readers and writers: exact round trips and precise errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from motiond.errors import MocapFormatError, SpecError
from motiond.io.arrays import read_csv, read_npy, read_npz, write_csv, write_npz
from motiond.io.asfamc import load_amc
from motiond.models.motion import Motion


@pytest.fixture(scope="module")
def walk(cmu_dir: Path) -> Motion:
    return load_amc(cmu_dir / "16" / "16_15.amc")


@pytest.fixture(scope="module")
def kick(cmu_dir: Path) -> Motion:
    return load_amc(cmu_dir / "10" / "10_01.amc")  # a CRLF subject


def _assert_identical(back: Motion, motion: Motion) -> None:
    assert back.channels == motion.channels
    assert back.frames.dtype == np.float64
    assert back.frames.shape == motion.frames.shape
    assert back.frames.tobytes() == motion.frames.tobytes()  # bit for bit, -0.0 included
    assert back.frame_rate == motion.frame_rate
    assert dict(back.rotation_orders) == dict(motion.rotation_orders)
    assert back.length_unit_m == motion.length_unit_m
    assert back.up_axis == motion.up_axis


# ------------------------------------------------------------------ round trips


@pytest.mark.data
@pytest.mark.parametrize("time_column", [False, True])
def test_csv_round_trip_of_real_motions(
    tmp_path: Path, walk: Motion, kick: Motion, time_column: bool
) -> None:
    for motion in (walk, kick):
        write_csv(tmp_path / "m.csv", motion, time_column=time_column)
        _assert_identical(read_csv(tmp_path / "m.csv"), motion)


@pytest.mark.data
def test_npz_round_trip_of_real_motions(tmp_path: Path, walk: Motion, kick: Motion) -> None:
    for motion in (walk, kick):
        write_npz(tmp_path / "m.npz", motion)
        _assert_identical(read_npz(tmp_path / "m.npz"), motion)


finite = st.floats(allow_nan=False, allow_infinity=False, allow_subnormal=True, width=64)


@st.composite
def motions(draw: st.DrawFn) -> Motion:
    width = draw(st.integers(1, 5))
    frames = draw(arrays(np.float64, (draw(st.integers(0, 6)), width), elements=finite))
    axes = draw(st.permutations(["tx", "ty", "tz", "rx", "ry", "rz", "l"]))[:width]
    rot = "".join(a[1] for a in axes if a.startswith("r"))
    return Motion(
        frames=frames,
        channels=tuple(f"j:{k % 2}.{a}" for k, a in enumerate(axes)),
        frame_rate=draw(st.floats(1e-3, 1e4)),
        rotation_orders={"j:0": rot} if rot else {},
        length_unit_m=draw(st.none() | st.floats(1e-6, 10.0)),
        up_axis=draw(st.sampled_from("xyz")),
    )


@settings(max_examples=60, deadline=None)
@given(motion=motions())
def test_csv_and_npz_round_trips_are_exact(
    tmp_path_factory: pytest.TempPathFactory, motion: Motion
) -> None:
    folder = tmp_path_factory.mktemp("rt")
    write_csv(folder / "m.csv", motion)
    _assert_identical(read_csv(folder / "m.csv"), motion)
    write_npz(folder / "m.npz", motion)
    _assert_identical(read_npz(folder / "m.npz"), motion)


# ------------------------------------------------------------------ CSV frame rate


def _csv(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "m.csv"
    path.write_text(text)
    return path


def test_frame_rate_argument_beats_metadata_beats_time_column(tmp_path: Path) -> None:
    body = "time,a.tx\n0.0,1\n0.01,2\n0.02,3\n"
    assert read_csv(_csv(tmp_path, body)).frame_rate == pytest.approx(100.0, rel=1e-12)
    with_meta = "# frame_rate: 50\n" + body
    assert read_csv(_csv(tmp_path, with_meta)).frame_rate == 50.0
    assert read_csv(_csv(tmp_path, with_meta), frame_rate=25.0).frame_rate == 25.0
    motion = read_csv(_csv(tmp_path, body))
    assert motion.channels == ("a.tx",)
    np.testing.assert_array_equal(motion.frames, [[1.0], [2.0], [3.0]])


def test_csv_with_a_byte_order_mark(tmp_path: Path) -> None:
    path = tmp_path / "bom.csv"
    path.write_bytes(b"\xef\xbb\xbftime,a.tx\n0.0,1\n0.01,2\n")
    assert read_csv(path).channels == ("a.tx",)


def test_no_frame_rate_says_how_to_give_one(tmp_path: Path) -> None:
    with pytest.raises(MocapFormatError) as info:
        read_csv(_csv(tmp_path, "a.tx,a.ty\n1,2\n"))
    assert "frame_rate=" in info.value.message
    assert "# frame_rate:" in info.value.message
    assert "'time'" in info.value.message


def test_non_uniform_time_column(tmp_path: Path) -> None:
    path = _csv(tmp_path, "time,a.tx\n0.0,1\n0.01,2\n0.0201,3\n0.03,4\n")
    with pytest.raises(MocapFormatError) as info:
        read_csv(path)
    assert info.value.line == 4
    assert "not uniform" in info.value.message
    assert "frame_rate=" in info.value.message
    # Jitter within the tolerance is accepted.
    assert read_csv(_csv(tmp_path, "time,a.tx\n0.0,1\n0.0100000001,2\n0.02,3\n")).frame_rate == (
        pytest.approx(100.0)
    )


def test_csv_metadata_is_read(tmp_path: Path) -> None:
    text = (
        "# exported by hand\n"
        "# note: colons in free comments are fine\n"
        "# frame_rate: 60\n"
        "# up_axis: z\n"
        "# length_unit_m: 0.01\n"
        "# rotation_order: mixamorig:Hips zyx\n"
        "\n"
        "mixamorig:Hips.rz, mixamorig:Hips.ry ,mixamorig:Hips.rx\n"
        "1,2,3\n"
        "\n"
        "4,5,6\n"
    )
    motion = read_csv(_csv(tmp_path, text))
    assert motion.frame_rate == 60.0
    assert motion.up_axis == "z"
    assert motion.length_unit_m == 0.01
    assert dict(motion.rotation_orders) == {"mixamorig:Hips": "zyx"}
    assert motion.channels == ("mixamorig:Hips.rz", "mixamorig:Hips.ry", "mixamorig:Hips.rx")
    np.testing.assert_array_equal(motion.frames, [[1, 2, 3], [4, 5, 6]])


# ------------------------------------------------------------------ CSV errors


def _csv_error(tmp_path: Path, text: str) -> MocapFormatError:
    with pytest.raises(MocapFormatError) as info:
        read_csv(_csv(tmp_path, text), frame_rate=30.0)
    return info.value


def test_csv_row_with_wrong_value_count(tmp_path: Path) -> None:
    err = _csv_error(tmp_path, "# c\na.tx,a.ty\n1,2\n3,4,5\n")
    assert err.line == 4
    assert "expected 2 comma-separated values" in err.message
    assert "got 3" in err.message


def test_csv_non_numeric_value(tmp_path: Path) -> None:
    err = _csv_error(tmp_path, "a.tx,a.ty\n1,2\n\n3,x4\n")
    assert err.line == 4
    assert "column 'a.ty'" in err.message
    assert "'x4'" in err.message
    assert "must be a number" in err.message


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n# frame_rate: 3\n"])
def test_csv_empty_file(tmp_path: Path, text: str) -> None:
    err = _csv_error(tmp_path, text)
    assert "empty file" in err.message
    assert "header line of channel names" in err.message


def test_csv_duplicate_channel_names(tmp_path: Path) -> None:
    err = _csv_error(tmp_path, "# c\n\na.tx,a.ty,a.tx\n1,2,3\n")
    assert err.line == 3
    assert "'a.tx' appears more than once" in err.message


def test_csv_malformed_channel_name(tmp_path: Path) -> None:
    err = _csv_error(tmp_path, "a.tx,speed\n1,2\n")
    assert err.line == 1
    assert "'speed' is not 'joint.axis'" in err.message


def test_csv_bad_metadata(tmp_path: Path) -> None:
    err = _csv_error(tmp_path, "# up_axis: w\na.tx\n1\n")
    assert err.line == 1
    assert "x, y or z" in err.message
    err = _csv_error(tmp_path, "# x\n# rotation_order: hips xyy\na.tx\n1\n")
    assert err.line == 2
    assert "<joint> <order>" in err.message


# ------------------------------------------------------------------ NPZ errors


def _npz(tmp_path: Path, **arrays: np.ndarray) -> Path:
    path = tmp_path / "m.npz"
    with path.open("wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]
    return path


def test_npz_missing_arrays(tmp_path: Path) -> None:
    with pytest.raises(MocapFormatError, match=r"missing arrays \['channels'\]"):
        read_npz(_npz(tmp_path, frames=np.zeros((2, 1))))


def test_npz_one_dimensional_frames(tmp_path: Path) -> None:
    path = _npz(tmp_path, frames=np.zeros(3), channels=np.array(["a.tx"]), frame_rate=np.array(1.0))
    with pytest.raises(MocapFormatError, match=r"2-D \(T, D\) array, got shape \(3,\)"):
        read_npz(path)


def test_npz_refuses_pickled_arrays(tmp_path: Path) -> None:
    path = _npz(
        tmp_path,
        frames=np.zeros((1, 1)),
        channels=np.array(["a.tx"], dtype=object),
        frame_rate=np.array(1.0),
    )
    with pytest.raises(MocapFormatError, match="pickle"):
        read_npz(path)


def test_npz_frame_rate_argument_and_missing_rate(tmp_path: Path) -> None:
    path = _npz(tmp_path, frames=np.ones((2, 1)), channels=np.array(["a.tx"]))
    with pytest.raises(MocapFormatError, match="pass frame_rate="):
        read_npz(path)
    assert read_npz(path, frame_rate=12.0).frame_rate == 12.0


def test_npz_bad_rotation_orders(tmp_path: Path) -> None:
    path = _npz(
        tmp_path,
        frames=np.ones((2, 1)),
        channels=np.array(["a.rx"]),
        frame_rate=np.array(3.0),
        rotation_orders=np.array(json.dumps({"a": "xq"})),
    )
    with pytest.raises(MocapFormatError, match="JSON object"):
        read_npz(path)


def test_not_a_numpy_file(tmp_path: Path) -> None:
    path = tmp_path / "m.npz"
    path.write_text("hello")
    with pytest.raises(MocapFormatError, match="not a NumPy file"):
        read_npz(path)


# ------------------------------------------------------------------ NPY


def test_npy_structured_array(tmp_path: Path) -> None:
    data = np.zeros(3, dtype=[("root.tx", "f8"), ("root.rx", "f4"), ("knee.rx", "i4")])
    data["root.tx"] = [1.5, 2.5, 3.5]
    data["knee.rx"] = [7, 8, 9]
    np.save(tmp_path / "s.npy", data)
    motion = read_npy(tmp_path / "s.npy", frame_rate=60.0)
    assert motion.channels == ("root.tx", "root.rx", "knee.rx")
    np.testing.assert_array_equal(motion.frames, [[1.5, 0, 7], [2.5, 0, 8], [3.5, 0, 9]])
    assert motion.frame_rate == 60.0


def test_npy_plain_array_needs_channels_and_rate(tmp_path: Path) -> None:
    np.save(tmp_path / "p.npy", np.arange(6.0).reshape(3, 2))
    with pytest.raises(MocapFormatError, match="pass channels= with 2 names"):
        read_npy(tmp_path / "p.npy", frame_rate=10.0)
    with pytest.raises(MocapFormatError, match="pass frame_rate="):
        read_npy(tmp_path / "p.npy", channels=["a.tx", "a.ty"])
    with pytest.raises(SpecError, match="2 columns but 3 channel names"):
        read_npy(tmp_path / "p.npy", frame_rate=10.0, channels=["a.tx", "a.ty", "a.tz"])
    motion = read_npy(tmp_path / "p.npy", frame_rate=10.0, channels=["a.tx", "a.ty"])
    np.testing.assert_array_equal(motion.frames, np.arange(6.0).reshape(3, 2))


def test_npy_one_dimensional_array(tmp_path: Path) -> None:
    np.save(tmp_path / "v.npy", np.arange(4.0))
    with pytest.raises(MocapFormatError) as info:
        read_npy(tmp_path / "v.npy", frame_rate=10.0, channels=["a.tx"])
    assert "expected a 2-D (T, D) array or a structured array, got shape (4,)" in info.value.message
    assert "(T, 1)" in info.value.message


def test_npy_non_numeric_array(tmp_path: Path) -> None:
    np.save(tmp_path / "b.npy", np.zeros((2, 2), dtype=bool))
    with pytest.raises(MocapFormatError, match="real numbers"):
        read_npy(tmp_path / "b.npy", frame_rate=10.0, channels=["a.tx", "a.ty"])
