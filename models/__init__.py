"""What a trained motiond model is; shared by the trainer and the daemon.

numpy, scipy (imported lazily, by the batch paths only) and onnxruntime (to
read and run the projection graph): no sockets, no metrics, no training.
"""

from motiond.models.distances import distance_matrix, max_normalize, nearest_other
from motiond.models.invariants import (
    RULES,
    SlidingMoments,
    curve_invariants,
    scale_normalize,
    sliding_invariants,
)
from motiond.models.motion import CHANNEL_AXES, Motion, split_channel
from motiond.models.preprocess import Preprocessor, PreprocessStream

__all__ = [
    "CHANNEL_AXES",
    "RULES",
    "Motion",
    "PreprocessStream",
    "Preprocessor",
    "SlidingMoments",
    "curve_invariants",
    "distance_matrix",
    "max_normalize",
    "nearest_other",
    "scale_normalize",
    "sliding_invariants",
    "split_channel",
]
