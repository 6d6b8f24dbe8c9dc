"""The package's one angle-wrapping helper (``segmentation`` imports nothing of ``vorslam``)."""

from __future__ import annotations

import numpy as np

TWO_PI = 2.0 * np.pi


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles (rad) to ``(-pi, pi]``, elementwise; the same rule as ``vorslam.geometry``."""
    wrapped = angle - TWO_PI * np.ceil((np.asarray(angle) - np.pi) / TWO_PI)
    if np.ndim(wrapped) == 0:
        return float(wrapped)
    return wrapped
