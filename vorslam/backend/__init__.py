"""The estimator back end (docs/method.md step 11): one factor graph for every measurement.

:class:`GraphBackend` (GTSAM, iSAM2) holds the robot's pose at every processed scan and
the corner features as SE(2) landmarks, joined by motion, corner-association and loop
factors; the EKF stays as the paper's filter and the online front end's estimate and is
re-anchored from the graph after its updates. ``backend.kind = "ekf"`` is the EKF alone.
"""

from vorslam.backend.config import KINDS, BackendConfig
from vorslam.backend.graph import GraphBackend
from vorslam.factors import tangent_covariance

__all__ = ["KINDS", "BackendConfig", "GraphBackend", "tangent_covariance"]
