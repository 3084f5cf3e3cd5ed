"""``motiond train``: labelled mocap in, a recognition bundle out.

Steps (docs/bundle.md describes the result file by file):

1. **Data**: labelled files (:func:`motiond.trainer.labelled.find_labelled`:
   labels tables or one folder per class, from one or several data folders),
   each read at its table's rate.
2. **Preprocessing**: one :class:`~motiond.models.preprocess.Preprocessor`
   fitted on all training motions (50 body DOFs, heading-free root, 40 Hz).
3. **Latent spaces**: ``mode="motiond"`` (the default) fits one GPDM per class
   (:func:`~motiond.trainer.classfit.fit_class_models`); ``mode="paper"``
   fits one GPDM on all classes together, as the paper does.
4. **Projection graph**: :func:`~motiond.trainer.onnx_export.build_projection_graph`.
5. **Prototypes**: every training trial is projected *through the exported
   graph* (the daemon's own path) and cut into windows of ``window_seconds``
   every ``prototype_hop_seconds``, each described by
   :func:`~motiond.models.recognition.window_descriptors`.
6. **Matching**: :class:`~motiond.models.matching.PrototypeMatcher` with
   per-class rejection thresholds calibrated on the training windows.

Modes
-----
``motiond`` (default)
    C latent spaces, one per class; per space the window's four invariants on
    a log scale (scale-free shape) and its latent centroid; z-scored columns.
``paper``
    One shared latent space; the four raw invariants; columns divided by
    their maximum (the paper's Table III). Kept for comparison.
"""

from __future__ import annotations

import copy
import json
import logging
import time
import tomllib
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from motiond import __version__
from motiond.errors import ConfigError, SpecError
from motiond.models.bundle import arrays_to_npz, write_bundle
from motiond.models.decoding import RULES, rule_from_dict
from motiond.models.matching import METRICS, PrototypeMatcher
from motiond.models.motion import Motion
from motiond.models.preprocess import DEFAULT_EXCLUDED_JOINTS, Preprocessor
from motiond.models.projection import load_session, run_projection, run_projection_fit
from motiond.models.recogniser import (
    MANIFEST_KIND,
    PREPROCESS_FILE,
    PROJECTION_FILE,
    PROTOTYPES_FILE,
    Recogniser,
    recogniser_from_files,
)
from motiond.models.recognition import BLOCKS, DescriptorSpec, window_descriptors, window_sums
from motiond.trainer.augment import SPEED_RANGE, change_speed, mirror, mirror_pairs
from motiond.trainer.centres import reduce_centres, reduce_reconstruction
from motiond.trainer.classfit import fit_class_models
from motiond.trainer.crossfit import (
    CROSSFIT_INITS,
    Alignment,
    HeldOutFit,
    crossfit_plan,
    procrustes,
)
from motiond.trainer.gpdm import GPDM, fit_costs
from motiond.trainer.labelled import LabelledFile, load_items
from motiond.trainer.onnx_export import build_projection_graph

__all__ = [
    "AUGMENTATIONS",
    "MODES",
    "TrainConfig",
    "TrainedBundle",
    "format_manifest",
    "train",
    "train_bundle",
]

logger = logging.getLogger("motiond.trainer.train")

MODES = ("motiond", "paper")
#: The augmentations of ``TrainConfig.augment``, in the order they are applied.
AUGMENTATIONS = ("mirror", "speed")
#: The choices of ``TrainConfig.segment_coverage``.
SEGMENT_COVERAGES = ("trial", "subject")
#: Default of ``TrainConfig.projection_centres`` (docs/training.md says why).
PROJECTION_CENTRES = 200
#: Default of ``TrainConfig.fit_centres`` (docs/training.md says why).
FIT_CENTRES = 32
# Most poses the reduced projections are fitted on (an even subsample beyond).
_REDUCE_FIT_POSES = 20_000
# Most poses a held-out fit is aligned to the full model on (crossfit_align).
_ALIGN_POSES = 2_000
SHARED_SPACE = "shared"


@dataclass(frozen=True)
class TrainConfig:
    """Settings of ``motiond train`` (also read from ``--config train.toml``).

    Attributes
    ----------
    mode : str
        ``"motiond"`` (per-class latent spaces) or ``"paper"`` (one shared space).
    rate : float
        Preprocessed frame rate (Hz).
    window_seconds, hop_seconds : float
        Window length and the hop between a stream's windows.
    prototype_hop_seconds : float
        Hop between training windows (prototypes at several phases).
    max_frames : int
        Frames per GPDM fit (budget per class; the shared model's in paper mode).
    gpdm_rounds : int
        GPDM optimisation rounds (10 SCG iterations each).
    gpdm_warm_start : bool
        Carry SCG's search direction and scale across the rounds instead of
        restarting it every round, as the reference does (the GPDM's
        ``warm_start``). About 42 carried rounds end where 100 restarted ones
        do, in 0.42 of the evaluations (docs/training.md, "Training time").
    bc_width_scale : float
        Width of the back-constraint pose kernel as a multiple of the median
        heuristic's inverse width (< 1: wider; see docs/training.md).
    projection_centres : int
        Most back-constraint centres per class in the exported projection
        (:func:`~motiond.trainer.centres.reduce_centres`; 0: all of them).
    descriptor_blocks : tuple of str
        Descriptor blocks per space, among
        :data:`~motiond.models.recognition.BLOCKS` (empty, the default: the
        mode's own, ``invariants``, ``centroid`` and ``fit`` in ``motiond``
        mode, ``invariants`` in ``paper`` mode). With ``fit`` the graph gets
        its fit output.
    fit_centres : int
        Most latent centres of each GP mean in the graph's fit output
        (:func:`~motiond.trainer.centres.reduce_reconstruction`; 0: all of
        them); used only with the ``fit`` block.
    rejection_k : float
        Thresholds at mean + k std of the calibration distances.
    metric : str
        The matcher's distance (:data:`~motiond.models.matching.METRICS`):
        ``within`` (whitened by the prototypes' pooled within-class
        covariance, :func:`~motiond.models.matching.within_class_transform`)
        or ``euclidean`` (the default, and the paper's).
    metric_shrinkage : float
        In [0, 1]: the ``within`` metric's shrinkage of the covariance
        towards the identity.
    neighbours : int
        A window's distance to a class is its mean distance to the class's
        k nearest prototypes (1: the nearest prototype).
    smoothing_windows : int
        Windows of the ``majority`` rule (the published label is the
        majority of a stream's last k; 1: none; recorded in the manifest).
    label_rule : str
        The published-label rule recorded in the manifest
        (:mod:`motiond.models.decoding`): ``majority``, ``hysteresis`` or
        ``forward``.
    hysteresis_margin : float
        The ``hysteresis`` rule's lead (log-score).
    hysteresis_windows : int
        In how many windows in a row the ``hysteresis`` rule's new label
        must lead.
    switch_cost : float
        The ``forward`` rule's switching cost (log-score).
    onset_margin : float
        The lead (log-score) by which the window that opens a stream's
        first class must lead every other class (0: the first window's
        label is published; :class:`~motiond.models.decoding.OnsetRule`).
    seed : int
        Segment selection seed.
    segment_coverage : str
        What the segment selection covers first when a class's budget has
        room for one segment of only some trials: ``"trial"`` (trials in a
        seeded order) or ``"subject"`` (round the trials' subjects, one
        trial of each before a second of any;
        :func:`~motiond.trainer.segments.select_segments`).
    root_joint : str
        The joint whose translation and rotation are the body's (``root`` in
        CMU ASF/AMC; e.g. ``Hips`` in most BVH files).
    exclude_joints : tuple of str
        Joints left out of the features (default: the CMU hands and toes,
        the paper's 50 DOFs).
    crossfit_folds : int
        Most held-out fits per class for cross-fitted prototypes
        (:mod:`motiond.trainer.crossfit`; 0: prototypes from the full class
        models).
    crossfit_rounds : int
        Optimisation rounds of each held-out fit, warm-started from the full
        class model (0: its hyperparameters and latent layout, the
        back-constraint and reconstruction refitted without the held-out poses).
        Used with ``crossfit_init = "full"`` only.
    crossfit_align : bool
        Map each held-out fit's latents into the full class model's frame
        (:func:`~motiond.trainer.crossfit.procrustes` on the poses both were
        fitted on) before its descriptors are taken.
    crossfit_init : str
        Where each held-out fit starts: ``"full"`` (the full class model, then
        ``crossfit_rounds`` rounds) or ``"scratch"`` (an ordinary class fit of
        ``gpdm_rounds`` rounds on the remaining trials).
    augment : tuple of str
        Augmented copies of every training trial that add prototypes, among
        :data:`AUGMENTATIONS` (:mod:`motiond.trainer.augment`): ``mirror``
        (left and right exchanged), ``speed`` (each copy so far also played
        at every ``augment_speeds`` factor). The GPDM fits, the
        preprocessing and the graph stay those of the trials themselves.
        A trial whose skeleton has no left/right pair of joints, or whose
        two sides carry different channels, is not mirrored (the manifest
        counts those trials).
    augment_speeds : tuple of float
        The speed factors of ``speed``.
    augment_fits : bool
        Also fit the class GPDMs (and the held-out ones) on the augmented
        copies, within the same ``max_frames`` budget per class.
    mirror_axis : str
        The lateral world axis ``mirror`` reflects (``x`` for CMU).
    n_jobs : int
        Parallel GPDM fits (local processes).
    name : str
        Model name recorded in the manifest (default: the output folder's name).
    model_version : str
        Version string recorded in the manifest.
    """

    mode: str = "motiond"
    rate: float = 40.0
    window_seconds: float = 1.0
    hop_seconds: float = 0.25
    prototype_hop_seconds: float = 0.25
    max_frames: int = 400
    gpdm_rounds: int = 100
    gpdm_warm_start: bool = False
    bc_width_scale: float = 0.25
    projection_centres: int = PROJECTION_CENTRES
    descriptor_blocks: tuple[str, ...] = ()
    fit_centres: int = FIT_CENTRES
    rejection_k: float = 5.0
    metric: str = "euclidean"
    metric_shrinkage: float = 0.0
    neighbours: int = 1
    smoothing_windows: int = 5
    label_rule: str = "hysteresis"
    hysteresis_margin: float = 1.0
    hysteresis_windows: int = 2
    switch_cost: float = 4.0
    onset_margin: float = 0.5
    seed: int = 0
    segment_coverage: str = "trial"
    root_joint: str = "root"
    exclude_joints: tuple[str, ...] = DEFAULT_EXCLUDED_JOINTS
    crossfit_folds: int = 4
    crossfit_rounds: int = 0
    crossfit_init: str = "full"
    crossfit_align: bool = False
    augment: tuple[str, ...] = ("mirror",)
    augment_speeds: tuple[float, ...] = (0.8, 1.25)
    augment_fits: bool = False
    mirror_axis: str = "x"
    n_jobs: int = 1
    name: str = ""
    model_version: str = "1"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {MODES}, got {self.mode!r}")
        if not isinstance(self.root_joint, str) or not self.root_joint:
            raise ConfigError(f"root_joint must be a joint name, got {self.root_joint!r}")
        joints = self.exclude_joints
        if not isinstance(joints, list | tuple) or not all(
            isinstance(j, str) and j for j in joints
        ):
            raise ConfigError(f"exclude_joints must be a list of joint names, got {joints!r}")
        object.__setattr__(self, "exclude_joints", tuple(joints))  # a TOML list, kept as tuple
        blocks = _distinct_names(
            "descriptor_blocks", self.descriptor_blocks, BLOCKS, "the mode's default"
        )
        object.__setattr__(self, "descriptor_blocks", blocks)
        self._check_augment()
        for name in (
            "rate",
            "window_seconds",
            "hop_seconds",
            "prototype_hop_seconds",
            "bc_width_scale",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a positive number, got {v!r}")
        if self.window_frames < 2:
            raise ConfigError(
                f"window_seconds={self.window_seconds} at {self.rate} Hz gives "
                f"{self.window_frames} frames; a window needs at least 2"
            )
        counts = (
            "max_frames",
            "gpdm_rounds",
            "n_jobs",
            "smoothing_windows",
            "hysteresis_windows",
            "projection_centres",
            "fit_centres",
            "crossfit_folds",
            "crossfit_rounds",
            "neighbours",
        )
        for name in counts:
            v = getattr(self, name)
            low = {
                "n_jobs": -(2**31),
                "projection_centres": 0,
                "fit_centres": 0,
                "crossfit_folds": 0,
                "crossfit_rounds": 0,
            }.get(name, 1)
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                raise ConfigError(f"{name} must be a positive integer, got {v!r}")
        if self.label_rule not in RULES:
            raise ConfigError(f"label_rule must be one of {RULES}, got {self.label_rule!r}")
        try:
            rule_from_dict(self.label_rule_spec())
        except SpecError as exc:
            raise ConfigError(f"label_rule {self.label_rule!r}: {exc}") from None
        k = self.rejection_k
        if isinstance(k, bool) or not isinstance(k, int | float) or not np.isfinite(k) or k < 0:
            # Checked here, not only by the matcher after minutes of fits.
            raise ConfigError(f"rejection_k must be a finite number >= 0, got {k!r}")
        if self.metric not in METRICS:
            raise ConfigError(f"metric must be one of {METRICS}, got {self.metric!r}")
        m = self.metric_shrinkage
        if isinstance(m, bool) or not isinstance(m, int | float) or not 0.0 <= m <= 1.0:
            raise ConfigError(f"metric_shrinkage must be a number in [0, 1], got {m!r}")
        if self.n_jobs == 0:
            raise ConfigError("n_jobs must not be 0: 1 runs in this process, -1 uses every core")
        if self.segment_coverage not in SEGMENT_COVERAGES:
            raise ConfigError(
                f"segment_coverage must be one of {SEGMENT_COVERAGES}, "
                f"got {self.segment_coverage!r}"
            )
        if self.crossfit_init not in CROSSFIT_INITS:
            raise ConfigError(
                f"crossfit_init must be one of {CROSSFIT_INITS}, got {self.crossfit_init!r}"
            )
        if not isinstance(self.gpdm_warm_start, bool):
            raise ConfigError(
                f"gpdm_warm_start must be true or false, got {self.gpdm_warm_start!r}"
            )
        if not isinstance(self.crossfit_align, bool):
            raise ConfigError(f"crossfit_align must be true or false, got {self.crossfit_align!r}")
        if self.crossfit_folds == 1:
            raise ConfigError(
                "crossfit_folds must be 0 (off) or >= 2: one fold would hold out every trial"
            )
        if self.hop_frames > self.window_frames:
            raise ConfigError(
                f"hop_seconds={self.hop_seconds} is longer than window_seconds="
                f"{self.window_seconds}: frames between windows would never be classified "
                "(and serve would refuse the bundle); use a hop <= the window"
            )

    def _check_augment(self) -> None:
        names = _distinct_names("augment", self.augment, AUGMENTATIONS, "no augmentation")
        # Applied in AUGMENTATIONS order whatever the order given: one setting, one result.
        object.__setattr__(self, "augment", tuple(a for a in AUGMENTATIONS if a in names))
        speeds = self.augment_speeds
        lo, hi = SPEED_RANGE
        if (
            not isinstance(speeds, list | tuple)
            or not speeds
            or any(
                isinstance(f, bool) or not isinstance(f, int | float) or not lo <= f <= hi
                for f in speeds
            )
        ):
            raise ConfigError(
                f"augment_speeds must be a non-empty list of speed factors in [{lo}, {hi}] "
                f"(e.g. [0.8, 1.25]), got {speeds!r}"
            )
        object.__setattr__(self, "augment_speeds", tuple(float(f) for f in speeds))
        if not isinstance(self.augment_fits, bool):
            raise ConfigError(f"augment_fits must be true or false, got {self.augment_fits!r}")
        if self.mirror_axis not in ("x", "y", "z"):
            raise ConfigError(
                f"mirror_axis must be the lateral world axis 'x', 'y' or 'z', "
                f"got {self.mirror_axis!r}"
            )

    def label_rule_spec(self) -> dict[str, Any]:
        """The manifest's ``label_rule``: the rule and its own parameters."""
        every: dict[str, dict[str, Any]] = {
            "majority": {"windows": self.smoothing_windows},
            "hysteresis": {"margin": self.hysteresis_margin, "windows": self.hysteresis_windows},
            "forward": {"switch_cost": self.switch_cost},
        }
        spec = {"rule": self.label_rule, **every[self.label_rule]}
        if self.onset_margin:
            spec["onset_margin"] = self.onset_margin
        return spec

    @property
    def window_frames(self) -> int:
        """W at ``rate``."""
        return round(self.window_seconds * self.rate)

    @property
    def hop_frames(self) -> int:
        """The stream hop in frames at ``rate`` (>= 1)."""
        return max(1, round(self.hop_seconds * self.rate))

    @property
    def prototype_hop_frames(self) -> int:
        """The prototype hop in frames at ``rate`` (>= 1)."""
        return max(1, round(self.prototype_hop_seconds * self.rate))

    def descriptor_spec(self) -> DescriptorSpec:
        """The descriptor of this mode (and ``descriptor_blocks``)."""
        if self.mode == "paper":
            blocks = self.descriptor_blocks or ("invariants",)
            return DescriptorSpec(self.window_frames, self.hop_frames, blocks, "raw")
        blocks = self.descriptor_blocks or ("invariants", "centroid", "fit")
        return DescriptorSpec(self.window_frames, self.hop_frames, blocks, "log")

    @property
    def normalization(self) -> str:
        """Column normalisation of the matcher for this mode."""
        return "max" if self.mode == "paper" else "zscore"

    @classmethod
    def from_toml(cls, path: str | Path, **overrides: Any) -> TrainConfig:
        """Settings from a TOML file (flat keys named as the attributes), then ``overrides``."""
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{p}: cannot read the training config: {exc}") from exc
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"{p}: unknown settings {unknown}; expected some of {sorted(known)}")
        data.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**data)


@dataclass
class TrainedBundle:
    """What :func:`train` produced, before or after writing.

    Attributes
    ----------
    files : dict of name -> bytes
        The bundle's files besides the manifest.
    manifest : dict
        The manifest fields (the writer adds format, version, files, created).
    model : Recogniser
        The in-memory model built from exactly these bytes.
    class_models : dict of space -> GPDM
    held_out : dict of Path -> dict of space -> HeldOutFit
        Per training file, the held-out class models its prototypes came from
        in those spaces (:mod:`motiond.trainer.crossfit`; empty without
        cross-fitting); the other spaces used ``class_models``.
    seconds : float
        Wall time of training.
    """

    files: dict[str, bytes]
    manifest: dict[str, Any]
    model: Recogniser
    class_models: dict[str, GPDM] = field(repr=False)
    seconds: float = 0.0
    held_out: dict[Path, dict[str, HeldOutFit]] = field(default_factory=dict, repr=False)


def _distinct_names(
    setting: str, value: Any, allowed: Sequence[str], empty: str
) -> tuple[str, ...]:
    """A list setting of distinct names among ``allowed``, as a tuple (TOML gives lists)."""
    if not isinstance(value, list | tuple) or any(v not in allowed for v in value):
        raise ConfigError(
            f"{setting} must be a list of names among {list(allowed)} (empty: {empty}), "
            f"got {value!r}"
        )
    if len(set(value)) != len(value):
        raise ConfigError(f"{setting} names one value twice: {list(value)}")
    return tuple(value)


def _sequence_groups(
    files: Mapping[str, Sequence[LabelledFile]],
    copies: Mapping[LabelledFile, Sequence[np.ndarray]],
) -> dict[str, list[str]]:
    """Per fit, the subject of each sequence it is given.

    The sequences are each file's features, then its copies in the fits
    (``augment_fits``), in the order the fits' ``need`` lists them.
    """
    return {
        name: [it.group for it in its for _ in range(1 + len(copies.get(it, ())))]
        for name, its in files.items()
    }


def _recentred(model: GPDM, prep: Preprocessor, *, at_fit: bool = False) -> GPDM:
    """A class GPDM for features centred by ``prep``: ``mean_`` in raw feature units.

    The cache keeps each model with ``mean_`` plus the preprocessing mean it
    was fitted under (``at_fit``); a reuse subtracts the current one, which
    leaves every centred pose, and so every latent point, as a fit here gives.
    """
    out = copy.copy(model)
    out.mean_ = model.mean_ + prep.mean_ if at_fit else model.mean_ - prep.mean_
    return out


def _check_training_data(loaded: Mapping[LabelledFile, Motion]) -> None:
    """Refuse files that would spoil every class's fit, naming them.

    A NaN makes the preprocessing mean NaN (and the first class's fit fail,
    whichever file held it); files in other length units would be mixed.
    """
    for path, motion in loaded.items():
        if not np.isfinite(motion.frames).all():
            row, col = np.argwhere(~np.isfinite(motion.frames))[0]
            raise ConfigError(
                f"{path}: frame {row} channel {motion.channels[col]} is "
                f"{motion.frames[row, col]}; fix or leave out the file"
            )
    units = {p: m.length_unit_m for p, m in loaded.items() if m.length_unit_m is not None}
    if units and len(units) < len(loaded):
        unknown = next(p for p, m in loaded.items() if m.length_unit_m is None)
        logger.warning(
            "%d of %d files state no length unit (%s, ...): taken to be in %g m like the others",
            len(loaded) - len(units),
            len(loaded),
            unknown,
            next(iter(units.values())),
        )
    if units and max(units.values()) > min(units.values()) * (1 + 1e-9):
        small = min(units, key=lambda p: units[p])
        large = max(units, key=lambda p: units[p])
        raise ConfigError(
            f"the files mix length units: {small} in {units[small]:g} m, {large} in "
            f"{units[large]:g} m; convert them to one unit first"
        )


def _length_unit(motions: Sequence[Motion]) -> float | None:
    """The training data's length unit (one, checked), or None when no file states it."""
    known = [m.length_unit_m for m in motions if m.length_unit_m is not None]
    return known[0] if known else None


def _motion_frames(motion: Motion) -> int:
    return int(motion.frames.shape[0])


def train(
    items: Sequence[LabelledFile],
    config: TrainConfig | None = None,
    *,
    motions: Mapping[Path, Motion] | None = None,
    model_cache: dict[tuple[Any, ...], GPDM] | None = None,
    feature_cache: dict[tuple[Any, ...], np.ndarray] | None = None,
) -> TrainedBundle:
    """Fit everything a bundle holds.

    Parameters
    ----------
    items : sequence of LabelledFile
    config : TrainConfig, optional
    motions : mapping of path -> Motion, optional
        Already loaded whole files (others are loaded); an item with a span
        takes its part of the file.
    model_cache : dict, optional
        Reuse of class GPDMs across calls (cross-validation): keyed by the
        space, its sorted training files and the GPDM settings. A class GPDM
        depends only on its own trials: each GPDM subtracts its own mean of
        the features the Preprocessor centred (its scale is 1), so a GPDM
        fitted under another call's preprocessing mean is reused with its
        ``mean_`` moved by the difference of the two means.
    feature_cache : dict, optional
        Reuse of the augmented copies' features across calls
        (cross-validation, variants): keyed by the trial, the copy and the
        preprocessing layout.
    """
    cfg = config or TrainConfig()
    t_start = time.perf_counter()
    loaded = load_items(items, motions)
    _check_training_data(loaded)
    ordered = [loaded[it] for it in items]
    prep = Preprocessor(
        target_rate=cfg.rate, root_joint=cfg.root_joint, exclude_joints=cfg.exclude_joints
    ).fit(ordered)
    feats = {it: prep.features(loaded[it]) for it in items}
    # The augmented copies' features: prototypes always, fits with augment_fits.
    copies = {it: _augmented_features(it, loaded[it], prep, cfg, feature_cache) for it in items}
    fit_copies = copies if cfg.augment_fits else {}
    classes = list(dict.fromkeys(it.label for it in items))
    if len(classes) < 2 and cfg.mode == "motiond":
        logger.warning(
            "training a recogniser of a single class: every window is that class or unknown"
        )
    by_space: dict[str, list[LabelledFile]] = (
        {c: [it for it in items if it.label == c] for c in classes}
        if cfg.mode == "motiond"
        else {SHARED_SPACE: list(items)}
    )
    models: dict[str, GPDM] = {}
    need: dict[str, list[np.ndarray]] = {}
    keys: dict[str, tuple[Any, ...]] = {}
    gpdm_params = {
        "n_rounds": cfg.gpdm_rounds,
        "bc_width_scale": cfg.bc_width_scale,
        "warm_start": cfg.gpdm_warm_start,
    }
    settings_key = (
        cfg.rate,
        cfg.max_frames,
        cfg.seed,
        cfg.segment_coverage,
        cfg.root_joint,
        cfg.exclude_joints,
        *sorted(gpdm_params.items()),
        prep.scale_.tobytes(),  # the reuse below holds for one scale only
        *(
            ("augment", cfg.augment, cfg.augment_speeds, cfg.mirror_axis)
            if cfg.augment_fits and cfg.augment
            else ()
        ),
    )
    for space, its in by_space.items():
        key = (space, tuple(sorted(str(it) for it in its)), settings_key)
        keys[space] = key
        if model_cache is not None and key in model_cache:
            models[space] = _recentred(model_cache[key], prep)
        else:
            need[space] = [
                (f - prep.mean_) / prep.scale_
                for it in its
                for f in (feats[it], *fit_copies.get(it, ()))
            ]
    fit_summary: dict[str, dict[str, Any]] = {}
    if need:
        seq_groups = _sequence_groups({space: by_space[space] for space in need}, fit_copies)
        fitted = fit_class_models(
            need,
            prep,
            max_frames=cfg.max_frames,
            gpdm_params=gpdm_params,
            seed=cfg.seed,
            n_jobs=cfg.n_jobs,
            groups=seq_groups if cfg.segment_coverage == "subject" else None,
        )
        for row in fitted.summary:
            used = {seq_groups[row.label][seg.trial] for seg in fitted.segments[row.label]}
            fit_summary[row.label] = {
                "frames_used": row.frames_used,
                "frames_available": row.frames_available,
                "trials_used": row.trials_used,
                "subjects_used": len(used),
                "objective": row.objective,
                "seconds": round(row.seconds, 3),
            }
        for space in need:
            models[space] = fitted.models[space]
            if model_cache is not None:
                model_cache[keys[space]] = _recentred(fitted.models[space], prep, at_fit=True)
    models = {space: models[space] for space in by_space}
    held_out, crossfit_summary = _crossfit(
        by_space, items, models, prep, feats, fit_copies, cfg, gpdm_params, keys, model_cache
    )
    reductions: dict[str, dict[str, Any]] = {}
    if cfg.projection_centres:
        models, reductions = _reduce(models, prep, feats, cfg.projection_centres)
    spec = cfg.descriptor_spec()
    with_fit = "fit" in spec.blocks
    if with_fit and cfg.fit_centres:
        models, fit_reductions = _reduce(models, prep, feats, cfg.fit_centres, reconstruction=True)
        for space, rep in fit_reductions.items():
            reductions.setdefault(space, {})["fit"] = rep
    graph = build_projection_graph(prep, models, fit_output=with_fit).SerializeToString()

    files = {
        PROJECTION_FILE: graph,
        PREPROCESS_FILE: json.dumps(prep.to_dict(), indent=1).encode("utf-8"),
    }
    latents_arrays = {f"latent_{i}": m.X_ for i, m in enumerate(models.values())}
    files["latents.npz"] = arrays_to_npz(latents_arrays)
    rates = Counter(float(m.frame_rate) for m in ordered)
    input_rate = rates.most_common(1)[0][0]
    manifest: dict[str, Any] = {
        "kind": MANIFEST_KIND,
        "name": cfg.name,
        "model_version": cfg.model_version,
        "trainer_version": __version__,
        "mode": cfg.mode,
        "channels": list(prep.input_channels_),
        "units": {
            "angles": "degrees",
            "root_translation": "the training data's length unit",
            "length_unit_m": _length_unit(ordered),
        },
        "input_frame_rate": input_rate,
        "frame_rate": prep.rate_,
        "window": {"seconds": cfg.window_seconds, "frames": spec.window},
        "hop": {"seconds": cfg.hop_seconds, "frames": spec.hop},
        "prototype_hop_frames": cfg.prototype_hop_frames,
        "latent_dims": int(next(iter(models.values())).X_.shape[1]),
        "spaces": list(models),
        "features": spec.to_dict(),
        "matching": {
            "normalization": cfg.normalization,
            "rejection_k": cfg.rejection_k,
            "metric": cfg.metric,
            "shrinkage": cfg.metric_shrinkage,
            "neighbours": cfg.neighbours,
        },
        "smoothing_windows": cfg.smoothing_windows,
        "label_rule": cfg.label_rule_spec(),
        "training": {
            "files": [str(it) for it in items],
            "n_files": len(items),
            "frames": int(sum(_motion_frames(m) for m in ordered)),
            "feature_frames": int(sum(f.shape[0] for f in feats.values())),
            "fits": fit_summary,
            "centres": reductions,
            "crossfit": crossfit_summary,
            "config": asdict(cfg),
        },
    }
    # Prototypes through the exported graph: the exact arithmetic the daemon runs.
    session = load_session(graph)
    rows, labels, groups = [], [], []
    space_index = {space: i for i, space in enumerate(models)}
    n_augmented = 0
    mirrors = "mirror" in cfg.augment
    why = {str(it): _unmirrorable(loaded[it]) for it in items} if mirrors else {}
    unmirrored = sorted(name for name, reason in why.items() if reason)
    if unmirrored:
        logger.warning(
            "%d trials are not mirrored; e.g. %s: %s",
            len(unmirrored),
            unmirrored[0],
            why[unmirrored[0]],
        )
    for it in items:
        # The trial, then its augmented copies: same label, same group (a copy is
        # never the "other trial" its source's threshold is calibrated against).
        for k, x in enumerate((feats[it], *copies[it])):
            if with_fit:
                lat32, fit32 = run_projection_fit(session, x)
                lat, fit = lat32.astype(np.float64), fit32.astype(np.float64)
            else:
                lat, fit = run_projection(session, x).astype(np.float64), None
            for space, held in held_out.get(it.path, {}).items():
                z = (x - prep.mean_) / prep.scale_
                lat[:, space_index[space]] = held.project(z)
                if fit is not None:
                    fit[:, space_index[space]] = fit_costs(held.model, z)
            sums = window_sums(
                lat, spec.window, cfg.prototype_hop_frames, rule=spec.rule, extras=fit
            )
            n = sums.moments.shape[0]
            if n == 0:
                if k == 0:
                    logger.warning("%s: shorter than one window; no prototypes from it", it)
                continue
            rows.append(window_descriptors(spec, sums))
            labels += [it.label] * n
            groups += [str(it.path)] * n
            n_augmented += n if k else 0
    if not rows:
        raise ConfigError(f"no training file is as long as one window ({cfg.window_seconds} s)")
    missing = [c for c in classes if c not in set(labels)]
    if missing:
        raise ConfigError(f"classes {missing} have no trial as long as one window")
    matcher = PrototypeMatcher(
        cfg.normalization,
        cfg.rejection_k,
        cfg.metric,
        cfg.metric_shrinkage,
        cfg.neighbours,
    ).fit(np.vstack(rows), labels, groups)
    files[PROTOTYPES_FILE] = arrays_to_npz(matcher.to_arrays())
    manifest["classes"] = list(matcher.classes_)
    manifest["thresholds"] = dict(zip(matcher.classes_, matcher.thresholds_.tolist(), strict=True))
    manifest["training"]["prototypes"] = int(matcher.prototypes_.shape[0])
    manifest["training"]["augment"] = {
        "copies": _copy_names(cfg),
        "prototypes": n_augmented,
        "unmirrored": len(unmirrored),
    }
    manifest["training"]["per_class"] = {
        c: {
            "files": sum(it.label == c for it in items),
            "frames": int(sum(_motion_frames(loaded[it]) for it in items if it.label == c)),
            "prototypes": labels.count(c),
        }
        for c in classes
    }
    model = recogniser_from_files(Path(cfg.name or "bundle"), manifest, files, sha256="")
    return TrainedBundle(
        files, manifest, model, models, time.perf_counter() - t_start, held_out=held_out
    )


def _copy_names(cfg: TrainConfig) -> list[str]:
    """The augmented copies of each trial, in the order :func:`_augmented_features` makes them."""
    names = [""]
    if "mirror" in cfg.augment:
        names.append("mirror")
    if "speed" in cfg.augment:
        names += [
            "+".join(p for p in (base, f"speed {f:g}") if p)
            for base in list(names)
            for f in cfg.augment_speeds
        ]
    return names[1:]


def _unmirrorable(motion: Motion) -> str | None:
    """Why ``mirror`` leaves the trial alone, or None when it mirrors it.

    A skeleton without a left/right pair of joints has no side to exchange
    (its "mirror image" would only flip midline rotations); one whose sides
    carry different channels cannot be exchanged without losing a column.
    """
    try:
        pairs = mirror_pairs(motion.channels)
    except SpecError as exc:
        return str(exc)
    if all(a == b for a, b in pairs.items()):
        return "no left/right pair of joints (l/r, Left/Right or L/R prefixes)"
    return None


def _augmented_features(
    item: LabelledFile,
    motion: Motion,
    prep: Preprocessor,
    cfg: TrainConfig,
    cache: dict[tuple[Any, ...], np.ndarray] | None = None,
) -> list[np.ndarray]:
    """The (T_k, F) features of the augmented copies of a trial (none without ``augment``).

    ``cfg.augment`` in :data:`AUGMENTATIONS` order: ``mirror`` adds the mirror
    image, ``speed`` every copy so far at each of ``cfg.augment_speeds``
    (names as :func:`_copy_names`). ``cache``: features of copies made
    before, keyed by the trial, the copy and the preprocessing layout (the
    features before centring depend on nothing else).
    """
    layout = (prep.input_channels_, prep.root_order_, prep.up_axis_, prep.rate_)
    out = []
    names = _copy_names(cfg)
    if "mirror" in cfg.augment and _unmirrorable(motion):
        names = [n for n in names if "mirror" not in n]
    for name in names:
        key = ("augment", str(item), name, cfg.mirror_axis, *layout)
        if cache is not None and key in cache:
            out.append(cache[key])
            continue
        copy = motion
        try:
            for step in name.split("+"):
                if step == "mirror":
                    copy = mirror(copy, lateral_axis=cfg.mirror_axis)
                else:  # "speed <factor>"
                    copy = change_speed(copy, float(step.split()[1]))
        except SpecError as exc:
            raise ConfigError(
                f"{item}: cannot augment it ({exc}); set augment = [] or fix the setting"
            ) from None
        out.append(prep.features(copy))
        if cache is not None:
            cache[key] = out[-1]
    return out


def _crossfit(
    by_space: Mapping[str, Sequence[LabelledFile]],
    items: Sequence[LabelledFile],
    models: Mapping[str, GPDM],
    prep: Preprocessor,
    feats: Mapping[LabelledFile, np.ndarray],
    fit_copies: Mapping[LabelledFile, Sequence[np.ndarray]],
    cfg: TrainConfig,
    gpdm_params: Mapping[str, Any],
    keys: Mapping[str, tuple[Any, ...]],
    model_cache: dict[tuple[Any, ...], GPDM] | None,
) -> tuple[dict[Path, dict[str, HeldOutFit]], dict[str, Any]]:
    """The held-out class models that describe each training trial (:mod:`.crossfit`).

    Returns, per training file, the spaces in which its descriptors come from
    a held-out fit, and that fit (other spaces use the full class model); and
    the manifest's summary: folds, rounds and the held-out fits per class.
    """
    summary: dict[str, Any] = {
        "folds": cfg.crossfit_folds,
        "rounds": cfg.crossfit_rounds,
        "init": cfg.crossfit_init,
        "align": cfg.crossfit_align,
        "fits": {},
    }
    if cfg.mode != "motiond" or not cfg.crossfit_folds:
        return {}, summary
    plan = crossfit_plan(by_space, items, cfg.crossfit_folds)
    scratch = cfg.crossfit_init == "scratch"
    params = dict(gpdm_params) if scratch else {**gpdm_params, "n_rounds": cfg.crossfit_rounds}
    rounds = ("scratch",) if scratch else cfg.crossfit_rounds
    fitted: dict[str, GPDM] = {}
    need: dict[str, list[np.ndarray]] = {}
    kept: dict[str, list[LabelledFile]] = {}
    inits: dict[str, GPDM] = {}
    cache_keys: dict[str, tuple[Any, ...]] = {}
    for h in plan:
        name = f"{h.space}#{h.fold}"
        # A held-out fit depends on its files and on the full model it starts from.
        key = ("crossfit", keys[h.space], tuple(sorted(map(str, h.held))), rounds)
        cache_keys[name] = key
        if model_cache is not None and key in model_cache:
            fitted[name] = _recentred(model_cache[key], prep)
            continue
        held = set(h.held)
        kept[name] = [it for it in by_space[h.space] if it.path not in held]
        need[name] = [
            (f - prep.mean_) / prep.scale_
            for it in kept[name]
            for f in (feats[it], *fit_copies.get(it, ()))
        ]
        if not scratch:
            inits[name] = models[h.space]
    if need:
        logger.info("fitting %d held-out class models for the prototypes", len(need))
        out = fit_class_models(
            need,
            prep,
            max_frames=cfg.max_frames,
            gpdm_params=params,
            seed=cfg.seed,
            n_jobs=cfg.n_jobs,
            inits=inits or None,
            groups=(
                _sequence_groups(kept, fit_copies) if cfg.segment_coverage == "subject" else None
            ),
        )
        for name in need:
            fitted[name] = out.models[name]
            if model_cache is not None:
                model_cache[cache_keys[name]] = _recentred(out.models[name], prep, at_fit=True)
    describes: dict[Path, dict[str, HeldOutFit]] = {}
    for h in plan:
        summary["fits"][h.space] = summary["fits"].get(h.space, 0) + 1
        model = fitted[f"{h.space}#{h.fold}"]
        q = model.X_.shape[1]
        align = Alignment.identity(q)
        if cfg.crossfit_align:
            held = set(h.held)
            rest = [feats[it] for it in by_space[h.space] if it.path not in held]
            poses = (np.vstack(rest) - prep.mean_) / prep.scale_
            # An even subsample: a 3-D similarity map needs few points, not every frame.
            poses = poses[:: max(1, -(-poses.shape[0] // _ALIGN_POSES))]
            align = procrustes(model.project(poses), models[h.space].project(poses))
            summary.setdefault("align_rms", {}).setdefault(h.space, []).append(round(align.rms, 4))
        fit = HeldOutFit(model, align)
        for path in h.describes:
            describes.setdefault(path, {})[h.space] = fit
    return describes, summary


def _reduce(
    models: dict[str, GPDM],
    prep: Preprocessor,
    feats: Mapping[LabelledFile, np.ndarray],
    max_centres: int,
    *,
    reconstruction: bool = False,
) -> tuple[dict[str, GPDM], dict[str, dict[str, Any]]]:
    """Every space's projection (or GP mean) on at most ``max_centres`` centres.

    Fitted on all classes' frames; ``reconstruction``: the GP mean's latent
    centres (:func:`~motiond.trainer.centres.reduce_reconstruction`).
    """
    reduce = reduce_reconstruction if reconstruction else reduce_centres
    poses = (np.vstack(list(feats.values())) - prep.mean_) / prep.scale_
    # An even subsample bounds the least-squares cost; consecutive 40 Hz frames add little.
    step = max(1, -(-poses.shape[0] // _REDUCE_FIT_POSES))
    poses = poses[::step]
    out: dict[str, GPDM] = {}
    reports: dict[str, dict[str, Any]] = {}
    for space, model in models.items():
        out[space], rep = reduce(model, poses, min(max_centres, poses.shape[0]))
        reports[space] = {
            "before": rep.centres_before,
            "after": rep.centres_after,
            "rms_error": round(rep.rms_error, 6),
            "max_error": round(rep.max_error, 6),
        }
        logger.info(
            "%s: %s on %d of %d centres, rms error %.2g of its scale",
            space,
            "GP mean" if reconstruction else "projection",
            rep.centres_after,
            rep.centres_before,
            rep.rms_error,
        )
    return out, reports


def train_bundle(
    out: str | Path,
    items: Sequence[LabelledFile],
    config: TrainConfig | None = None,
    *,
    overwrite: bool = False,
) -> TrainedBundle:
    """:func:`train`, then write the bundle to ``out``; returns what was written."""
    cfg = config or TrainConfig()
    target = Path(out)
    if target.exists() and not overwrite:
        # Before the fits: a long training run must not end in this error.
        raise ConfigError(f"{target} exists; pass overwrite=True (--overwrite) to replace it")
    if not cfg.name:
        cfg = replace(cfg, name=target.name)
    trained = train(items, cfg)
    write_bundle(target, trained.files, trained.manifest, overwrite=overwrite)
    return trained


def _format_rule(m: Mapping[str, Any]) -> str:
    rule = m.get("label_rule") or {"rule": "majority", "windows": m.get("smoothing_windows", 1)}
    params = ", ".join(f"{k} {v}" for k, v in rule.items() if k != "rule")
    return f"label rule {rule.get('rule')} ({params})"


def format_manifest(manifest: Mapping[str, Any]) -> str:
    """``motiond inspect``: the manifest in human form."""
    m = manifest
    tr = m.get("training", {})
    feat = m.get("features", {})
    match = m.get("matching", {})
    n_spaces = len(m.get("spaces", []))
    lines = [
        f"bundle      {m.get('name')}  model version {m.get('model_version')}, "
        f"bundle format {m.get('format_version')}",
        f"created     {m.get('created')} by motiond {m.get('trainer_version')}",
        f"mode        {m.get('mode')}: {n_spaces} latent space(s) of {m.get('latent_dims')} dims",
        f"features    {', '.join(feat.get('blocks', []))} ({feat.get('scale')} scale, "
        f"rule {feat.get('rule')}); {match.get('normalization')} columns, "
        f"{match.get('metric', 'euclidean')} distance over {match.get('neighbours', 1)} nearest, "
        f"rejection at mean + {match.get('rejection_k')} std",
        f"input       {len(m.get('channels', []))} channels at {m.get('input_frame_rate')} Hz, "
        f"features at {m.get('frame_rate')} Hz",
        f"window      {m['window']['seconds']} s = {m['window']['frames']} frames, "
        f"hop {m['hop']['seconds']} s = {m['hop']['frames']} frames",
        f"published   {_format_rule(m)}",
        f"training    {tr.get('n_files')} files, {tr.get('frames')} frames, "
        f"{tr.get('prototypes')} prototypes",
        "",
        f"{'class':<12} {'files':>5} {'frames':>7} {'prototypes':>10} {'threshold':>9} "
        f"{'gpdm frames':>11} {'trials':>6} {'people':>6} {'objective':>10} {'centres':>7} "
        f"{'proj rms':>8}",
    ]
    fits = tr.get("fits", {})
    reduced = tr.get("centres", {})
    for c in m.get("classes", []):
        pc = tr.get("per_class", {}).get(c, {})
        fit = fits.get(c, {})
        obj = fit.get("objective")
        threshold = m.get("thresholds", {}).get(c, float("nan"))
        objective = "" if obj is None else f"{obj:.1f}"
        # Centres of the exported projection, and its error against the full one.
        red = reduced.get(c, {})
        rms = "" if "rms_error" not in red else f"{red['rms_error']:.2g}"
        lines.append(
            f"{c:<12} {pc.get('files', ''):>5} {pc.get('frames', ''):>7} "
            f"{pc.get('prototypes', ''):>10} {threshold:>9.3f} "
            f"{fit.get('frames_used', ''):>11} {fit.get('trials_used', ''):>6} "
            f"{fit.get('subjects_used', ''):>6} {objective:>10} {red.get('after', ''):>7} {rms:>8}"
        )
    if SHARED_SPACE in fits:
        f = fits[SHARED_SPACE]
        lines.append(
            f"shared GPDM: {f.get('frames_used')} frames, objective {f.get('objective'):.1f}"
        )
    lines += ["", "files"]
    for name, entry in sorted(m.get("files", {}).items()):
        digest = str(entry.get("sha256", ""))
        lines.append(f"  {name:<18} {entry.get('bytes', 0):>10} bytes  sha256 {digest[:16]}")
    return "\n".join(lines)
