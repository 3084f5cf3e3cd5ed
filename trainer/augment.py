"""Training-data augmentation of a :class:`~motiond.models.motion.Motion`: mirroring and speed.

Nearly every recognition error is a person the training data never showed,
so training can add the same trials as another body would perform them:

- :func:`mirror` reflects a motion through the body's sagittal plane, so a
  walk leading with the right foot becomes one leading with the left;
- :func:`change_speed` plays a motion faster or slower through the project's
  resampler (:func:`~motiond.models.resample.resample`).

**Mirroring.** The reflection is ``M = diag(-1, 1, 1)`` about the lateral
world axis (``x`` for CMU and most BVH: the left bones point to +x in the
reference pose). A joint's rotation ``R`` (its Euler factors about the axes of
its local frame ``C``) maps to ``M R M``; for a single-axis factor that keeps
the rotation about the lateral axis and negates those about the other two. The
mirrored bone of a left/right pair takes these angles in *its* frame, which is
right when the pair's frames are mirror images (``C_left = M C_right M``, so
``C_left^-1 M C_right = M``) and a bone of the midline has a frame that the
mirror leaves alone: both hold for the CMU ASF skeletons (``axis 180 -30 -90``
for ``lhumerus``, ``180 30 90`` for ``rhumerus``; ``0 0 0`` along the spine;
``tests/models/test_augment.py`` checks every skeleton of the data) and for
BVH files, whose joint frames are the world's. The root's lateral
translation is negated, and its rotations about the vertical and forward axes.
Mirroring twice is the identity, exactly.

**Speed.** A motion played ``factor`` times faster has the same frames at
``factor`` times the rate; resampling those back to the original rate gives
``T / factor`` frames at the original rate. Rotation channels are unwrapped
first (a jump of 360 deg is no motion, but would be smoothed into one).
"""

from __future__ import annotations

import re
from collections.abc import Iterable

import numpy as np

from motiond.errors import SpecError
from motiond.models.motion import Motion, split_channel
from motiond.models.resample import resample
from motiond.types import FloatArray

__all__ = [
    "SPEED_RANGE",
    "change_speed",
    "mirror",
    "mirror_joint",
    "mirror_pairs",
]

#: The speed factors :func:`change_speed` accepts (the augmentation's sensible range and a margin).
SPEED_RANGE = (0.5, 2.0)

# CMU ASF: "lfemur" <-> "rfemur"; BVH: "LeftUpLeg" <-> "RightUpLeg" (also "Left_..." forms).
_SIDE_PATTERNS = (
    (re.compile(r"^Left(?=[A-Z_])"), "Right"),
    (re.compile(r"^Right(?=[A-Z_])"), "Left"),
    (re.compile(r"^left(?=[A-Z_])"), "right"),
    (re.compile(r"^right(?=[A-Z_])"), "left"),
    (re.compile(r"^l(?=[a-z]{3})"), "r"),
    (re.compile(r"^r(?=[a-z]{3})"), "l"),
    (re.compile(r"^L(?=[A-Z_])"), "R"),
    (re.compile(r"^R(?=[A-Z_])"), "L"),
)


def mirror_joint(joint: str, joints: Iterable[str]) -> str:
    """The joint on the other side of ``joint``, or ``joint`` itself on the midline.

    A name is sided when swapping its side prefix (``l``/``r`` of CMU ASF
    names, ``Left``/``Right``, ``L``/``R`` of BVH names) gives another joint
    of ``joints``; ``root`` or ``lowerback`` have no counterpart and stay.

    Parameters
    ----------
    joint : str
    joints : iterable of str
        Every joint of the motion.
    """
    known = set(joints)
    for pattern, other in _SIDE_PATTERNS:
        swapped = pattern.sub(other, joint, count=1)
        if swapped != joint and swapped in known:
            return swapped
    return joint


def mirror_pairs(channels: Iterable[str]) -> dict[str, str]:
    """Joint -> its mirror joint, for every joint of ``channels`` (midline ones: themselves).

    Raises
    ------
    SpecError
        If a sided joint's counterpart lacks one of its channels (the swap
        would lose a column).
    """
    channels = tuple(channels)
    joints = list(dict.fromkeys(split_channel(c)[0] for c in channels))
    pairs = {j: mirror_joint(j, joints) for j in joints}
    have = set(channels)
    for c in channels:
        joint, axis = split_channel(c)
        partner = f"{pairs[joint]}.{axis}"
        if partner not in have:
            raise SpecError(
                f"channel {c!r} has no mirror channel {partner!r}: the two sides of the "
                "skeleton must carry the same degrees of freedom to be mirrored"
            )
    return pairs


def mirror(motion: Motion, *, lateral_axis: str = "x") -> Motion:
    """The motion reflected through the body's sagittal plane (left and right exchanged).

    Parameters
    ----------
    motion : Motion
        T frames of D channels; each sided joint needs a counterpart with
        the same channels (:func:`mirror_pairs`).
    lateral_axis : {"x", "y", "z"}
        The world axis the reflection negates (``x`` for CMU: the left bones
        point to +x); it must not be ``motion.up_axis``.

    Returns
    -------
    Motion
        T frames of the same D channels in the same order: each sided joint's
        channels come from its counterpart; rotations about the two axes other
        than ``lateral_axis`` and the translation along it are negated, for
        every joint. Rotation orders are kept (the pairs share theirs), and
        the source says ``mirrored``.

    Raises
    ------
    SpecError
        A bad ``lateral_axis``, or sides that do not carry the same channels.
    """
    if lateral_axis not in ("x", "y", "z") or lateral_axis == motion.up_axis:
        raise SpecError(
            f"lateral_axis must be a horizontal world axis ('x', 'y' or 'z', not the up axis "
            f"{motion.up_axis!r}), got {lateral_axis!r}"
        )
    pairs = mirror_pairs(motion.channels)
    for joint, other in pairs.items():
        a, b = motion.rotation_orders.get(joint), motion.rotation_orders.get(other)
        if a != b:
            raise SpecError(
                f"{motion.source}: {joint} rotates in order {a!r} but its mirror {other} in "
                f"{b!r}; mirroring needs the same order on both sides"
            )
    where = {c: i for i, c in enumerate(motion.channels)}
    source = np.empty(len(motion.channels), dtype=np.intp)
    sign = np.ones(len(motion.channels))
    for i, c in enumerate(motion.channels):
        joint, axis = split_channel(c)
        source[i] = where[f"{pairs[joint]}.{axis}"]
        # M R M for M = diag(-1, 1, 1) about the lateral axis: the other two rotations flip.
        flips = axis[0] == "r" and axis[1] != lateral_axis
        if flips or axis == f"t{lateral_axis}":
            sign[i] = -1.0
    frames: FloatArray = motion.frames[:, source] * sign
    return motion.replace(frames=frames, source=f"{motion.source} (mirrored)")


def _check_factor(factor: float) -> float:
    lo, hi = SPEED_RANGE
    if isinstance(factor, bool) or not isinstance(factor, int | float):
        raise SpecError(f"speed factor must be a number, got {factor!r}")
    if not (np.isfinite(factor) and lo <= factor <= hi):
        raise SpecError(
            f"speed factor must be in [{lo}, {hi}] (1.25: a quarter faster), got {factor!r}"
        )
    return float(factor)


def change_speed(motion: Motion, factor: float) -> Motion:
    """The motion played ``factor`` times as fast, at its own frame rate.

    Parameters
    ----------
    motion : Motion
        T frames at ``frame_rate``.
    factor : float
        Speed-up, in :data:`SPEED_RANGE` (0.8: slower, 1.25: faster).

    Returns
    -------
    Motion
        ``floor((T - 1) / factor) + 1`` frames at ``motion.frame_rate``
        (:func:`~motiond.models.resample.resample` from ``factor *
        frame_rate``); rotation channels are unwrapped in time, so they may
        leave [-180, 180]. Factor 1 returns the frames unchanged.
    """
    factor = _check_factor(factor)
    if factor == 1.0 or motion.n_frames == 0:
        return motion
    frames = np.array(motion.frames)
    rotation = [i for i, c in enumerate(motion.channels) if split_channel(c)[1][0] == "r"]
    if rotation:
        frames[:, rotation] = np.unwrap(frames[:, rotation], period=360.0, axis=0)
    rate = motion.frame_rate
    out = resample(frames, rate * factor, rate)
    return motion.replace(frames=out, source=f"{motion.source} (x{factor:g} speed)")
