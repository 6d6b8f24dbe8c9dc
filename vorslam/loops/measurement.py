"""A loop closure as a corner observation for the filter (docs/method.md step 10)."""

from __future__ import annotations

import numpy as np

from vorslam.geometry import compose, compose_jacobians, inverse, inverse_jacobian


def loop_as_feature_observation(anchor_pose: np.ndarray, anchor_cov: np.ndarray | None,
                                relative: np.ndarray, relative_cov: np.ndarray
                                ) -> tuple[np.ndarray, np.ndarray]:
    """Where a loop says the keyframe's anchor feature is seen from the robot now.

    Args:
        anchor_pose: ``(3,)`` the keyframe's pose in its anchor feature's frame.
        anchor_cov: ``(3, 3)`` that pose's covariance (a young feature's frame is
            uncertain), or None when it is not known.
        relative: ``(3,)`` the scan's pose in the keyframe's frame (the registration).
        relative_cov: ``(3, 3)`` its covariance.

    Returns:
        ``z = ⊖(a ⊕ r)`` ``(3,)``, the feature in the robot frame (an observation like a
        corner's), and its first-order covariance ``(3, 3)`` (symmetric).
    """
    robot_in_feature = compose(anchor_pose, relative)
    jac_anchor, jac_relative = compose_jacobians(anchor_pose, relative)
    cov_in_feature = jac_relative @ relative_cov @ jac_relative.T
    if anchor_cov is not None:
        cov_in_feature = cov_in_feature + jac_anchor @ anchor_cov @ jac_anchor.T
    jac = inverse_jacobian(robot_in_feature)
    z_cov = jac @ cov_in_feature @ jac.T
    return inverse(robot_in_feature), 0.5 * (z_cov + z_cov.T)
