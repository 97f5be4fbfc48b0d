"""The array types every layer shares, by element type (shapes are in each docstring)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

#: float64 arrays: pixels, metres, matrices.
F64 = npt.NDArray[np.float64]
#: float32 arrays: detector inputs and scores.
F32 = npt.NDArray[np.float32]
#: int64 arrays: indices, class ids, track ids.
I64 = npt.NDArray[np.int64]
#: bool arrays: masks over boxes.
Mask = npt.NDArray[np.bool_]
#: uint8 arrays: images (H, W, 3) BGR.
U8 = npt.NDArray[np.uint8]
