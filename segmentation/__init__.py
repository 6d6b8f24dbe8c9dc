"""Corner features with covariance from 2D laser scans (DESIGN section 3, step 2).

A leaf package: it imports numpy and scipy only, nothing of ``vorslam``.

>>> import numpy as np
>>> from segmentation import extract
>>> angles = np.linspace(-np.pi / 2, np.pi / 2, 181)
>>> # a room corner: walls x = 2 and y = 2 seen from the origin
>>> ranges = np.minimum(2 / np.maximum(np.cos(angles), 1e-9),
...                     np.where(np.sin(angles) > 0, 2 / np.maximum(np.sin(angles), 1e-9), 9))
>>> found = extract((angles, ranges))
>>> found.corners.kind.tolist(), np.round(found.corners.xy, 3).tolist()
(['concave'], [[2.0, 2.0]])
"""

from segmentation.config import SegmentationConfig
from segmentation.extract import CONCAVE, CONVEX, Corners, Extraction, Segments, extract
from segmentation.noise import range_limits, range_sigma, resolve_model

__all__ = [
    "CONCAVE",
    "CONVEX",
    "Corners",
    "Extraction",
    "SegmentationConfig",
    "Segments",
    "extract",
    "range_limits",
    "range_sigma",
    "resolve_model",
]
