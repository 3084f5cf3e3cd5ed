"""What a trained motiond model is; shared by the trainer and the daemon.

numpy, scipy (imported lazily, by the batch paths only) and onnxruntime (to
read and run the projection graph): no sockets, no metrics, no training.

Modules, in the order a frame meets them:

``motion``
    The :class:`Motion` value (frames of named channels).
``rotation``, ``resample``
    Root orientation (heading split, and its closed form) and anti-aliased
    resampling (batch, one stream, and the pieces for many streams).
``preprocess``
    The fitted :class:`Preprocessor` and its one-stream form
    :class:`PreprocessStream` (what training runs, fed whole motions).
``multistream``
    The same steps for many streams at once (what the daemon runs).
``projection``
    The ONNX projection graph: preprocessed frames to latent points.
``invariants``
    Curve moment invariants and their building blocks.
``recognition``
    Window descriptors of latent curves: :func:`~.recognition.window_sums`
    for whole curves (training), :class:`~.recognition.WindowAccumulator`
    for many streams (the daemon).
``matching``
    Nearest-prototype matching with per-class rejection
    (:class:`PrototypeMatcher`).
``slots``
    Index helpers for many streams' rows in one array.
``distances``
    Distance matrices and the paper's column normalisation.
``bundle``, ``recogniser``
    The bundle container, and the :class:`~.recogniser.Recogniser` loaded
    from it.

Importing this package loads neither onnxruntime nor scipy: import
``motiond.models.recogniser`` for the loaded bundle.
"""

from motiond.models.distances import distance_matrix, max_normalize, nearest_other
from motiond.models.invariants import (
    RULES,
    SlidingMoments,
    curve_invariants,
    scale_normalize,
    sliding_invariants,
)
from motiond.models.matching import UNKNOWN, PrototypeMatcher
from motiond.models.motion import CHANNEL_AXES, Motion, split_channel
from motiond.models.preprocess import Preprocessor, PreprocessStream
from motiond.models.recognition import DescriptorSpec

__all__ = [
    "CHANNEL_AXES",
    "RULES",
    "UNKNOWN",
    "DescriptorSpec",
    "Motion",
    "PreprocessStream",
    "Preprocessor",
    "PrototypeMatcher",
    "SlidingMoments",
    "curve_invariants",
    "distance_matrix",
    "max_normalize",
    "nearest_other",
    "scale_normalize",
    "sliding_invariants",
    "split_channel",
]
