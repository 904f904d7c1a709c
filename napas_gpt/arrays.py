"""Array type aliases shared by the packages (typing only: no runtime cost or check)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["FloatArray"]

#: A float64 numpy array of any shape: the dtype of every signal, basis and fit here.
FloatArray = NDArray[np.float64]
