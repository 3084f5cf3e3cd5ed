"""Mirroring and speed perturbation of a Motion (motiond.trainer.augment)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from motiond.errors import SpecError
from motiond.io.asfamc import Skeleton, load_amc, read_asf
from motiond.models.motion import Motion
from motiond.models.preprocess import Preprocessor
from motiond.models.rotation import euler_to_matrix
from motiond.trainer.augment import change_speed, mirror, mirror_joint, mirror_pairs

M = np.diag([-1.0, 1.0, 1.0])  # the reflection about CMU's lateral x axis


def _rotation(values: dict[str, np.ndarray], order: str, n: int) -> np.ndarray:
    """(T, 3, 3) extrinsic rotations of a joint's dofs (a missing dof is 0)."""
    angles = np.column_stack([values.get(a, np.zeros(n)) for a in "xyz"])
    return euler_to_matrix(angles, "xyz") if order else np.broadcast_to(np.eye(3), (n, 3, 3))


def forward_kinematics(skeleton: Skeleton, motion: Motion) -> dict[str, np.ndarray]:
    """(T, 3) world position of every bone's end (and the root), the Acclaim way.

    A bone's world rotation is its parent's times ``C L C^-1``, with ``C`` its
    ``axis`` orientation and ``L`` its dof rotations (both extrinsic xyz as
    CMU states them); its end is its start plus that rotation of
    ``direction * length``.
    """
    n = motion.n_frames

    def dofs(joint: str) -> dict[str, np.ndarray]:
        return {
            c.split(".")[1][1]: motion.column(c)
            for c in motion.channels
            if c.startswith(f"{joint}.r")
        }

    root_rot = _rotation(dofs("root"), "xyz", n)
    pos = {"root": np.column_stack([motion.column(f"root.t{a}") for a in "xyz"])}
    rot = {"root": root_rot}
    parents = skeleton.parents
    for bone in skeleton.bones:  # CMU lists parents before children
        c = euler_to_matrix(np.array([bone.axis]), bone.axis_order)[0]
        local = _rotation(dofs(bone.name), bone.rotation_order, n)
        rot[bone.name] = rot[parents[bone.name]] @ (c @ local @ c.T)
        pos[bone.name] = pos[parents[bone.name]] + rot[bone.name] @ np.array(bone.offset)
    return pos


def symmetric(skeleton: Skeleton) -> Skeleton:
    """The skeleton with each left bone the mirror image of its right one."""
    names = [b.name for b in skeleton.bones]
    out = []
    for bone in skeleton.bones:
        other = mirror_joint(bone.name, names)
        if other != bone.name and bone.name.startswith("l"):
            right = skeleton.bone(other)
            direction = tuple(float(v) for v in M @ np.array(right.direction))
            ax, ay, az = right.axis
            bone = replace(bone, direction=direction, length=right.length, axis=(ax, -ay, -az))
        elif other == bone.name:
            _, dy, dz = bone.direction
            bone = replace(bone, direction=(0.0, dy, dz))
        out.append(bone)
    return replace(skeleton, bones=tuple(out))


@pytest.fixture(scope="module")
def walk(cmu_dir: Path) -> tuple[Skeleton, Motion]:
    skeleton = read_asf(cmu_dir / "16" / "16.asf")
    return skeleton, load_amc(cmu_dir / "16" / "16_15.amc", skeleton)


def test_side_names_pair_up_for_cmu_and_bvh() -> None:
    cmu = ["root", "lowerback", "lfemur", "rfemur", "lhipjoint", "rhipjoint", "lthumb", "rthumb"]
    assert mirror_joint("lfemur", cmu) == "rfemur"
    assert mirror_joint("rhipjoint", cmu) == "lhipjoint"
    assert mirror_joint("lowerback", cmu) == "lowerback"
    assert mirror_joint("root", cmu) == "root"
    bvh = ["Hips", "LeftUpLeg", "RightUpLeg", "LHipJoint", "RHipJoint", "LowerBack", "Spine"]
    assert mirror_joint("LeftUpLeg", bvh) == "RightUpLeg"
    assert mirror_joint("RHipJoint", bvh) == "LHipJoint"
    assert mirror_joint("LowerBack", bvh) == "LowerBack"


def test_every_cmu_skeleton_has_mirrored_bone_frames(cmu_dir: Path, cmu_more_dir: Path) -> None:
    # The sign rule of mirror() holds when the pairs' axis frames are mirror
    # images (C_l = M C_r M) and the midline ones are their own.
    skeletons = sorted(cmu_dir.glob("*/*.asf")) + sorted(cmu_more_dir.glob("*/*.asf"))
    assert len(skeletons) >= 20
    for path in skeletons:
        skeleton = read_asf(path)
        names = [b.name for b in skeleton.bones]
        for bone in skeleton.bones:
            other = skeleton.bone(mirror_joint(bone.name, names))
            c = euler_to_matrix(np.array([bone.axis]), bone.axis_order)[0]
            c_other = euler_to_matrix(np.array([other.axis]), other.axis_order)[0]
            np.testing.assert_allclose(c, M @ c_other @ M, atol=1e-6, err_msg=f"{path} {bone}")
            assert bone.dofs == other.dofs, (path, bone.name)


def test_mirroring_twice_is_the_identity(walk: tuple[Skeleton, Motion]) -> None:
    _, motion = walk
    once = mirror(motion)
    assert not np.allclose(once.frames, motion.frames)
    np.testing.assert_array_equal(mirror(once).frames, motion.frames)
    assert once.channels == motion.channels
    assert dict(once.rotation_orders) == dict(motion.rotation_orders)


def test_mirrored_left_foot_follows_the_original_right_foot_reflected(
    walk: tuple[Skeleton, Motion],
) -> None:
    skeleton, motion = walk
    sym = symmetric(skeleton)
    original = forward_kinematics(sym, motion)
    mirrored = forward_kinematics(sym, mirror(motion))
    for joint in ("lfoot", "rtoes", "lhand", "rradius", "head", "lowerback", "root"):
        other = mirror_joint(joint, [b.name for b in sym.bones])
        np.testing.assert_allclose(mirrored[joint], original[other] @ M, atol=1e-9)
    # The feet take turns: the original's right foot is not its left one.
    assert np.abs(original["lfoot"] - original["rfoot"] @ M).max() > 5.0
    # On the subject's own (slightly asymmetric) skeleton, within a few centimetres.
    unit_cm = 100 * skeleton.length_unit_m
    real = forward_kinematics(skeleton, motion)
    real_mirrored = forward_kinematics(skeleton, mirror(motion))
    err = np.abs(real_mirrored["lfoot"] - real["rfoot"] @ M).max() * unit_cm
    assert err < 5.0, err


def test_symmetric_pose_stays_symmetric(walk: tuple[Skeleton, Motion]) -> None:
    skeleton, motion = walk
    sym = symmetric(skeleton)
    # A pose symmetric by construction: the left half copied, mirrored, to the right.
    frame = motion.frames[:1].copy()
    names = [b.name for b in sym.bones]
    where = {c: i for i, c in enumerate(motion.channels)}
    for c, i in where.items():
        joint, axis = c.split(".")
        other = mirror_joint(joint, names)
        flip = (axis[0] == "r" and axis[1] != "x") or axis == "tx"
        if joint.startswith("r") and other != joint:
            frame[0, i] = frame[0, where[f"{other}.{axis}"]] * (-1.0 if flip else 1.0)
        elif other == joint and flip:
            frame[0, i] = 0.0
    pose = motion.replace(frames=frame)
    np.testing.assert_allclose(mirror(pose).frames, pose.frames, atol=1e-12)
    pos = forward_kinematics(sym, pose)
    np.testing.assert_allclose(pos["lfoot"], pos["rfoot"] @ M, atol=1e-9)
    assert abs(pos["head"][0, 0] - pos["root"][0, 0]) < 1e-9


def test_mirror_through_the_features_swaps_sides_and_flips_turns(
    walk: tuple[Skeleton, Motion],
) -> None:
    _, motion = walk
    prep = Preprocessor().fit([motion])
    names = prep.feature_names_
    a, b = prep.features(motion), prep.features(mirror(motion))
    col = {n: i for i, n in enumerate(names)}
    np.testing.assert_allclose(b[:, col["lfemur.rx"]], a[:, col["rfemur.rx"]], atol=1e-9)
    np.testing.assert_allclose(b[:, col["lfemur.ry"]], -a[:, col["rfemur.ry"]], atol=1e-9)
    # The heading-frame sideways speed and the turning rate change sign, the forward speed not.
    for name, sign in (("root.vx_h", -1), ("root.vz_h", 1), ("root.yaw_rate", -1)):
        np.testing.assert_allclose(b[:, col[name]], sign * a[:, col[name]], atol=1e-6)
    np.testing.assert_allclose(b[:, col["root.rx_h"]], a[:, col["root.rx_h"]], atol=1e-6)
    np.testing.assert_allclose(b[:, col["root.rz_h"]], -a[:, col["root.rz_h"]], atol=1e-6)


def test_mirror_refuses_lopsided_channels_and_bad_axes() -> None:
    m = Motion(np.zeros((3, 2)), ("lfemur.rx", "rfemur.ry"), 120.0)
    with pytest.raises(SpecError, match=r"rfemur\.rx"):
        mirror(m)
    with pytest.raises(SpecError, match="up axis"):
        mirror(Motion(np.zeros((3, 1)), ("root.tx",), 120.0), lateral_axis="y")
    assert mirror_pairs(["root.tx", "lfemur.rx", "rfemur.rx"]) == {
        "root": "root",
        "lfemur": "rfemur",
        "rfemur": "lfemur",
    }


def test_speed_change_plays_the_motion_faster_at_its_own_rate() -> None:
    rate = 120.0
    t = np.arange(601) / rate
    frames = np.column_stack([np.sin(2 * np.pi * 1.0 * t), 100 * t])
    motion = Motion(frames, ("a.rx", "root.tx"), rate)
    fast = change_speed(motion, 1.25)
    assert fast.frame_rate == rate
    assert fast.n_frames == 481  # floor(600 / 1.25) + 1
    tt = np.arange(fast.n_frames) / rate
    inner = slice(20, -20)  # away from the edge padding
    np.testing.assert_allclose(
        fast.frames[inner, 0], np.sin(2 * np.pi * 1.25 * tt)[inner], atol=1e-3
    )
    np.testing.assert_allclose(fast.frames[inner, 1], 125 * tt[inner], rtol=1e-4)
    slow = change_speed(motion, 0.8)
    assert slow.n_frames == 751
    assert change_speed(motion, 1.0) is motion
    with pytest.raises(SpecError, match="speed factor"):
        change_speed(motion, 3.0)


def test_speed_change_unwraps_angles_before_resampling() -> None:
    # A steady turn through +-180 deg: the wrapped channel jumps by 360 deg.
    rate = 120.0
    angle = (np.arange(240) * 3.0 + 180.0) % 360.0 - 180.0
    motion = Motion(angle[:, None], ("root.ry",), rate)
    fast = change_speed(motion, 1.25).frames[:, 0]
    np.testing.assert_allclose(np.diff(fast)[10:-10], 3.75, rtol=1e-3)


def test_speed_changes_the_duration_of_a_real_walk(walk: tuple[Skeleton, Motion]) -> None:
    _, motion = walk
    for factor in (0.8, 1.25):
        out = change_speed(motion, factor)
        assert out.duration == pytest.approx(motion.duration / factor, abs=1 / motion.frame_rate)
        assert out.channels == motion.channels
        assert np.isfinite(out.frames).all()
