"""Loop closure (docs/method.md step 10, beyond the paper): keyframes, place recognition by
correlative search and ICP, and a robust pose-graph back end.

>>> from vorslam.loops import LoopCloser, LoopConfig
>>> closer = LoopCloser(LoopConfig())
>>> closer.stats["attempted"]
0

See :mod:`vorslam.loops.closer` for the steps, :mod:`vorslam.loops.graph` for the pose
graph and :mod:`vorslam.loops.search` for the correlative scan matcher.
"""

from vorslam.loops.closer import FAILURE_REASONS, LoopCloser, LoopEvent
from vorslam.loops.config import LoopConfig
from vorslam.loops.graph import KERNELS, OptimizationResult, PoseGraph

__all__ = ["FAILURE_REASONS", "KERNELS", "LoopCloser", "LoopConfig", "LoopEvent",
           "OptimizationResult", "PoseGraph"]
