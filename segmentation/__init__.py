"""Corner features with covariance from 2D laser scans (docs/method.md step 2).

A leaf package: it imports numpy and scipy only, nothing of ``vorslam``.

>>> import numpy as np
>>> from segmentation import extract
>>> angles = np.linspace(-np.pi / 2, np.pi / 2, 361)         # a 180° scan, 0.5° steps
>>> with np.errstate(divide="ignore"):                       # walls x = 2 and y = 1.5
...     ranges = np.minimum(2 / np.cos(angles), np.where(angles > 0, 1.5 / np.sin(angles), 9))
>>> ranges += np.random.default_rng(0).normal(0.0, 0.01, ranges.shape)
>>> found = extract((angles, ranges))                         # URG-04LX noise model
>>> found.corners.kind.tolist(), np.round(found.corners.xy, 2).tolist()
(['concave'], [[2.0, 1.5]])
>>> round(float(np.degrees(found.corners.angle[0]))), round(float(np.degrees(found.corners.phi[0])))
(90, -135)
"""

from segmentation.config import SegmentationConfig
from segmentation.extraction import CONCAVE, CONVEX, Corners, Extraction, Segments, extract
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
