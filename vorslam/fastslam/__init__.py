"""Particle-filter baselines over the corner features: FastSLAM 2.0 (``fastslam2``) and
the iterated unscented FastSLAM (``ufastslam``) of an iterated unscented particle filter
paper (docs/method.md refs. 5, 6), with the adaptive resampling and the optional
evolution-strategy moves of Li et al. 2008 (ref. 7).

``vorslam.runner.make_slam`` builds :class:`FastSLAM` for those two methods; it takes
scans through ``step(scan)`` like :class:`vorslam.pipeline.SLAM`.
"""

from vorslam.fastslam.config import FastSLAMConfig
from vorslam.fastslam.filter import FastSLAM
from vorslam.fastslam.persistent import Landmark, PathNode, PersistentMap
from vorslam.fastslam.unscented import UnscentedWeights, unscented_transform
from vorslam.fastslam.weights import (
    effective_sample_size,
    needs_resampling,
    normalise_log_weights,
    systematic_resample,
)

__all__ = [
    "FastSLAM", "FastSLAMConfig", "Landmark", "PathNode", "PersistentMap", "UnscentedWeights",
    "effective_sample_size", "needs_resampling", "normalise_log_weights",
    "systematic_resample", "unscented_transform",
]
