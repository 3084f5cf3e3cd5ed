"""motiond: recognise human motion from streams of skeleton frames.

Poses are mapped to a low-dimensional latent space (a Gaussian Process
Dynamical Model); the zero-order moment and three second-order rotation
invariants of the latent curve describe a motion, and distances between those
descriptors tell motions apart.

Subpackages
-----------
motiond.models
    What a trained model is, shared by trainer and daemon: the motion value,
    preprocessing, curve moment invariants, window descriptors, matching, the
    bundle and the loaded ``Recogniser``. numpy, scipy and onnxruntime; no
    sockets, metrics or training.
motiond.io
    Motion-capture readers and the labels table.
motiond.trainer
    Offline: latent-space fitting, the ONNX export, ``train``, ``evaluate``,
    ``describe``.
motiond.daemon
    Online: the streaming recogniser.

Docstrings state array shapes with the letters of the table in
docs/development.md ("Shape letters").
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("motiond")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0+unknown"

__all__ = ["__version__"]
