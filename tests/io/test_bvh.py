"""BVH reading of hand-written files, writing, and round trips of real CMU motions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from motiond.errors import MocapFormatError, SpecError
from motiond.io.asfamc import load_amc, read_asf
from motiond.io.bvh import read_bvh, read_bvh_full, write_bvh
from motiond.io.labels import IndexRow
from motiond.models.motion import Motion

# Mixed channel orders, a 0-channel joint, a translating non-root joint, braces on
# the same line as a name, tabs, End Sites, and a joint with two children.
HAND_BVH = """\
HIERARCHY
ROOT Hips
{
\tOFFSET 0.0 90.0 0.0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT Chest
\t{
\t\tOFFSET 0 10 0
\t\tCHANNELS 3 Xrotation Yrotation Zrotation
\t\tJOINT Neck {
\t\t\tOFFSET 0 20 1.5
\t\t\tCHANNELS 2 Zrotation Xrotation
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 0 5 0
\t\t\t}
\t\t}
\t\tJOINT Slider
\t\t{
\t\t\tOFFSET 3 0 0
\t\t\tCHANNELS 2 Yposition Xrotation
\t\t\tEnd Site { OFFSET 1 0 0 }
\t\t}
\t}
\tJOINT LeftHip
\t{
\t\tOFFSET 8 0 0
\t\tCHANNELS 0
\t\tJOINT LeftFoot
\t\t{
\t\t\tOFFSET 0 -40 0
\t\t\tCHANNELS 3 Yrotation Xrotation Zrotation
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 0 0 10
\t\t\t}
\t\t}
\t}
}
MOTION
Frames: 3
Frame Time: 0.04
1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16
-1 -2 -3 -4 -5 -6 -7 -8 -9 -10 -11 -12 -13 -14 -15 -16
0.5 1e-3 -0 7.25 8 9 10 11 12 13 14 15 16 17 18 1.5e2
"""

HAND_CHANNELS = (
    "Hips.tx",
    "Hips.ty",
    "Hips.tz",
    "Hips.rz",
    "Hips.rx",
    "Hips.ry",
    "Chest.rx",
    "Chest.ry",
    "Chest.rz",
    "Neck.rz",
    "Neck.rx",
    "Slider.ty",
    "Slider.rx",
    "LeftFoot.ry",
    "LeftFoot.rx",
    "LeftFoot.rz",
)


def _write(tmp_path: Path, text: str, name: str = "hand.bvh") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_hand_written_bvh(tmp_path: Path) -> None:
    hierarchy, motion = read_bvh_full(_write(tmp_path, HAND_BVH))
    assert motion.channels == HAND_CHANNELS
    assert dict(motion.rotation_orders) == {
        "Hips": "yxz",  # Zrotation Xrotation Yrotation: R = Rz @ Rx @ Ry
        "Chest": "zyx",
        "Neck": "xz",
        "Slider": "x",
        "LeftFoot": "zxy",
    }
    assert motion.frame_rate == pytest.approx(25.0, rel=1e-12)
    assert motion.frames.shape == (3, 16)
    np.testing.assert_array_equal(motion.frames[0], np.arange(1, 17))
    np.testing.assert_array_equal(motion.frames[1], -np.arange(1, 17))
    assert motion.frames[2, 0] == 0.5
    assert motion.frames[2, 1] == 1e-3
    assert motion.frames[2, -1] == 150.0
    assert np.signbit(motion.frames[2, 2])  # "-0" keeps its sign
    assert hierarchy.parents == {
        "Hips": None,
        "Chest": "Hips",
        "Neck": "Chest",
        "Slider": "Chest",
        "LeftHip": "Hips",
        "LeftFoot": "LeftHip",
    }
    assert hierarchy.offsets["Neck"] == (0.0, 20.0, 1.5)
    joints = {j.name: j for j in hierarchy.joints}
    assert joints["LeftHip"].channels == ()
    assert joints["Neck"].end_sites == ((0.0, 5.0, 0.0),)
    assert joints["Slider"].end_sites == ((1.0, 0.0, 0.0),)
    assert joints["Chest"].end_sites == ()


def test_crlf_bvh_reads_the_same(tmp_path: Path) -> None:
    lf = read_bvh(_write(tmp_path, HAND_BVH))
    crlf_path = tmp_path / "crlf.bvh"
    crlf_path.write_bytes(HAND_BVH.replace("\n", "\r\n").encode())
    crlf = read_bvh(crlf_path)
    assert crlf.channels == lf.channels
    np.testing.assert_array_equal(crlf.frames, lf.frames)


def test_a_byte_order_mark_is_not_part_of_the_first_line(tmp_path: Path) -> None:
    plain = read_bvh(_write(tmp_path, HAND_BVH))
    marked = tmp_path / "bom.bvh"
    marked.write_bytes(b"\xef\xbb\xbf" + HAND_BVH.encode())
    np.testing.assert_array_equal(read_bvh(marked).frames, plain.frames)


def test_hand_written_bvh_round_trips(tmp_path: Path) -> None:
    first = read_bvh(_write(tmp_path, HAND_BVH))
    write_bvh(tmp_path / "again.bvh", first)
    again = read_bvh(tmp_path / "again.bvh")
    assert set(again.channels) == set(first.channels)
    np.testing.assert_array_equal(again.select(first.channels).frames, first.frames)
    assert dict(again.rotation_orders) == dict(first.rotation_orders)
    assert again.frame_rate == pytest.approx(first.frame_rate, rel=1e-9)


# ------------------------------------------------------------------ bad BVH files


def _bvh_error(tmp_path: Path, text: str) -> MocapFormatError:
    with pytest.raises(MocapFormatError) as info:
        read_bvh(_write(tmp_path, text, "bad.bvh"))
    return info.value


def _line_of(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.split("\n"), 1) if needle in line)


def test_row_with_wrong_value_count(tmp_path: Path) -> None:
    text = HAND_BVH.replace("-15 -16\n", "-15\n")
    err = _bvh_error(tmp_path, text)
    assert err.line == _line_of(text, "-1 -2 -3")
    assert "expected 16 values" in err.message
    assert "got 15" in err.message


def test_non_numeric_frame_value(tmp_path: Path) -> None:
    text = HAND_BVH.replace(" 7.25 ", " seven ")
    err = _bvh_error(tmp_path, text)
    assert err.line == _line_of(text, "seven")
    assert "'seven'" in err.message
    assert "value 4 of the frame" in err.message


def test_frame_count_mismatch(tmp_path: Path) -> None:
    text = HAND_BVH.replace("Frames: 3", "Frames: 4")
    err = _bvh_error(tmp_path, text)
    assert "'Frames: 4'" in err.message
    assert "3 frame lines follow" in err.message


def test_unknown_channel_name(tmp_path: Path) -> None:
    text = HAND_BVH.replace("CHANNELS 2 Zrotation Xrotation", "CHANNELS 2 Zrotation Wrotation")
    err = _bvh_error(tmp_path, text)
    assert err.line == _line_of(text, "Wrotation")
    assert "unknown channel 'Wrotation' of joint 'Neck'" in err.message
    assert "Xrotation" in err.message


def test_missing_brace(tmp_path: Path) -> None:
    text = HAND_BVH.replace("\tJOINT LeftHip\n\t{", "\tJOINT LeftHip\n")
    err = _bvh_error(tmp_path, text)
    assert err.line == _line_of(text, "OFFSET 8 0 0")
    assert "expected '{'" in err.message


def test_missing_motion_section(tmp_path: Path) -> None:
    err = _bvh_error(tmp_path, HAND_BVH.split("MOTION")[0])
    assert "no MOTION line" in err.message


def test_bad_frame_time(tmp_path: Path) -> None:
    text = HAND_BVH.replace("Frame Time: 0.04", "Frame Time: 0")
    err = _bvh_error(tmp_path, text)
    assert err.line == _line_of(text, "Frame Time")
    assert "positive number of seconds" in err.message


# ------------------------------------------------------------------ writing real data


@pytest.fixture(scope="module")
def one_trial_per_subject(cmu_dir: Path, cmu_index: list[IndexRow]) -> list[Path]:
    """The shortest trial of each subject (CRLF subjects included)."""
    best: dict[str, IndexRow] = {}
    for row in cmu_index:
        if row.label == "skeleton" or row.frames is None:
            continue
        if row.subject not in best or row.frames < (best[row.subject].frames or 0):
            best[row.subject] = row
    return [cmu_dir / row.file for row in best.values()]


def _joints(channels: tuple[str, ...]) -> list[str]:
    return list(dict.fromkeys(c.rpartition(".")[0] for c in channels))


def _assert_same(back: Motion, motion: Motion) -> None:
    assert len(back.channels) == len(motion.channels) > 0
    assert set(back.channels) == set(motion.channels)
    np.testing.assert_array_equal(back.select(motion.channels).frames, motion.frames)
    assert dict(back.rotation_orders) == dict(motion.rotation_orders)
    assert back.frame_rate == pytest.approx(motion.frame_rate, rel=1e-9)


@pytest.mark.data
def test_real_motions_round_trip_with_skeleton(
    tmp_path: Path, one_trial_per_subject: list[Path]
) -> None:
    assert len(one_trial_per_subject) == 12
    for amc in one_trial_per_subject:
        motion = load_amc(amc)
        skeleton = read_asf(amc.parent / f"{amc.parent.name}.asf")
        out = tmp_path / f"{amc.stem}.bvh"
        write_bvh(out, motion, skeleton)
        hierarchy, back = read_bvh_full(out)
        _assert_same(back, motion)
        parents = hierarchy.parents
        assert parents.pop("root") is None
        assert parents == skeleton.parents
        joints = {j.name: j for j in hierarchy.joints}
        assert joints["lhipjoint"].channels == ()  # dof-less bones are 0-channel joints
        assert joints["ltibia"].offset == skeleton.bone("lfemur").offset
        assert joints["lfemur"].offset == skeleton.bone("lhipjoint").offset
        assert joints["ltoes"].end_sites == (skeleton.bone("ltoes").offset,)


@pytest.mark.data
def test_real_motions_round_trip_flat(tmp_path: Path, one_trial_per_subject: list[Path]) -> None:
    for amc in one_trial_per_subject[:4]:
        motion = load_amc(amc)
        write_bvh(tmp_path / "flat.bvh", motion)
        hierarchy, back = read_bvh_full(tmp_path / "flat.bvh")
        _assert_same(back, motion)
        # Joints keep the motion's order; only rotations within a joint are reversed.
        assert _joints(back.channels) == _joints(motion.channels)
        assert {p for p in hierarchy.parents.values()} == {None, "root"}
        assert all(j.offset == (0.0, 0.0, 0.0) for j in hierarchy.joints)


def test_rotation_channels_written_reversed(tmp_path: Path) -> None:
    motion = Motion(
        frames=np.array([[1.0, 2.0, 3.0, 4.0]]),
        channels=("hip.rx", "hip.ry", "hip.rz", "hip.tx"),
        frame_rate=30.0,
        rotation_orders={"hip": "zxy"},
    )
    write_bvh(tmp_path / "o.bvh", motion)
    text = (tmp_path / "o.bvh").read_text()
    assert "CHANNELS 4 Xposition Yrotation Xrotation Zrotation" in text
    back = read_bvh(tmp_path / "o.bvh")
    assert back.rotation_orders["hip"] == "zxy"
    np.testing.assert_array_equal(back.select(motion.channels).frames, motion.frames)


def test_a_selected_motion_keeps_the_orders_of_its_own_rotations(tmp_path: Path) -> None:
    motion = Motion(
        frames=np.array([[1.0, 2.0, 3.0, 4.0, 5.0]]),
        channels=("hip.rx", "hip.ry", "hip.rz", "hip.tx", "knee.rx"),
        frame_rate=30.0,
        rotation_orders={"hip": "zxy", "knee": "x"},
    )
    part = motion.select(["hip.tx", "hip.rz", "hip.rx"])  # hip.ry and the knee left out
    assert part.rotation_orders == {"hip": "zx"}
    write_bvh(tmp_path / "part.bvh", part)  # the full "zxy" would be refused
    back = read_bvh(tmp_path / "part.bvh")
    assert back.rotation_orders["hip"] == "zx"
    np.testing.assert_array_equal(back.select(part.channels).frames, part.frames)


def test_write_rejects_what_bvh_cannot_hold(tmp_path: Path) -> None:
    frames = np.zeros((2, 2))
    with pytest.raises(SpecError, match="bone length"):
        write_bvh(
            tmp_path / "x.bvh", Motion(frames, ("a.rx", "a.l"), 30.0, rotation_orders={"a": "x"})
        )
    with pytest.raises(SpecError, match="no entry in rotation_orders"):
        write_bvh(tmp_path / "x.bvh", Motion(frames, ("a.rx", "a.ry"), 30.0))
    with pytest.raises(SpecError, match="must name each of them once"):
        write_bvh(
            tmp_path / "x.bvh", Motion(frames, ("a.rx", "a.ry"), 30.0, rotation_orders={"a": "xz"})
        )
    with pytest.raises(SpecError, match="no spaces"):
        write_bvh(tmp_path / "x.bvh", Motion(frames, ("a b.rx", "a b.tx"), 30.0))


@pytest.mark.data
def test_write_rejects_joints_missing_from_the_skeleton(tmp_path: Path, cmu_dir: Path) -> None:
    skeleton = read_asf(cmu_dir / "16" / "16.asf")
    motion = Motion(np.zeros((1, 1)), ("tail.rx",), 120.0)
    with pytest.raises(SpecError, match=r"\['tail'\] are not bones"):
        write_bvh(tmp_path / "x.bvh", motion, skeleton)
