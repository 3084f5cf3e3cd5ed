"""ASF/AMC reading against the shared CMU data, plus synthetic and corrupted files."""

from __future__ import annotations

import math
import random
import shutil
from pathlib import Path

import numpy as np
import pytest

from motiond.errors import MocapFormatError
from motiond.io import asfamc
from motiond.io._textio import read_lines
from motiond.io.asfamc import Skeleton, find_asf, load_amc, read_amc, read_asf
from motiond.io.labels import IndexRow
from motiond.models.motion import Motion

pytestmark = pytest.mark.data

CRLF_SUBJECTS = ("10", "64", "118")
# A short LF walk trial that the corruption tests edit.
TRIAL = "16/16_15.amc"


@pytest.fixture(scope="module")
def trials(cmu_dir: Path, cmu_index: list[IndexRow]) -> dict[str, Motion]:
    """Every AMC of INDEX.tsv, loaded once."""
    return {r.file: load_amc(cmu_dir / r.file) for r in cmu_index if r.label != "skeleton"}


@pytest.fixture(scope="module")
def skeletons(cmu_dir: Path, cmu_index: list[IndexRow]) -> dict[str, Skeleton]:
    return {r.subject: read_asf(cmu_dir / r.file) for r in cmu_index if r.label == "skeleton"}


def _naive_amc(path: Path, skeleton: Skeleton) -> np.ndarray:
    """An independent, deliberately simple AMC reader to check the real one against."""
    frames: list[dict[str, list[float]]] = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts or parts[0].startswith(("#", ":")):
            continue
        if parts[0].isdigit():
            frames.append({})
        else:
            frames[-1][parts[0]] = [float(p) for p in parts[1:]]
    rows = []
    for frame in frames:
        row = list(frame["root"])
        for bone in skeleton.bones:
            row.extend(frame.get(bone.name, []))
        rows.append(row)
    return np.array(rows)


def _trial_lines(cmu_dir: Path) -> list[str]:
    return (cmu_dir / TRIAL).read_text().split("\n")


def _write_trial(tmp_path: Path, cmu_dir: Path, lines: list[str], name: str = "16_15.amc") -> Path:
    """Write edited AMC lines next to a copy of the subject's ASF."""
    shutil.copy(cmu_dir / "16" / "16.asf", tmp_path / "16.asf")
    out = tmp_path / name
    out.write_text("\n".join(lines))
    return out


def _frame_line(lines: list[str], number: int) -> int:
    """1-based line number of the line holding frame ``number``."""
    return lines.index(str(number)) + 1


# ------------------------------------------------------------------ the real data


def test_every_asf_parses(skeletons: dict[str, Skeleton], cmu_index: list[IndexRow]) -> None:
    assert len(skeletons) == sum(r.label == "skeleton" for r in cmu_index) == 12
    for subject, sk in skeletons.items():
        with_dofs = [b for b in sk.bones if b.dofs]
        # 30 bone blocks; the root and the 28 bones with dofs are the 29 AMC lines per frame.
        assert len(sk.bones) == 30, subject
        assert 1 + len(with_dofs) == 29, subject
        assert len(sk.channels) == 62, subject
        assert sk.root.order == ("tx", "ty", "tz", "rx", "ry", "rz")
        assert sk.angle_unit == "deg"
        assert sk.length_unit_m == pytest.approx(0.0254 / 0.45)
        assert set(sk.parents) == {b.name for b in sk.bones}
        for bone in with_dofs:
            assert len(bone.limits) == len(bone.dofs), bone.name
            assert all(lo <= hi for lo, hi in bone.limits), bone.name
        assert [b.id for b in sk.bones] == list(range(1, 31))


def test_every_amc_loads_with_indexed_frame_count(
    trials: dict[str, Motion], cmu_index: list[IndexRow], skeletons: dict[str, Skeleton]
) -> None:
    rows = [r for r in cmu_index if r.label != "skeleton"]
    assert len(rows) == len(trials) > 70
    for row in rows:
        motion = trials[row.file]
        assert motion.n_frames == row.frames, row.file
        assert motion.frames.shape == (row.frames, 62), row.file
        assert motion.channels == skeletons[row.subject].channels, row.file
        assert motion.frame_rate == 120.0
        assert motion.length_unit_m == pytest.approx(0.0254 / 0.45)
        assert np.isfinite(motion.frames).all(), row.file


def test_values_match_an_independent_reader(cmu_dir: Path, skeletons: dict[str, Skeleton]) -> None:
    for name, subject in ((TRIAL, "16"), ("10/10_01.amc", "10"), ("135/135_04.amc", "135")):
        motion = read_amc(cmu_dir / name, skeletons[subject])
        np.testing.assert_array_equal(motion.frames, _naive_amc(cmu_dir / name, skeletons[subject]))


def test_channels_follow_bonedata_order_not_amc_order(trials: dict[str, Motion]) -> None:
    channels = trials[TRIAL].channels
    assert channels[:6] == ("root.tx", "root.ty", "root.tz", "root.rx", "root.ry", "root.rz")
    # In the AMC, lowerback comes right after root and lfemur much later; bonedata has them
    # the other way round, and the dof-less lhipjoint contributes nothing.
    assert channels[6:9] == ("lfemur.rx", "lfemur.ry", "lfemur.rz")
    assert (
        channels.index("lfemur.rx") < channels.index("rfemur.rx") < channels.index("lowerback.rx")
    )
    assert not any(c.startswith("lhipjoint.") for c in channels)
    at = channels.index("lclavicle.ry")
    assert channels[at : at + 2] == ("lclavicle.ry", "lclavicle.rz")


def test_rotation_orders(trials: dict[str, Motion]) -> None:
    orders = trials[TRIAL].rotation_orders
    assert orders["root"] == "xyz"
    assert orders["lfemur"] == "xyz"
    assert orders["lfoot"] == "xz"
    assert orders["lclavicle"] == "yz"
    assert orders["ltibia"] == "x"
    assert "lhipjoint" not in orders
    assert len(orders) == 29


def test_fast_and_general_paths_agree(cmu_dir: Path, skeletons: dict[str, Skeleton]) -> None:
    for name, subject in ((TRIAL, "16"), ("64/64_01.amc", "64")):
        path = cmu_dir / name
        lines = read_lines(path)
        first, _ = asfamc._read_header(path, lines)
        layout = asfamc._layout(skeletons[subject])
        fast = asfamc._read_fast(lines, first, layout)
        assert fast is not None  # CMU files take the fast path
        general = asfamc._read_general(path, lines, first, layout)
        np.testing.assert_array_equal(fast, general)


# ------------------------------------------------------------------ line endings


def test_crlf_subjects_really_are_crlf(cmu_dir: Path) -> None:
    for subject in CRLF_SUBJECTS:
        for path in sorted((cmu_dir / subject).iterdir()):
            assert b"\r\n" in path.read_bytes(), path


def test_lf_copy_of_crlf_file_gives_identical_frames(
    tmp_path: Path, cmu_dir: Path, trials: dict[str, Motion]
) -> None:
    for subject, trial in (("10", "10_02"), ("64", "64_07"), ("118", "118_09")):
        for name in (f"{subject}.asf", f"{trial}.amc"):
            data = (cmu_dir / subject / name).read_bytes()
            (tmp_path / name).write_bytes(data.replace(b"\r\n", b"\n"))
        assert b"\r" not in (tmp_path / f"{trial}.amc").read_bytes()
        lf = load_amc(tmp_path / f"{trial}.amc")
        crlf = trials[f"{subject}/{trial}.amc"]
        np.testing.assert_array_equal(lf.frames, crlf.frames)
        assert lf.channels == crlf.channels


def test_crlf_copy_of_lf_file_gives_identical_frames(
    tmp_path: Path, cmu_dir: Path, trials: dict[str, Motion]
) -> None:
    for name in ("16.asf", "16_15.amc"):
        data = (cmu_dir / "16" / name).read_bytes()
        (tmp_path / name).write_bytes(data.replace(b"\n", b"\r\n"))
    np.testing.assert_array_equal(load_amc(tmp_path / "16_15.amc").frames, trials[TRIAL].frames)


# ------------------------------------------------------------------ free-form AMC


def _frames_of(lines: list[str]) -> list[tuple[str, list[str]]]:
    """(frame-number line, bone lines) per frame, after the 3 header lines."""
    out: list[tuple[str, list[str]]] = []
    for line in lines[3:]:
        if line.strip().isdigit():
            out.append((line, []))
        elif line.strip():
            out[-1][1].append(line)
    return out


def test_bones_in_shuffled_order_give_identical_frames(
    tmp_path: Path, cmu_dir: Path, trials: dict[str, Motion]
) -> None:
    lines = _trial_lines(cmu_dir)
    rng = random.Random(7)
    out = lines[:3]
    for number, bones in _frames_of(lines):
        shuffled = bones[:]
        rng.shuffle(shuffled)
        out += [number, *shuffled]
    assert out != lines[: len(out)]
    motion = load_amc(_write_trial(tmp_path, cmu_dir, out))
    np.testing.assert_array_equal(motion.frames, trials[TRIAL].frames)


def test_interleaved_comments_and_blank_lines_give_identical_frames(
    tmp_path: Path, cmu_dir: Path, trials: dict[str, Motion]
) -> None:
    lines = _trial_lines(cmu_dir)
    out = ["# leading comment", *lines[:3], ""]
    for k, (number, bones) in enumerate(_frames_of(lines)):
        out += [number, f"# frame {number} begins", *bones[:2], ""]
        out += [f"{bones[2]}   # trailing comment {k}", *bones[3:]]
    out.append("# end")
    motion = load_amc(_write_trial(tmp_path, cmu_dir, out))
    np.testing.assert_array_equal(motion.frames, trials[TRIAL].frames)


# ------------------------------------------------------------------ synthetic skeletons

_RAD_ASF = """\
# tiny skeleton, angles in radians
:version 1.10
:name tiny
:units
  mass 1.0
  length 1.0
  angle {angle}
:documentation
  anything at all
:root
  order TX TY TZ RX RY RZ
  axis XYZ
  position 0 0 0
  orientation 0 0 {orient}
:bonedata
  begin
    id 1
    name spine
    direction 0 1 0
    length 2.0
    axis 0 0 {orient} XYZ
    dof rz rx
    limits ({lo} {hi})
           (-1.0 1.0)
  end
  begin
    id 2
    name stub
    direction 1 0 0
    length 1.5
    axis 0 0 0 XYZ
  end
  begin
    id 3
    name slider
    direction 0 0 1
    length 1.0
    axis 0 0 0 XYZ
    dof tx l
    limits (-5 5) (0 2)
  end
:hierarchy
  begin
    root spine stub
    spine slider
  end
"""

_RAD_AMC = """\
:FULLY-SPECIFIED
{keyword}
1
root 1.0 2.0 3.0 {a} {b} 0.0
spine {b} {a}
slider 0.25 1.5
2
slider 0.5 1.25
root 1.5 2.5 3.5 0.0 {a} {b}
spine {a} 0.0
"""


def _tiny(tmp_path: Path, angle: str, keyword: str) -> Motion:
    rad = angle == "rad"
    asf = _RAD_ASF.format(
        angle=angle,
        orient=math.pi / 2 if rad else 90,
        lo=-math.pi / 4 if rad else -45,
        hi=math.pi / 4 if rad else 45,
    )
    (tmp_path / "tiny.asf").write_text(asf)
    a, b = (math.pi / 6, -math.pi / 3) if keyword != ":DEGREES" and rad else (30.0, -60.0)
    (tmp_path / "tiny_01.amc").write_text(_RAD_AMC.format(keyword=keyword, a=repr(a), b=repr(b)))
    return load_amc(tmp_path / "tiny_01.amc")


def test_synthetic_skeleton_layout(tmp_path: Path) -> None:
    motion = _tiny(tmp_path, "deg", ":DEGREES")
    sk = read_asf(tmp_path / "tiny.asf")
    assert sk.name == "tiny"
    assert sk.version == "1.10"
    assert motion.channels == (
        *(f"root.{a}" for a in ("tx", "ty", "tz", "rx", "ry", "rz")),
        "spine.rz",
        "spine.rx",
        "slider.tx",
        "slider.l",
    )
    assert dict(motion.rotation_orders) == {"root": "xyz", "spine": "zx"}
    assert sk.parents == {"spine": "root", "stub": "root", "slider": "spine"}
    assert sk.children["stub"] == ()
    assert sk.bone("spine").limits == ((-45.0, 45.0), (-1.0, 1.0))
    assert sk.bone("slider").limits == ((-5.0, 5.0), (0.0, 2.0))
    assert sk.bone("spine").offset == (0.0, 2.0, 0.0)
    np.testing.assert_array_equal(
        motion.frames,
        [
            [1.0, 2.0, 3.0, 30.0, -60.0, 0.0, -60.0, 30.0, 0.25, 1.5],
            [1.5, 2.5, 3.5, 0.0, 30.0, -60.0, 30.0, 0.0, 0.5, 1.25],
        ],
    )


@pytest.mark.parametrize("keyword", [":RADIANS", ""])
def test_radians_are_converted_to_degrees(tmp_path: Path, keyword: str) -> None:
    motion = _tiny(tmp_path, "rad", keyword)
    expected = [
        [1.0, 2.0, 3.0, 30.0, -60.0, 0.0, -60.0, 30.0, 0.25, 1.5],
        [1.5, 2.5, 3.5, 0.0, 30.0, -60.0, 30.0, 0.0, 0.5, 1.25],
    ]
    # Translations and the bone length stay as they are; only rotations are scaled.
    np.testing.assert_allclose(motion.frames, expected, rtol=1e-12, atol=1e-12)
    assert motion.frames[0, 8] == 0.25
    sk = read_asf(tmp_path / "tiny.asf")
    assert sk.angle_unit == "rad"
    assert sk.root.orientation[2] == pytest.approx(90.0)
    assert sk.bone("spine").axis[2] == pytest.approx(90.0)
    assert sk.bone("spine").limits[0] == pytest.approx((-45.0, 45.0))
    assert sk.bone("slider").limits == ((-5.0, 5.0), (0.0, 2.0))  # tx and l are not angles


def test_amc_degrees_keyword_wins_over_asf_radians(tmp_path: Path) -> None:
    motion = _tiny(tmp_path, "rad", ":DEGREES")
    assert motion.frames[0, 3] == 30.0


# ------------------------------------------------------------------ bad AMC files


def _error(path: Path) -> MocapFormatError:
    with pytest.raises(MocapFormatError) as info:
        load_amc(path)
    assert info.value.path == str(path)
    return info.value


def test_truncated_frame_mid_file(tmp_path: Path, cmu_dir: Path) -> None:
    lines = _trial_lines(cmu_dir)
    start = _frame_line(lines, 5)
    del lines[start + 2]  # the 3rd bone line of frame 5 (index start - 1 is its number)
    err = _error(_write_trial(tmp_path, cmu_dir, lines))
    assert err.line == start
    assert "frame 5" in err.message
    assert "truncated" in err.message
    assert "missing bone(s) upperback" in err.message
    assert f"before line {_frame_line(lines, 6)}" in err.message


def test_truncated_frame_at_end_of_file(tmp_path: Path, cmu_dir: Path) -> None:
    lines = _trial_lines(cmu_dir)
    while not lines[-1].strip():
        lines.pop()
    last = len(lines) - 30  # index of the last frame number: 29 bone lines follow it
    assert lines[last].strip().isdigit()
    err = _error(_write_trial(tmp_path, cmu_dir, lines[:-4]))
    assert err.line == last + 1
    assert f"frame {lines[last]}" in err.message
    assert "end of the file" in err.message
    assert "ltoes" in err.message


def test_unknown_bone(tmp_path: Path, cmu_dir: Path) -> None:
    lines = _trial_lines(cmu_dir)
    at = _frame_line(lines, 3) + 4
    lines[at - 1] = "tail " + lines[at - 1].split(None, 1)[1]
    err = _error(_write_trial(tmp_path, cmu_dir, lines))
    assert err.line == at
    assert "unknown bone 'tail'" in err.message
    assert "expected a bone of the skeleton" in err.message


def test_wrong_value_count(tmp_path: Path, cmu_dir: Path) -> None:
    lines = _trial_lines(cmu_dir)
    at = _frame_line(lines, 9) + 1  # the root line: 6 values
    assert lines[at - 1].startswith("root ")
    lines[at - 1] = lines[at - 1].rsplit(None, 1)[0]
    err = _error(_write_trial(tmp_path, cmu_dir, lines))
    assert err.line == at
    assert "'root' takes 6 value(s), got 5" in err.message


def test_non_numeric_value(tmp_path: Path, cmu_dir: Path) -> None:
    lines = _trial_lines(cmu_dir)
    at = _frame_line(lines, 12) + 2
    name, first, *rest = lines[at - 1].split()
    lines[at - 1] = " ".join([name, first, "1.2.3", *rest[1:]])
    err = _error(_write_trial(tmp_path, cmu_dir, lines))
    assert err.line == at
    assert "'1.2.3'" in err.message
    assert "must be a number" in err.message
    assert f"bone {name!r}" in err.message


def test_frame_number_out_of_sequence(tmp_path: Path, cmu_dir: Path) -> None:
    lines = _trial_lines(cmu_dir)
    at = _frame_line(lines, 7)
    lines[at - 1] = "8"
    err = _error(_write_trial(tmp_path, cmu_dir, lines))
    assert err.line == at
    assert "expected 7 after frame 6, got 8" in err.message


def test_duplicate_bone_in_frame(tmp_path: Path, cmu_dir: Path) -> None:
    lines = _trial_lines(cmu_dir)
    at = _frame_line(lines, 4) + 2
    lines.insert(at, lines[at - 1])
    err = _error(_write_trial(tmp_path, cmu_dir, lines))
    assert err.line == at + 1
    assert "appears twice in frame 4" in err.message
    assert f"first at line {at}" in err.message


def test_bone_missing_from_every_frame(tmp_path: Path, cmu_dir: Path) -> None:
    # Every frame alike, so only the check of the first frame's bones can catch it.
    lines = [line for line in _trial_lines(cmu_dir) if not line.startswith("ltoes ")]
    err = _error(_write_trial(tmp_path, cmu_dir, lines))
    assert err.line == 4  # frame 1
    assert "frame 1 is truncated: missing bone(s) ltoes" in err.message


def test_bone_renamed_in_every_frame(tmp_path: Path, cmu_dir: Path) -> None:
    lines = [line.replace("lhumerus ", "lupperarm ") for line in _trial_lines(cmu_dir)]
    err = _error(_write_trial(tmp_path, cmu_dir, lines))
    first = next(i for i, line in enumerate(lines) if line.startswith("lupperarm "))
    assert err.line == first + 1
    assert "unknown bone 'lupperarm'" in err.message


def test_header_only_file_has_no_frames(tmp_path: Path, cmu_dir: Path) -> None:
    err = _error(_write_trial(tmp_path, cmu_dir, _trial_lines(cmu_dir)[:3]))
    assert err.line is None
    assert "no frames" in err.message


def test_bone_data_before_first_frame_number(tmp_path: Path, cmu_dir: Path) -> None:
    lines = _trial_lines(cmu_dir)
    del lines[3]  # the first frame number
    err = _error(_write_trial(tmp_path, cmu_dir, lines))
    assert err.line == 4
    assert "expected a frame number" in err.message


# ------------------------------------------------------------------ finding the ASF


def test_missing_asf_beside_amc(tmp_path: Path, cmu_dir: Path) -> None:
    shutil.copy(cmu_dir / TRIAL, tmp_path / "16_15.amc")
    err = _error(tmp_path / "16_15.amc")
    assert err.line is None
    assert "no 16.asf beside it" in err.message
    assert "skeleton=" in err.message


def test_two_unrelated_asfs_are_ambiguous(tmp_path: Path, cmu_dir: Path) -> None:
    shutil.copy(cmu_dir / TRIAL, tmp_path / "16_15.amc")
    shutil.copy(cmu_dir / "16" / "16.asf", tmp_path / "a.asf")
    shutil.copy(cmu_dir / "16" / "16.asf", tmp_path / "b.asf")
    err = _error(tmp_path / "16_15.amc")
    assert "2 .asf files" in err.message
    assert "a.asf, b.asf" in err.message


def test_the_only_asf_in_the_folder_is_used(
    tmp_path: Path, cmu_dir: Path, trials: dict[str, Motion]
) -> None:
    shutil.copy(cmu_dir / TRIAL, tmp_path / "walk.amc")
    shutil.copy(cmu_dir / "16" / "16.asf", tmp_path / "subject.asf")
    assert find_asf(tmp_path / "walk.amc") == tmp_path / "subject.asf"
    np.testing.assert_array_equal(load_amc(tmp_path / "walk.amc").frames, trials[TRIAL].frames)


def test_skeleton_given_as_path(tmp_path: Path, cmu_dir: Path, trials: dict[str, Motion]) -> None:
    shutil.copy(cmu_dir / TRIAL, tmp_path / "16_15.amc")
    motion = load_amc(tmp_path / "16_15.amc", skeleton=cmu_dir / "16" / "16.asf", frame_rate=60)
    assert motion.frame_rate == 60.0
    np.testing.assert_array_equal(motion.frames, trials[TRIAL].frames)


# ------------------------------------------------------------------ bad ASF files


def _asf_error(tmp_path: Path, text: str) -> MocapFormatError:
    path = tmp_path / "bad.asf"
    path.write_text(text)
    with pytest.raises(MocapFormatError) as info:
        read_asf(path)
    return info.value


def _tiny_asf() -> list[str]:
    return _RAD_ASF.format(angle="deg", orient=0, lo=-45, hi=45).split("\n")


def test_asf_limits_must_match_dofs(tmp_path: Path) -> None:
    lines = _tiny_asf()
    at = next(i for i, line in enumerate(lines) if "(-1.0 1.0)" in line)
    del lines[at]
    err = _asf_error(tmp_path, "\n".join(lines))
    assert err.line == at  # the 'limits' line just above
    assert "2 dof(s) (rz rx) but 1 limit pair(s)" in err.message


def test_asf_unknown_bone_in_hierarchy(tmp_path: Path) -> None:
    lines = _tiny_asf()
    at = lines.index("    spine slider")
    lines[at] = "    spine slidr"
    err = _asf_error(tmp_path, "\n".join(lines))
    assert err.line == at + 1
    assert "'slidr'" in err.message


def test_asf_bone_without_parent(tmp_path: Path) -> None:
    lines = _tiny_asf()
    lines.remove("    spine slider")
    err = _asf_error(tmp_path, "\n".join(lines))
    assert "['slider']" in err.message
    assert "needs a parent" in err.message


def test_asf_bad_dof_name(tmp_path: Path) -> None:
    lines = _tiny_asf()
    at = lines.index("    dof rz rx")
    lines[at] = "    dof rz rw"
    err = _asf_error(tmp_path, "\n".join(lines))
    assert err.line == at + 1
    assert "dof needs distinct names" in err.message


def test_asf_without_root_section(tmp_path: Path) -> None:
    text = "\n".join(_tiny_asf()).replace(":root", ":rootx")
    err = _asf_error(tmp_path, text)
    assert "no :root section" in err.message
