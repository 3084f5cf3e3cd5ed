"""The preprocessing spec: from raw mocap channels to the pose vectors a model sees.

A :class:`Preprocessor` is fitted on training motions and then serialised into
the model bundle (:meth:`Preprocessor.to_dict`), so the daemon applies exactly
what training applied. Its steps, in order:

1. **Channel selection.** By default the paper's 50 DOFs: every channel except
   those of the hand, finger, thumb and toe joints (CMU's 62 values -> 50).
2. **Root handling** (``root="velocity"``, the default), so that recognition
   does not depend on where the person stands or which way they face. The root
   rotation matrix is split into heading (about the vertical axis) and two tilt
   angles (:func:`motiond.models.rotation.split_heading`); heading is dropped and
   its rate kept; the horizontal root translation becomes a velocity expressed
   in the body's heading frame; the vertical translation is kept. The six root
   channels become ``root.t<up>, root.v<u>_h, root.v<v>_h, root.yaw_rate,
   root.r<a>_h, root.r<b>_h`` (for CMU: ``root.ty, root.vz_h, root.vx_h,
   root.yaw_rate, root.rx_h, root.rz_h``). ``root="drop"`` keeps only the
   height and the two tilts; ``root="raw"`` keeps the root channels untouched.
   Velocities are backward differences in units per second, zero at a stream's
   first frame.
3. **Angle continuity.** Every rotation channel is unwrapped in time (no jumps
   at +-180 deg): each frame is moved by a multiple of 360 deg to within 180 deg
   of the previous one.
4. **Resampling** to ``target_rate`` (anti-aliased, any rate to any rate:
   :mod:`motiond.models.resample`).
5. **Centring and scaling.** The per-channel mean of the training frames is
   subtracted (the paper's step 1); ``scale="std"`` also divides by the
   per-channel standard deviation.

Every step is an ``update`` over a chunk of frames with a little carried state,
so the batch transform (what training runs) is literally the streaming one,
:class:`PreprocessStream` (:meth:`Preprocessor.stream`), fed all frames at
once. The daemon, and ``motiond evaluate`` through the daemon's own
``Pipeline``, run the many-stream form of the same steps,
:class:`~motiond.models.multistream.MultiStreamPreprocessor`, which the tests
check against one :class:`PreprocessStream` per stream.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Literal

import numpy as np

from motiond.errors import NotFittedError, SpecError
from motiond.models.motion import Motion, split_channel
from motiond.models.resample import StreamResampler
from motiond.models.rotation import (
    HEADING_SEQUENCES,
    euler_to_matrix,
    horizontal_axes,
    rotate_about_up,
    split_heading,
)
from motiond.types import FloatArray

SPEC_VERSION = 1
#: Joints left out by default: the paper's 50 DOFs of CMU data.
DEFAULT_EXCLUDED_JOINTS = (
    "rhand",
    "rfingers",
    "rthumb",
    "lhand",
    "lfingers",
    "lthumb",
    "rtoes",
    "ltoes",
)
ROOT_MODES = ("velocity", "drop", "raw")
SCALE_MODES = (None, "std")
RootMode = Literal["velocity", "drop", "raw"]
ScaleMode = Literal["std"] | None


def wrap_correction(step: FloatArray) -> FloatArray:
    """Multiples of 360 that bring each angle step to within 180 deg (step 3).

    Parameters
    ----------
    step : (...) float array
        Differences of consecutive angles, in degrees.

    Returns
    -------
    (...) float array
        ``-360 * round(step / 360)``: adding it to ``step`` leaves a step in
        [-180, 180].
    """
    correction: FloatArray = -360.0 * np.round(step / 360.0)
    return correction


def is_rotation(name: str) -> bool:
    """Whether channel ``name`` (``joint.axis``) is a rotation (``rx``, ``ry``, ``rz``)."""
    return split_channel(name)[1] in ("rx", "ry", "rz")


class _FeatureState:
    """Carried state of steps 2-3 for one stream: previous frame and unwrap offsets."""

    def __init__(self) -> None:
        self.prev_horizontal: FloatArray | None = None
        self.prev_heading: float | None = None
        self.prev_angles: FloatArray | None = None
        self.offsets: FloatArray | None = None


class Preprocessor:
    """Fitted preprocessing from raw channels to model features.

    Parameters
    ----------
    target_rate : float or None
        Frame rate of the features in Hz (the paper: 40). None keeps the
        training motions' rate (which must then be shared by all of them).
    root : {"velocity", "drop", "raw"}
        How the root joint is handled (see the module docstring).
    exclude_joints : sequence of str
        Joints whose channels are dropped (default: hands, fingers, thumbs,
        toes). Ignored when ``channels`` is given.
    channels : sequence of str or None
        Explicit non-root channels to keep, in this order.
    root_joint : str
        Name of the root joint in channel names.
    unwrap : bool
        Make rotation channels continuous in time.
    scale : {None, "std"}
        Per-channel scaling after centring.

    Attributes
    ----------
    input_channels_ : tuple of str
        The raw channels the spec reads, in the order it reads them: a frame
        sent to the daemon has exactly these values in this order.
    root_order_ : str or None
        Extrinsic Euler order of the root rotation channels.
    up_axis_ : str
        Vertical axis of the training data.
    rate_ : float
        Frame rate of the features (Hz).
    feature_names_ : tuple of str
        F names of the output columns.
    mean_ : (F,) float array
    scale_ : (F,) float array
    n_frames_fit_ : int
        Feature frames the mean and scale were fitted on.
    """

    def __init__(
        self,
        *,
        target_rate: float | None = 40.0,
        root: RootMode = "velocity",
        exclude_joints: Sequence[str] = DEFAULT_EXCLUDED_JOINTS,
        channels: Sequence[str] | None = None,
        root_joint: str = "root",
        unwrap: bool = True,
        scale: ScaleMode = None,
    ) -> None:
        self.target_rate = target_rate
        self.root = root
        self.exclude_joints = tuple(exclude_joints)
        self.channels = None if channels is None else tuple(channels)
        self.root_joint = root_joint
        self.unwrap = unwrap
        self.scale = scale

    # ------------------------------------------------------------------ parameters
    def get_params(self) -> dict[str, Any]:
        """Constructor parameters, JSON-ready."""
        return {
            "target_rate": self.target_rate,
            "root": self.root,
            "exclude_joints": list(self.exclude_joints),
            "channels": None if self.channels is None else list(self.channels),
            "root_joint": self.root_joint,
            "unwrap": self.unwrap,
            "scale": self.scale,
        }

    def _check_params(self) -> None:
        if self.root not in ROOT_MODES:
            raise SpecError(f"root must be one of {ROOT_MODES}, got {self.root!r}")
        if self.scale not in SCALE_MODES:
            raise SpecError(f"scale must be one of {SCALE_MODES}, got {self.scale!r}")
        if self.target_rate is not None and not (
            np.isfinite(self.target_rate) and self.target_rate > 0
        ):
            raise SpecError(
                f"target_rate must be a positive rate in Hz or None, got {self.target_rate!r}"
            )

    # ------------------------------------------------------------------ layout
    def _root_channels(self, motion: Motion) -> tuple[list[str], str | None]:
        """Root channels in the order the root step reads them, and the root's Euler order."""
        r = self.root_joint
        if self.root == "raw":
            return [c for c in motion.channels if split_channel(c)[0] == r], None
        order = motion.rotation_orders.get(r)
        if order is None or sorted(order) != ["x", "y", "z"]:
            raise SpecError(
                f"{motion.source}: root={self.root!r} needs the root joint {r!r} with three "
                f"rotation channels and a known rotation order (got {order!r}); "
                "pass root='raw' for data without a free root"
            )
        names = [f"{r}.tx", f"{r}.ty", f"{r}.tz"] + [f"{r}.r{a}" for a in order]
        motion.index(names)  # raises, naming what is missing
        return names, order

    def _layout(self, motion: Motion) -> tuple[tuple[str, ...], str | None]:
        root_names, order = self._root_channels(motion)
        if self.channels is not None:
            motion.index(self.channels)
            rest = [c for c in self.channels if c not in root_names]
        else:
            excluded = set(self.exclude_joints) | {self.root_joint}
            rest = [c for c in motion.channels if split_channel(c)[0] not in excluded]
        return tuple(root_names + rest), order

    def _feature_names(self, input_channels: Sequence[str], up: str) -> tuple[str, ...]:
        if self.root == "raw":
            return tuple(input_channels)
        rest = list(input_channels[self.n_root_inputs :])
        r, (u, v) = self.root_joint, horizontal_axes(up)
        sequence = HEADING_SEQUENCES[up].lower()
        a, b = sequence[1], sequence[2]
        names = [f"{r}.t{up}"]
        if self.root == "velocity":
            names += [f"{r}.v{u}_h", f"{r}.v{v}_h", f"{r}.yaw_rate"]
        names += [f"{r}.r{a}_h", f"{r}.r{b}_h"]
        return tuple(names + rest)

    @property
    def n_root_inputs(self) -> int:
        """Leading input channels that the root step reads (0 for ``root="raw"``)."""
        return 0 if self.root == "raw" else 6

    # ------------------------------------------------------------------ fitting
    def fit(self, motions: Motion | Iterable[Motion]) -> Preprocessor:
        """Learn the channel layout, mean and scale from training motions.

        Parameters
        ----------
        motions : Motion or iterable of Motion
            All must carry the channels the spec needs, with the same root
            rotation order and up axis.
        """
        self._check_params()
        motions = [motions] if isinstance(motions, Motion) else list(motions)
        if not motions:
            raise SpecError("fit needs at least one motion; got none")
        first = motions[0]
        layout, order = self._layout(first)
        for m in motions[1:]:
            m.index(layout)
            if self.root != "raw" and m.rotation_orders.get(self.root_joint) != order:
                raise SpecError(
                    f"{m.source}: root rotation order {m.rotation_orders.get(self.root_joint)!r} "
                    f"differs from {order!r} of {first.source}; convert the data to one convention"
                )
            if m.up_axis != first.up_axis:
                raise SpecError(f"{m.source}: up axis {m.up_axis!r} differs from {first.up_axis!r}")
        rate = self.target_rate
        if rate is None:
            rates = {m.frame_rate for m in motions}
            if len(rates) != 1:
                raise SpecError(
                    f"training motions have frame rates {sorted(rates)}; "
                    "set target_rate to resample them"
                )
            rate = rates.pop()
        self.input_channels_ = layout
        self.root_order_ = order
        self.up_axis_ = first.up_axis
        self.rate_ = float(rate)
        self.feature_names_ = self._feature_names(layout, first.up_axis)
        width = len(self.feature_names_)
        self.mean_ = np.zeros(width)
        self.scale_ = np.ones(width)
        raw = np.concatenate([self.features(m) for m in motions])
        self.mean_ = raw.mean(axis=0)
        if self.scale == "std":
            std = raw.std(axis=0)
            # A constant channel carries nothing; leave it unscaled rather than divide by ~0.
            self.scale_ = np.where(std > 1e-8, std, 1.0)
        self.n_frames_fit_ = int(raw.shape[0])
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "mean_"):
            raise NotFittedError("this Preprocessor is not fitted yet; call fit(motions) first")

    # ------------------------------------------------------------------ applying
    def stream(self, frame_rate: float) -> PreprocessStream:
        """A streaming preprocessor for one stream of raw frames at ``frame_rate`` Hz."""
        self._check_fitted()
        return PreprocessStream(self, frame_rate)

    def inputs(self, motion: Motion) -> FloatArray:
        """The (T, D_in) raw columns the spec reads, in ``input_channels_`` order."""
        self._check_fitted()
        order = motion.rotation_orders.get(self.root_joint)
        if self.root != "raw" and order != self.root_order_:
            raise SpecError(
                f"{motion.source}: root rotation order {order!r} "
                f"differs from the spec's {self.root_order_!r}"
            )
        if motion.up_axis != self.up_axis_:
            raise SpecError(
                f"{motion.source}: up axis {motion.up_axis!r}, the spec expects {self.up_axis_!r}"
            )
        columns: FloatArray = motion.frames[:, motion.index(self.input_channels_)]
        return columns

    def features(self, motion: Motion) -> FloatArray:
        """Steps 1-4 (no centring or scaling): (T', F) features at ``rate_``."""
        x = self.inputs(motion)
        stream = PreprocessStream(self, motion.frame_rate, normalize=False)
        return np.concatenate([stream.update(x), stream.flush()])

    def transform(self, motion: Motion) -> FloatArray:
        """All steps: (T', F) centred (and scaled) features at ``rate_`` Hz."""
        return (self.features(motion) - self.mean_) / self.scale_

    def fit_transform(self, motions: Motion | Iterable[Motion]) -> list[FloatArray]:
        """Fit, then transform each motion."""
        motions = [motions] if isinstance(motions, Motion) else list(motions)
        self.fit(motions)
        return [self.transform(m) for m in motions]

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready description of the fitted spec (see :meth:`from_dict`)."""
        self._check_fitted()
        return {
            "version": SPEC_VERSION,
            "params": self.get_params(),
            "input_channels": list(self.input_channels_),
            "root_order": self.root_order_,
            "up_axis": self.up_axis_,
            "rate": self.rate_,
            "feature_names": list(self.feature_names_),
            "mean": [float(v) for v in self.mean_],
            "scale": [float(v) for v in self.scale_],
            "n_frames_fit": self.n_frames_fit_,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Preprocessor:
        """Rebuild a fitted spec written by :meth:`to_dict`.

        Raises
        ------
        SpecError
            On an unknown version, missing keys, or inconsistent lengths.
        """
        if data.get("version") != SPEC_VERSION:
            raise SpecError(
                f"preprocessing spec version {data.get('version')!r} is not supported "
                f"(this motiond reads version {SPEC_VERSION}); retrain or upgrade motiond"
            )
        try:
            spec = cls(**data["params"])
            spec._check_params()
            spec.input_channels_ = tuple(data["input_channels"])
            spec.root_order_ = data["root_order"]
            spec.up_axis_ = data["up_axis"]
            spec.rate_ = float(data["rate"])
            spec.feature_names_ = tuple(data["feature_names"])
            spec.mean_ = np.asarray(data["mean"], dtype=np.float64)
            spec.scale_ = np.asarray(data["scale"], dtype=np.float64)
            spec.n_frames_fit_ = int(data["n_frames_fit"])
        except (KeyError, TypeError) as exc:
            raise SpecError(f"preprocessing spec is missing or mistypes a field: {exc}") from exc
        expected = spec._feature_names(spec.input_channels_, spec.up_axis_)
        shape = (len(expected),)
        if (
            expected != spec.feature_names_
            or spec.mean_.shape != shape
            or spec.scale_.shape != shape
        ):
            raise SpecError(
                f"preprocessing spec is inconsistent: {len(spec.input_channels_)} input channels "
                f"give {len(expected)} features, but it lists {len(spec.feature_names_)} names, "
                f"{spec.mean_.size} means and {spec.scale_.size} scales"
            )
        return spec


class PreprocessStream:
    """One stream through a fitted :class:`Preprocessor`, chunk by chunk.

    ``update`` takes raw frames in ``spec.input_channels_`` order and returns
    the feature frames that are complete; ``flush`` ends the stream. Feeding a
    whole motion at once and flushing is exactly ``spec.transform``.

    Parameters
    ----------
    spec : Preprocessor
        Fitted spec.
    frame_rate : float
        Rate of the incoming raw frames in Hz (resampled to ``spec.rate_``).
    normalize : bool
        Apply the fitted mean and scale (step 5).
    """

    def __init__(self, spec: Preprocessor, frame_rate: float, *, normalize: bool = True) -> None:
        self.spec = spec
        self.frame_rate = float(frame_rate)
        self.normalize = normalize
        n_in = len(spec.input_channels_)
        n_root = spec.n_root_inputs
        rotation = [i for i, c in enumerate(spec.input_channels_) if i >= n_root and is_rotation(c)]
        self._n_root = n_root
        self._n_in = n_in
        self._rotation_cols = np.array(rotation, dtype=np.intp)
        self._resampler = StreamResampler(self.frame_rate, spec.rate_, len(spec.feature_names_))
        self._state = _FeatureState()

    @property
    def latency_frames(self) -> int:
        """Input frames a feature frame waits for before it is complete."""
        return int(self._resampler.half_width_)

    def reset(self) -> None:
        """Start over, as if no frame had been seen (a gap in the stream)."""
        self._resampler.reset()
        self._state = _FeatureState()

    def _root_features(self, root: FloatArray) -> FloatArray:
        """Step 2 on (K, 6) root columns [tx, ty, tz, r..., r..., r...]."""
        spec, st = self.spec, self._state
        assert spec.root_order_ is not None
        up = spec.up_axis_
        u, v = horizontal_axes(up)
        axis = {"x": 0, "y": 1, "z": 2}
        heading, tilt = split_heading(euler_to_matrix(root[:, 3:6], spec.root_order_), up)
        height = root[:, axis[up]]
        if spec.root == "drop":
            return np.column_stack([height, tilt])
        horizontal = root[:, [axis[u], axis[v]]]
        prev_h = horizontal[:1] if st.prev_horizontal is None else st.prev_horizontal
        prev_heading = heading[0] if st.prev_heading is None else st.prev_heading
        velocity = np.diff(horizontal, axis=0, prepend=prev_h) * self.frame_rate
        velocity = rotate_about_up(velocity, -heading, up)
        turn = np.diff(heading, prepend=prev_heading)
        yaw_rate = (turn + wrap_correction(turn)) * self.frame_rate
        st.prev_horizontal = horizontal[-1:].copy()
        st.prev_heading = float(heading[-1])
        return np.column_stack([height, velocity, yaw_rate, tilt])

    def _unwrap(self, angles: FloatArray) -> FloatArray:
        """Step 3 on (K, A) angle columns, carrying offsets across chunks."""
        st = self._state
        prev = angles[:1] if st.prev_angles is None else st.prev_angles
        offsets = np.zeros(angles.shape[1]) if st.offsets is None else st.offsets
        correction = np.cumsum(wrap_correction(np.diff(angles, axis=0, prepend=prev)), axis=0)
        out: FloatArray = angles + offsets + correction
        st.prev_angles = angles[-1:].copy()
        st.offsets = offsets + correction[-1]
        return out

    def _features(self, raw: FloatArray) -> FloatArray:
        spec = self.spec
        out = raw.copy() if spec.root == "raw" else None
        if out is None:
            root = self._root_features(raw[:, :6])
            out = np.column_stack([root, raw[:, self._n_root :]])
            tilt = np.arange(root.shape[1] - 2, root.shape[1])
            cols = np.concatenate([tilt, self._rotation_cols - self._n_root + root.shape[1]])
        else:
            cols = self._rotation_cols
        if spec.unwrap and cols.size:
            out[:, cols] = self._unwrap(out[:, cols])
        return out

    def update(self, frames: FloatArray) -> FloatArray:
        """Feed (K, D_in) raw frames; return (K', F) completed feature frames.

        Raises
        ------
        SpecError
            If the frames are not (K, D_in) with D_in = len(input_channels_).
        """
        raw = np.asarray(frames, dtype=np.float64)
        if raw.ndim == 1:
            raw = raw[None, :]
        if raw.ndim != 2 or raw.shape[1] != self._n_in:
            raise SpecError(
                f"expected frames of {self._n_in} values (the spec's input channels), "
                f"got an array of shape {raw.shape}"
            )
        if raw.shape[0] == 0:
            return np.empty((0, len(self.spec.feature_names_)))
        return self._finish(self._resampler.update(self._features(raw)))

    def flush(self) -> FloatArray:
        """End of stream: the remaining (K', F) feature frames."""
        return self._finish(self._resampler.flush())

    def _finish(self, features: FloatArray) -> FloatArray:
        if not self.normalize:
            return features
        out: FloatArray = (features - self.spec.mean_) / self.spec.scale_
        return out
