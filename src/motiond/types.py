"""Array type aliases shared by every subpackage.

Shape letters used in docstrings are listed in docs/development.md.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["BoolArray", "FloatArray", "IntArray"]

#: Float arrays are float64 everywhere but at the ONNX boundary (float32).
FloatArray = NDArray[np.float64]
#: Indices and counts: the platform's index type, what numpy's indexing returns.
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]
