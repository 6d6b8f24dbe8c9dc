"""2D scan matching on top of kiss-icp, with covariance and failure detection.

A leaf package (docs/method.md section 4): it imports numpy, scipy's KD-tree and kiss-icp, nothing
of ``vorslam``. Poses are ``(x, y, theta)`` in metres and radians; a registration returns
the pose that maps the source points into the target frame (``target ≈ pose ⊕ source``).

Build a :class:`Target` once to match several sources or initial guesses against it
(:func:`match_target`); :func:`match` is the simple front door:

>>> import numpy as np
>>> from scanmatch import match
>>> from scanmatch.synthetic import CELLS, scan, scan_world
>>> walls, sensor = CELLS["corner"]
>>> target = scan_world(walls, sensor)           # target frame = the world
>>> true_pose = sensor + np.array([0.05, -0.03, 0.02])
>>> source = scan(walls, true_pose)              # source frame = the sensor at true_pose
>>> result = match(source, target, initial_guess=sensor)
>>> result.failure is None
True
>>> bool(np.allclose(result.pose, true_pose, atol=1e-3))
True
"""

from scanmatch._kiss import KissVoxelMap
from scanmatch.config import ICPConfig
from scanmatch.icp import FAILURE_REASONS, MatchResult, match, match_target, screen_starts
from scanmatch.target import Target

__all__ = ["FAILURE_REASONS", "ICPConfig", "KissVoxelMap", "MatchResult", "Target", "match",
           "match_target", "screen_starts"]
