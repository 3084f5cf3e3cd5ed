"""motiond: recognise human motion from streams of skeleton frames.

Poses are mapped to a low-dimensional latent space (a Gaussian Process
Dynamical Model); the zero-order moment and three second-order rotation
invariants of the latent curve describe a motion, and distances between those
descriptors tell motions apart.

Subpackages
-----------
motiond.models
    What a trained model is: the motion value, preprocessing spec, curve
    moment invariants. Pure numpy/scipy, shared by trainer and daemon.
motiond.trainer
    Offline: motion-capture readers, latent-space fitting, ``describe``.
motiond.daemon
    Online: the streaming recogniser.

Shape letters used in docstrings
--------------------------------
T frames, D channels, Q latent dimensions, B batch of curves or windows,
W window length in frames, C classes, S streams.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("motiond")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0+unknown"

__all__ = ["__version__"]
