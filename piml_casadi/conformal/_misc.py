"""Small helpers shared by the conformal modules."""

from __future__ import annotations

from typing import Any

import numpy as np


def _ro(a: Any, dtype: Any = float) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a
