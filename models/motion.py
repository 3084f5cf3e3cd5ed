"""The one value every motion reader produces and every later stage consumes."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from motiond.errors import SpecError
from motiond.types import FloatArray, IntArray

#: Channel suffixes: translations, Euler rotations, bone length (Acclaim ``l``).
CHANNEL_AXES = ("tx", "ty", "tz", "rx", "ry", "rz", "l")


def split_channel(name: str) -> tuple[str, str]:
    """Split ``"rfemur.rx"`` into ``("rfemur", "rx")``.

    Raises
    ------
    SpecError
        If the name has no ``joint.axis`` form.
    """
    joint, sep, axis = name.rpartition(".")
    if not sep or not joint or not axis:
        raise SpecError(f"channel name {name!r} is not of the form 'joint.axis' (e.g. 'rfemur.rx')")
    return joint, axis


@dataclass(frozen=True, eq=False)
class Motion:
    """A sampled motion: T frames of D named channels.

    Parameters
    ----------
    frames : (T, D) float array
        One row per frame. Angles are in degrees, translations in the
        source's length unit (see ``length_unit_m``).
    channels : sequence of D str
        ``"joint.axis"`` names, axis one of :data:`CHANNEL_AXES`
        (``"root.tx"``, ``"rfemur.rx"``); unique.
    frame_rate : float
        Frames per second.
    source : str
        Where the frames came from (a path, or a description).
    rotation_orders : mapping joint -> str
        For each joint with rotation channels, the axes in the order the
        rotations are applied to a vector in fixed (extrinsic) axes:
        ``"xyz"`` means ``R = Rz @ Ry @ Rx``. ASF ``axis XYZ`` is ``"xyz"``;
        BVH channels ``Zrotation Xrotation Yrotation`` are ``"yxz"``.
    length_unit_m : float or None
        Metres per length unit of the translation channels, when known.
    up_axis : str
        The vertical axis of the world frame (``"y"`` for CMU and most BVH).
    """

    frames: FloatArray
    channels: tuple[str, ...]
    frame_rate: float
    source: str = "<memory>"
    rotation_orders: Mapping[str, str] = field(default_factory=dict)
    length_unit_m: float | None = None
    up_axis: str = "y"

    def __post_init__(self) -> None:
        frames = np.asarray(self.frames, dtype=np.float64)
        if frames.ndim != 2:
            raise SpecError(
                f"{self.source}: frames must be a (T, D) array, got shape {frames.shape}"
            )
        channels = tuple(self.channels)
        if frames.shape[1] != len(channels):
            raise SpecError(
                f"{self.source}: frames have {frames.shape[1]} columns but {len(channels)} "
                "channel names were given; pass one name per column"
            )
        if len(set(channels)) != len(channels):
            dupes = sorted({c for c in channels if channels.count(c) > 1})
            raise SpecError(f"{self.source}: duplicate channel names {dupes}")
        for name in channels:
            _, axis = split_channel(name)
            if axis not in CHANNEL_AXES:
                raise SpecError(
                    f"{self.source}: channel {name!r} has axis {axis!r}; "
                    f"expected one of {CHANNEL_AXES}"
                )
        if not (np.isfinite(self.frame_rate) and self.frame_rate > 0):
            raise SpecError(
                f"{self.source}: frame_rate must be a positive number, got {self.frame_rate}"
            )
        if self.up_axis not in ("x", "y", "z"):
            raise SpecError(f"{self.source}: up_axis must be 'x', 'y' or 'z', got {self.up_axis!r}")
        frames.setflags(write=False)
        object.__setattr__(self, "frames", frames)
        object.__setattr__(self, "channels", channels)
        object.__setattr__(self, "frame_rate", float(self.frame_rate))
        object.__setattr__(self, "rotation_orders", MappingProxyType(dict(self.rotation_orders)))

    @property
    def n_frames(self) -> int:
        """T, the number of frames."""
        return int(self.frames.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first frame to the last."""
        return (self.n_frames - 1) / self.frame_rate if self.n_frames else 0.0

    def index(self, names: Iterable[str]) -> IntArray:
        """Column indices of ``names``.

        Raises
        ------
        SpecError
            Naming every channel that the motion lacks.
        """
        names = list(names)
        where = {c: i for i, c in enumerate(self.channels)}
        missing = [n for n in names if n not in where]
        if missing:
            raise SpecError(
                f"{self.source}: missing channels {missing}; it has {len(self.channels)} channels "
                f"({', '.join(self.channels[:6])}{', ...' if len(self.channels) > 6 else ''})"
            )
        return np.array([where[n] for n in names], dtype=np.intp)

    def column(self, name: str) -> FloatArray:
        """The (T,) values of one channel."""
        return self.frames[:, int(self.index([name])[0])]

    def select(self, names: Iterable[str]) -> Motion:
        """A motion with only ``names``, in that order.

        A joint's rotation order keeps the axes whose rotation channels are
        kept (a rotation left out is a rotation by 0); a joint left without
        any loses its order.
        """
        names = list(names)
        kept = set(names)
        orders = {}
        for joint, order in self.rotation_orders.items():
            axes = "".join(a for a in order if f"{joint}.r{a}" in kept)
            if axes:
                orders[joint] = axes
        return self.replace(
            frames=self.frames[:, self.index(names)], channels=tuple(names), rotation_orders=orders
        )

    def replace(self, **changes: object) -> Motion:
        """A copy with some fields changed (frames, channels, frame_rate, ...)."""
        fields = {
            "frames": self.frames,
            "channels": self.channels,
            "frame_rate": self.frame_rate,
            "source": self.source,
            "rotation_orders": self.rotation_orders,
            "length_unit_m": self.length_unit_m,
            "up_axis": self.up_axis,
        }
        unknown = set(changes) - set(fields)
        if unknown:
            raise TypeError(f"Motion has no fields {sorted(unknown)}")
        fields.update(changes)
        return Motion(**fields)  # type: ignore[arg-type]

    def __repr__(self) -> str:
        return (
            f"Motion(T={self.n_frames}, D={len(self.channels)}, frame_rate={self.frame_rate:g}, "
            f"source={self.source!r})"
        )
