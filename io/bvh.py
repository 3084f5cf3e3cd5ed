"""Biovision BVH motions: read any BVH, write one that reads back exactly.

Channel naming: ``Xposition`` of joint ``Hips`` is ``Hips.tx``,
``Zrotation`` is ``Hips.rz``. The order of a joint's rotation channels is
the order of the matrix product: ``Zrotation Xrotation Yrotation`` means
``R = Rz @ Rx @ Ry``, so the rotations are applied to a vector in the order
y, x, z and ``rotation_orders["Hips"] == "yxz"`` (the channels reversed).

:func:`write_bvh` writes the channel values as they are. For a motion read
from an AMC file those are the AMC's values: the per-bone ``axis`` frames of
the ASF are **not** folded in, so another program that animates the BVH
will not pose the skeleton exactly as an Acclaim viewer does. The file
exists to carry the channels (names, orders, values) losslessly.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from motiond.errors import MocapFormatError, SpecError
from motiond.io._textio import ROTATION_AXES, parse_float, read_lines
from motiond.io.asfamc import Skeleton
from motiond.models.motion import Motion, split_channel

__all__ = ["BvhHierarchy", "BvhJoint", "read_bvh", "read_bvh_full", "write_bvh"]

_CHANNEL_AXIS = {
    "xposition": "tx",
    "yposition": "ty",
    "zposition": "tz",
    "xrotation": "rx",
    "yrotation": "ry",
    "zrotation": "rz",
}
_AXIS_CHANNEL = {
    "tx": "Xposition",
    "ty": "Yposition",
    "tz": "Zposition",
    "rx": "Xrotation",
    "ry": "Yrotation",
    "rz": "Zrotation",
}
_FRAMES = re.compile(r"frames\s*:\s*(\S+)", re.IGNORECASE)
_FRAME_TIME = re.compile(r"frame\s+time\s*:\s*(\S+)", re.IGNORECASE)

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class BvhJoint:
    """One ROOT or JOINT of a BVH hierarchy.

    Parameters
    ----------
    name : str
        Joint name.
    parent : str or None
        Parent joint; None for a ROOT.
    offset : (3,) tuple of float
        OFFSET from the parent joint.
    channels : tuple of str
        The joint's channels in file order, as axes (``"tx"``, ``"rz"``, ...).
    end_sites : tuple of (3,) tuples
        OFFSETs of the joint's End Site blocks (usually none or one).
    """

    name: str
    parent: str | None
    offset: Vec3
    channels: tuple[str, ...]
    end_sites: tuple[Vec3, ...] = ()


@dataclass(frozen=True)
class BvhHierarchy:
    """The HIERARCHY section: joints in file (depth-first) order."""

    joints: tuple[BvhJoint, ...]

    @property
    def parents(self) -> dict[str, str | None]:
        """Joint -> parent (None for roots)."""
        return {j.name: j.parent for j in self.joints}

    @property
    def offsets(self) -> dict[str, Vec3]:
        """Joint -> OFFSET."""
        return {j.name: j.offset for j in self.joints}


class _Tokens:
    """The HIERARCHY section as (token, line) pairs, read front to back."""

    def __init__(self, path: Path, pairs: list[tuple[str, int]], end_line: int) -> None:
        self.path = path
        self.pairs = pairs
        self.pos = 0
        self.end_line = end_line

    def peek(self) -> str | None:
        return self.pairs[self.pos][0] if self.pos < len(self.pairs) else None

    def line(self) -> int:
        return self.pairs[self.pos][1] if self.pos < len(self.pairs) else self.end_line

    def take(self, expected: str) -> str:
        if self.pos >= len(self.pairs):
            raise MocapFormatError(
                self.path, self.end_line, f"expected {expected}, got the end of the hierarchy"
            )
        token = self.pairs[self.pos][0]
        self.pos += 1
        return token

    def expect(self, word: str) -> None:
        line = self.line()
        token = self.take(repr(word))
        if token.upper() != word.upper():
            raise MocapFormatError(self.path, line, f"expected {word!r}, got {token!r}")

    def vec3(self, what: str) -> Vec3:
        line = self.line()
        x, y, z = (parse_float(self.path, line, self.take(f"{what} value"), what) for _ in range(3))
        return (x, y, z)


def _parse_joint(tokens: _Tokens, parent: str | None, joints: list[BvhJoint]) -> None:
    """Parse ``name { OFFSET .. CHANNELS .. (JOINT ..)* (End Site {..})* }`` after ROOT/JOINT."""
    name_line = tokens.line()
    name = tokens.take("a joint name")
    if name in ("{", "}"):
        raise MocapFormatError(tokens.path, name_line, f"expected a joint name, got {name!r}")
    if any(j.name == name for j in joints):
        raise MocapFormatError(
            tokens.path, name_line, f"joint name {name!r} is used twice; joint names must be unique"
        )
    tokens.expect("{")
    offset: Vec3 | None = None
    channels: tuple[str, ...] | None = None
    end_sites: list[Vec3] = []
    index = len(joints)
    joints.append(BvhJoint(name, parent, (0.0, 0.0, 0.0), ()))  # placeholder keeps DFS order
    while True:
        line = tokens.line()
        word = tokens.take("OFFSET, CHANNELS, JOINT, End Site or '}'")
        key = word.upper()
        if key == "}":
            break
        if key == "OFFSET":
            offset = tokens.vec3("OFFSET")
        elif key == "CHANNELS":
            count = tokens.take("a channel count")
            if not (count.isascii() and count.isdigit()):
                raise MocapFormatError(
                    tokens.path, line, f"CHANNELS needs a count, then names; got {count!r}"
                )
            axes = []
            for _ in range(int(count)):
                ch_line = tokens.line()
                channel = tokens.take("a channel name")
                axis = _CHANNEL_AXIS.get(channel.lower())
                if axis is None:
                    raise MocapFormatError(
                        tokens.path,
                        ch_line,
                        f"unknown channel {channel!r} of joint {name!r}: expected one of "
                        f"{', '.join(_AXIS_CHANNEL.values())} ({count} channels declared)",
                    )
                if axis in axes:
                    raise MocapFormatError(
                        tokens.path, ch_line, f"channel {channel} appears twice in joint {name!r}"
                    )
                axes.append(axis)
            channels = tuple(axes)
        elif key == "JOINT":
            _parse_joint(tokens, name, joints)
        elif key == "END":
            tokens.expect("Site")
            tokens.expect("{")
            tokens.expect("OFFSET")
            end_sites.append(tokens.vec3("End Site OFFSET"))
            tokens.expect("}")
        else:
            raise MocapFormatError(
                tokens.path,
                line,
                f"expected OFFSET, CHANNELS, JOINT, End Site or '}}' in joint {name!r}, "
                f"got {word!r}",
            )
    if offset is None:
        raise MocapFormatError(tokens.path, name_line, f"joint {name!r} has no OFFSET")
    joints[index] = BvhJoint(name, parent, offset, channels or (), tuple(end_sites))


def _parse_motion(
    path: Path, lines: list[str], start: int, n_columns: int
) -> tuple[NDArray[np.float64], float]:
    """Frames and frame time of the MOTION section, whose keyword is on line ``start``."""
    rest = [(i + 1, lines[i].strip()) for i in range(start, len(lines)) if lines[i].strip()]
    if len(rest) < 2:
        raise MocapFormatError(
            path, None, "the MOTION section needs 'Frames: N' and 'Frame Time: SECONDS' lines"
        )
    (frames_line, frames_text), (time_line, time_text) = rest[0], rest[1]
    m = _FRAMES.fullmatch(frames_text)
    if not m or not (m.group(1).isascii() and m.group(1).isdigit()):
        raise MocapFormatError(path, frames_line, f"expected 'Frames: N', got {frames_text!r}")
    n_frames = int(m.group(1))
    m = _FRAME_TIME.fullmatch(time_text)
    if not m:
        raise MocapFormatError(
            path, time_line, f"expected 'Frame Time: SECONDS', got {time_text!r}"
        )
    frame_time = parse_float(path, time_line, m.group(1), "Frame Time")
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise MocapFormatError(
            path, time_line, f"Frame Time must be a positive number of seconds, got {m.group(1)}"
        )
    rows = rest[2:]
    if len(rows) != n_frames:
        line = rows[n_frames][0] if len(rows) > n_frames else (rows[-1][0] if rows else time_line)
        raise MocapFormatError(
            path,
            line,
            f"'Frames: {n_frames}' (line {frames_line}) but {len(rows)} frame lines follow; "
            "fix the count or the data",
        )
    values: list[str] = []
    for line_no, text in rows:
        tokens = text.split()
        if len(tokens) != n_columns:
            raise MocapFormatError(
                path,
                line_no,
                f"expected {n_columns} values (one per channel of the hierarchy), "
                f"got {len(tokens)}",
            )
        values.extend(tokens)
    try:
        flat = list(map(float, values))
    except ValueError:
        for k, token in enumerate(values):
            line_no = rows[k // n_columns][0]
            parse_float(path, line_no, token, f"value {k % n_columns + 1} of the frame")
        raise
    return np.array(flat, dtype=np.float64).reshape(n_frames, n_columns), frame_time


def read_bvh_full(path: str | Path) -> tuple[BvhHierarchy, Motion]:
    """Read a BVH file: its hierarchy and its motion.

    Parameters
    ----------
    path : str or Path
        The ``.bvh`` file.

    Returns
    -------
    hierarchy : BvhHierarchy
        Joints with parents, offsets and channels, in file order.
    motion : Motion
        ``frames`` (T, D) float array, channels ``joint.axis`` in file
        order, ``frame_rate = 1 / Frame Time``, ``rotation_orders`` from the
        reversed rotation channels of each joint.

    Raises
    ------
    MocapFormatError
        With the offending line, if the file does not follow the format.
    """
    path = Path(path)
    lines = read_lines(path)
    pairs: list[tuple[str, int]] = []
    motion_at: int | None = None
    for i, raw in enumerate(lines):
        words = raw.replace("{", " { ").replace("}", " } ").split()
        if words and words[0].upper() == "MOTION":
            motion_at = i
            break
        pairs.extend((w, i + 1) for w in words)
    if motion_at is None:
        raise MocapFormatError(path, None, "no MOTION line; a BVH has HIERARCHY, then MOTION")
    tokens = _Tokens(path, pairs, motion_at + 1)
    tokens.expect("HIERARCHY")
    joints: list[BvhJoint] = []
    while tokens.peek() is not None:
        line = tokens.line()
        word = tokens.take("ROOT")
        if word.upper() != "ROOT":
            raise MocapFormatError(path, line, f"expected ROOT, got {word!r}")
        _parse_joint(tokens, None, joints)
    if not joints:
        raise MocapFormatError(path, motion_at + 1, "the HIERARCHY has no ROOT")
    channels = [f"{j.name}.{a}" for j in joints for a in j.channels]
    frames, frame_time = _parse_motion(path, lines, motion_at + 1, len(channels))
    orders = {
        j.name: "".join(a[1] for a in reversed(j.channels) if a in ROTATION_AXES)
        for j in joints
        if any(a in ROTATION_AXES for a in j.channels)
    }
    motion = Motion(
        frames=frames,
        channels=tuple(channels),
        frame_rate=1.0 / frame_time,
        source=str(path),
        rotation_orders=orders,
    )
    return BvhHierarchy(tuple(joints)), motion


def read_bvh(path: str | Path) -> Motion:
    """Read the motion of a BVH file (see :func:`read_bvh_full`)."""
    return read_bvh_full(path)[1]


def _joint_channels(motion: Motion) -> dict[str, list[tuple[str, int]]]:
    """Joint -> [(axis, column)] in BVH channel order: translations, then rotations.

    Rotations are written reversed from ``motion.rotation_orders`` so that
    reading the file back gives the same orders.
    """
    grouped: dict[str, dict[str, int]] = {}
    for col, name in enumerate(motion.channels):
        joint, axis = split_channel(name)
        if axis == "l":
            raise SpecError(
                f"{motion.source}: channel {name!r} is a bone length, which BVH cannot hold; "
                "drop the '.l' channels first (motion.select(...))"
            )
        grouped.setdefault(joint, {})[axis] = col
    out: dict[str, list[tuple[str, int]]] = {}
    for joint, axes in grouped.items():
        rot = [a for a in axes if a in ROTATION_AXES]
        order = motion.rotation_orders.get(joint)
        if order is None:
            if len(rot) > 1:
                raise SpecError(
                    f"{motion.source}: joint {joint!r} has rotation channels {rot} but no entry in "
                    "rotation_orders; give the motion rotation_orders={joint: 'xyz', ...}"
                )
            order = "".join(a[1] for a in rot)
        if sorted(order) != sorted(a[1] for a in rot):
            raise SpecError(
                f"{motion.source}: rotation_orders[{joint!r}] is {order!r} but the joint's "
                f"rotation channels are {rot}; the order must name each of them once"
            )
        trans = [(a, c) for a, c in axes.items() if a not in ROTATION_AXES]
        out[joint] = trans + [(f"r{a}", axes[f"r{a}"]) for a in reversed(order)]
    return out


def _check_name(name: str, source: str) -> None:
    if not name or any(c.isspace() for c in name) or "{" in name or "}" in name:
        raise SpecError(
            f"{source}: joint name {name!r} cannot be written to BVH (no spaces or braces allowed)"
        )


def _fmt(values: tuple[float, ...] | list[float]) -> str:
    return " ".join(repr(float(v)) for v in values)


def write_bvh(path: str | Path, motion: Motion, skeleton: Skeleton | None = None) -> None:
    """Write a motion as BVH so that :func:`read_bvh` gives it back.

    Parameters
    ----------
    path : str or Path
        Where to write.
    motion : Motion
        ``frames`` (T, D) float array; every channel must be a translation or
        rotation (no ``.l``), and every joint with several rotation channels
        needs an entry in ``rotation_orders``.
    skeleton : Skeleton, optional
        An ASF skeleton: the BVH then has its hierarchy, with each joint's
        OFFSET the parent bone's ``direction * length`` (ASF length units),
        the root's OFFSET its ``position``, End Sites at the end of leaf
        bones, and bones without channels as joints with ``CHANNELS 0``.
        Without one, every joint is a child of the root (the joint named
        ``root``, else the first joint) with zero offsets.

    Notes
    -----
    Values are written with ``repr``, so floats read back bit for bit; the
    frame rate is written as ``Frame Time: 1/frame_rate`` and reads back
    within rounding (about 1e-16 relative). Channel values are the motion's
    values as they are (for AMC data: the AMC's values; the ASF ``axis``
    frames are not folded in). The read-back lists channels joint by joint
    in hierarchy order, which need not be the motion's column order.

    Raises
    ------
    SpecError
        If the motion cannot be expressed in BVH (see ``motion`` above), or
        has joints that ``skeleton`` lacks.
    """
    per_joint = _joint_channels(motion)
    for joint in per_joint:
        _check_name(joint, motion.source)
    # (name, parent, offset, end-site offset or None), depth-first.
    layout: list[tuple[str, str | None, Vec3, Vec3 | None]] = []
    if skeleton is not None:
        known = {"root"} | {b.name for b in skeleton.bones}
        extra = sorted(set(per_joint) - known)
        if extra:
            raise SpecError(
                f"{motion.source}: joints {extra} are not bones of skeleton {skeleton.source}; "
                "pass the skeleton the motion was recorded with, or none"
            )
        children = skeleton.children
        bones = {b.name: b for b in skeleton.bones}
        stack: list[tuple[str, str | None]] = [("root", None)]
        while stack:
            name, parent = stack.pop()
            if parent is None:
                offset = skeleton.root.position
            elif parent == "root":
                offset = (0.0, 0.0, 0.0)  # bones hanging off the root start at its position
            else:
                offset = bones[parent].offset
            end = None
            if not children[name]:
                end = bones[name].offset if name in bones else (0.0, 0.0, 0.0)
            layout.append((name, parent, offset, end))
            stack.extend((kid, name) for kid in reversed(children[name]))
    else:
        joints = list(per_joint)
        root = "root" if "root" in per_joint else (joints[0] if joints else "root")
        zero = (0.0, 0.0, 0.0)
        others = [j for j in joints if j != root]
        layout.append((root, None, zero, None if others else zero))
        layout.extend((j, root, zero, zero) for j in others)

    columns: list[int] = []
    out: list[str] = ["HIERARCHY"]
    depth_of: dict[str, int] = {}
    open_depth = 0

    def close_to(depth: int) -> None:
        nonlocal open_depth
        while open_depth > depth:
            open_depth -= 1
            out.append("\t" * open_depth + "}")

    for name, parent, offset, end in layout:
        depth = 0 if parent is None else depth_of[parent] + 1
        close_to(depth)
        depth_of[name] = depth
        pad = "\t" * depth
        out.append(f"{pad}{'ROOT' if parent is None else 'JOINT'} {name}")
        out.append(pad + "{")
        out.append(f"{pad}\tOFFSET {_fmt(offset)}")
        chans = per_joint.get(name, [])
        out.append(
            f"{pad}\tCHANNELS {len(chans)}" + "".join(f" {_AXIS_CHANNEL[a]}" for a, _ in chans)
        )
        columns.extend(c for _, c in chans)
        if end is not None:
            out.extend(
                [f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {_fmt(end)}", f"{pad}\t}}"]
            )
        open_depth = depth + 1
    close_to(0)
    out.append("MOTION")
    out.append(f"Frames: {motion.n_frames}")
    out.append(f"Frame Time: {1.0 / motion.frame_rate!r}")
    data = motion.frames[:, np.array(columns, dtype=np.intp)].tolist()
    out.extend(" ".join(map(repr, row)) for row in data)
    Path(path).write_text("\n".join(out) + "\n", encoding="utf-8")
